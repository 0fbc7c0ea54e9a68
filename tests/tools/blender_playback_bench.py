"""Playback speed of the imported rig (issue 27): milliseconds per frame while 60 keyed frames play.

For each rig (the real FLAME 2023 Open topology from ``../shared``, 5,023 vertices, with 10 and
with 100 expression components, and any ``--bundle``, e.g. the demo's stand-in head) a FLAME sequence of random expressions and poses is keyed
through Import FLAME Sequence, then every frame is evaluated in turn (``scene.frame_set``: the
drivers, the armature, the shape keys and the mesh, as playback does), after one warm-up pass:

- ``drivers``: the rig as imported;
- ``correctives off``: the 36 pose correctives' drivers muted (the panel's switch);
- ``all drivers off``: every driver muted, the armature and shape keys alone (the floor).

One line per rig and setting: median and mean ms per frame over ``--repeats`` passes. The add-on
is imported from ``--addon`` (a checkout's root: compare two commits on one machine)::

    PYTHONPATH=$PWD python tests/tools/blender_playback_bench.py
    git worktree add /tmp/before <commit>
    PYTHONPATH=$PWD python tests/tools/blender_playback_bench.py --addon /tmp/before
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _bundle(folder: Path, num_expression: int) -> Path:
    """The real topology as a bundle with ``num_expression`` smooth expression components (the
    extract's 10, mixed at random for more)."""
    from tests.blender_addon.engine_reference import write_head_arrays_bundle
    from tests.conftest import FLAME_PARTIAL, real_flame_arrays

    with np.load(FLAME_PARTIAL) as z:
        arrays = real_flame_arrays({k: z[k] for k in z.files})
    if num_expression != arrays.exprdirs.shape[2]:
        mix = np.random.default_rng(0).normal(size=(arrays.exprdirs.shape[2], num_expression)) / 3
        arrays.exprdirs = np.einsum("vck,ke->vce", arrays.exprdirs, mix).astype(np.float32)
    return write_head_arrays_bundle(arrays, folder / f"real_{num_expression}")


def _frame_times(bpy, scene, frames: int, repeats: int) -> list[float]:
    for f in range(1, frames + 1):  # warm-up
        scene.frame_set(f)
    times = []
    for _ in range(repeats):
        for f in range(1, frames + 1):
            start = time.perf_counter()
            scene.frame_set(f)
            times.append(1e3 * (time.perf_counter() - start))
    return times


def _mute(owner, which) -> None:
    data = owner.animation_data if owner is not None else None
    for fcurve in data.drivers if data is not None else ():
        if which(fcurve.data_path):
            fcurve.mute = True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--addon",
        default=str(Path(__file__).resolve().parents[2]),
        help="the checkout whose blender_addon/ is measured",
    )
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--expressions", default="10,100")
    parser.add_argument(
        "--bundle", action="append", default=[], help="a bundle folder to measure too"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rigs = [(_bundle(Path(tmp), int(x)), int(x)) for x in args.expressions.split(",") if x]
        # the add-on measured from --addon: imported only now (this checkout's tests made the bundles)
        sys.path[:0] = [args.addon, str(Path(args.addon) / "blender_addon")]
        import bpy

        import blender_addon
        from diffhead_formats.bundle import load_avatar

        print(
            f"Blender {bpy.app.version_string}, add-on from {blender_addon.__file__}; {args.frames} keyed frames, "
            f"{args.repeats} passes after a warm-up"
        )
        rigs += [(Path(b), load_avatar(b).num_expression) for b in args.bundle]
        for bundle, E in rigs:
            rng = np.random.default_rng(1)
            sequence = Path(tmp) / f"take_{E}.npz"
            np.savez(
                sequence,
                expression=rng.normal(size=(args.frames, E)),
                pose=rng.normal(size=(args.frames, 15)) * 0.2,
                fps=24.0,
            )
            for setting in ("drivers", "correctives off", "all drivers off"):
                bpy.ops.wm.read_homefile(use_empty=True)
                blender_addon.register()
                try:
                    scene = bpy.context.scene
                    scene.render.fps, scene.render.fps_base, scene.frame_start = 24, 1.0, 1
                    scene.frame_set(1)
                    assert bpy.ops.diffhead.import_avatar(directory=str(bundle)) == {"FINISHED"}
                    arm = bpy.context.view_layer.objects.active
                    mesh = next(o for o in arm.children if o.type == "MESH")
                    with bpy.context.temp_override(object=arm, active_object=arm):
                        assert bpy.ops.diffhead.import_sequence(filepath=str(sequence)) == {
                            "FINISHED"
                        }
                    if setting != "drivers":
                        _mute(
                            mesh.data.shape_keys,
                            lambda path, setting=setting: (
                                setting == "all drivers off" or "Pose" in path
                            ),
                        )
                    if setting == "all drivers off":
                        _mute(arm, lambda path: True)
                    times = _frame_times(bpy, scene, args.frames, args.repeats)
                finally:
                    blender_addon.unregister()
                print(
                    f"{bundle.name}: {E:4d} expressions, {setting:>16}: {statistics.median(times):6.1f} ms a frame median, "
                    f"{statistics.fmean(times):6.1f} mean ({len(mesh.data.vertices)} vertices)",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
