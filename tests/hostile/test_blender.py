"""Hostile tests of the Blender side's command line (issue 24): ``python -m blender_addon.batch
import / export`` never replaces a user's file unasked (the panel's Overwrite rule, as
``--overwrite``), and a full disk is one line naming the file, with nothing left half-written
under the final name and a replaced file kept whole until its successor is complete.

The cases are data: the command's arguments after the bundle (``{out}`` is the target), the
file a user has there or none, whether ``--overwrite`` is given, and what must come out. Each
runs the real command in a child process, with the real exporters writing for real; the full
disk is a small tmpfs (root), or else ``RLIMIT_FSIZE``, where write() fails with EFBIG.
"""

from __future__ import annotations

import os
import resource
import shutil
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from optimizer.bundle.writer import write_bundle
from tests.flame_files import random_bundle_rig

REPO = Path(__file__).resolve().parents[2]
ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join([str(REPO)] + [p for p in [os.environ.get("PYTHONPATH")] if p]),
}
USERS_BYTES = b"the user's own file, not diffhead's\n"
#: the full disk: smaller than every file the avatar exports (GLB ~600 KB, FBX ~200 KB, .blend
#: ~200 KB, OBJ ~25 KB for the random rig below), larger than the user's file
DISK_BYTES = 16 * 1024


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    pytest.importorskip("bpy")
    folder = tmp_path_factory.mktemp("bundle") / "b"
    return write_bundle(
        folder,
        {"prompt": "x", "config": {"run": {"seed": 0}}},
        random_bundle_rig(num_components=4),
        np.zeros((8, 8, 3), np.uint8),
        np.zeros((4, 8, 8), np.float32),
    )


def _fsize_limit() -> None:  # in the child: a write past DISK_BYTES fails (EFBIG), it does not kill
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (DISK_BYTES, DISK_BYTES))


@pytest.fixture
def full_disk(tmp_path):
    """``(folder, preexec)``: a folder whose disk holds DISK_BYTES (a tmpfs), or, where mounting
    is not allowed, a plain folder and a child limited to files of DISK_BYTES."""
    folder = tmp_path / "disk"
    folder.mkdir()
    mounted = (
        os.geteuid() == 0
        and shutil.which("mount")
        and subprocess.run(
            [
                "mount",
                "-t",
                "tmpfs",
                "-o",
                f"size={DISK_BYTES}",
                f"diffhead-test-{uuid.uuid4().hex[:8]}",
                str(folder),
            ],
            capture_output=True,
        ).returncode
        == 0
    )
    try:
        yield folder, None if mounted else _fsize_limit
    finally:
        if mounted:
            subprocess.run(["umount", str(folder)], check=True)


def _batch(bundle: Path, args: list[str], preexec=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "blender_addon.batch", *args[:1], str(bundle), *args[1:]],
        env=ENV,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=preexec,
    )


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (hidden ones too) -> its bytes."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def _opens_as_blend(path: Path) -> bool:
    code = f"import bpy\nwith bpy.data.libraries.load({str(path)!r}) as (src, dst):\n    assert src.objects\n"
    return (
        subprocess.run(
            [sys.executable, "-c", code], env=ENV, capture_output=True, timeout=120
        ).returncode
        == 0
    )


def _complete(path: Path) -> bool:
    """``path`` is a whole file of its format (read back as the add-on's own checks do)."""
    data = path.read_bytes()
    if path.suffix == ".glb":
        return data[:4] == b"glTF" and int.from_bytes(data[8:12], "little") == len(data)
    if path.suffix == ".fbx":
        return (
            data.startswith(b"Kaydara FBX Binary  \x00")
            and b"\xf8\x5a\x8c\x6a\xde\xf5\xd9\x7e" in data[-200:]
        )
    if path.suffix == ".obj":
        return b"\nmtllib " in data and data.count(b"\nf ") > 100
    if path.suffix == ".png":
        return data.startswith(b"\x89PNG\r\n\x1a\n") and data.endswith(b"IEND\xaeB`\x82")
    return path.suffix == ".blend" and _opens_as_blend(path)


# -- a user's file in the way: refused unasked, replaced (whole) with --overwrite ---------------------
TARGETS = [  # id, arguments ({out}: the user's file), the file the user has
    ("glb", ["export", "--format", "glb", "--out", "{out}"], "mine.glb"),
    ("fbx", ["export", "--format", "fbx", "--out", "{out}"], "mine.fbx"),
    ("obj", ["export", "--format", "obj", "--out", "{out}"], "mine.obj"),
    ("blend", ["import", "--out", "{out}"], "mine.blend"),
    ("render", ["import", "--out", "{folder}/new.blend", "--render", "{out}"], "mine.png"),
]


def _args(args: list[str], out: Path) -> list[str]:
    return [a.format(out=out, folder=out.parent) for a in args]


@pytest.mark.parametrize("case", TARGETS, ids=[c[0] for c in TARGETS])
def test_an_existing_file_is_refused_without_overwrite(bundle, tmp_path, case):
    _, args, name = case
    out = tmp_path / name
    out.write_bytes(USERS_BYTES)
    result = _batch(bundle, _args(args, out))
    assert result.returncode == 1, result.stderr[-2000:]
    err = result.stderr.strip().splitlines()
    assert (
        err[-1]
        == f"diffhead batch: error: {out} exists: not replaced (give --overwrite, or choose another name)"
    )
    assert "Traceback" not in result.stderr and "diffhead batch: wrote" not in result.stdout
    assert _snapshot(tmp_path) == {
        name: USERS_BYTES
    }  # nothing replaced, nothing added (no temporaries)


@pytest.mark.parametrize("case", TARGETS, ids=[c[0] for c in TARGETS])
def test_overwrite_replaces_the_file_with_a_whole_one(bundle, tmp_path, case):
    _, args, name = case
    out = tmp_path / name
    out.write_bytes(USERS_BYTES)
    result = _batch(bundle, _args(args, out) + ["--overwrite"])
    assert result.returncode == 0, result.stderr[-2000:]
    assert out.read_bytes() != USERS_BYTES and _complete(out)
    assert not [
        p.name
        for p in tmp_path.iterdir()
        if p.name.startswith(".") or p.name.endswith(("@", ".blend1"))
    ]


# -- a full disk: one line naming the file; nothing half-written kept; a replaced file stays whole ------
FULL_DISK = [  # id, arguments, the user's file there (replaced with --overwrite) or None
    ("glb", ["export", "--format", "glb", "--out", "{out}"], "head.glb", False),
    ("fbx", ["export", "--format", "fbx", "--out", "{out}"], "head.fbx", False),
    ("blend", ["import", "--out", "{out}"], "head.blend", False),
    ("glb-over-mine", ["export", "--format", "glb", "--out", "{out}"], "mine.glb", True),
    ("fbx-over-mine", ["export", "--format", "fbx", "--out", "{out}"], "mine.fbx", True),
    ("obj-over-mine", ["export", "--format", "obj", "--out", "{out}"], "mine.obj", True),
    ("blend-over-mine", ["import", "--out", "{out}"], "mine.blend", True),
]


@pytest.mark.parametrize("case", FULL_DISK, ids=[c[0] for c in FULL_DISK])
def test_a_full_disk_is_one_line_and_keeps_what_was_there(bundle, full_disk, case):
    _, args, name, users = case
    folder, preexec = full_disk
    out = folder / name
    if users:
        out.write_bytes(USERS_BYTES)
    before = _snapshot(folder)
    result = _batch(bundle, _args(args, out) + (["--overwrite"] if users else []), preexec)
    assert result.returncode == 1, result.stdout[-2000:] + result.stderr[-2000:]
    last = result.stderr.strip().splitlines()[-1]
    # the command's own last word: one line naming the file or its companion (mine.mtl), and the
    # disk (bpy 4.5's .blend writer says "No such file or directory": the free space is named);
    # Blender prints the exporter's own traceback before it
    assert last.startswith(f"diffhead batch: error: {folder / out.stem}."), result.stderr[-3000:]
    assert any(
        s in last for s in ("disk full", "No space left", "File too large", "B free there")
    ), last
    assert "diffhead batch: wrote" not in result.stdout
    assert _snapshot(folder) == before  # the user's bytes, no half file, no temporaries


# -- values the exporter cannot honour: refused, named, nothing written ------------------------------
ZEROS_14 = ",0" * 14
BAD_VALUES = [  # id, arguments after the bundle, message fragment
    # Blender clamps the shape keys to the avatar's range: an OBJ at another expression, "wrote"
    (
        "expression-beyond-range",
        ["--expression", "0,100.5"],
        "--expression: 100.5 is outside the avatar's range [-100, 100]",
    ),  # +-100 since issue 27 #12
    (
        "expression-huge",
        ["--expression", "1e300"],
        "--expression: 1e+300 is outside the avatar's range",
    ),
    # the angle overflowed: "math domain error", naming nothing
    (
        "pose-huge",
        ["--pose", "1e300" + ZEROS_14],
        "--pose: 1e+300 is outside [-6.283, 6.283] radians",
    ),
]


@pytest.mark.parametrize("case", BAD_VALUES, ids=[c[0] for c in BAD_VALUES])
def test_values_beyond_what_the_rig_holds_are_refused(bundle, tmp_path, case):
    _, extra, message = case
    result = _batch(bundle, ["export", "--format", "obj", "--out", str(tmp_path / "x.obj"), *extra])
    assert result.returncode == 1, result.stdout[-1000:] + result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1].startswith(f"diffhead batch: error: {message}"), (
        result.stderr[-2000:]
    )
    assert not list(tmp_path.iterdir())


def test_a_bundle_named_by_its_avatar_json_is_imported(bundle, tmp_path):
    """The panel takes a bundle's avatar.json for the bundle (a drop, the file browser); the
    command line said "no such bundle folder" for a file that is there."""
    result = _batch(bundle / "avatar.json", ["import", "--out", str(tmp_path / "x.blend")])
    assert result.returncode == 0, result.stderr[-2000:]
    assert _complete(tmp_path / "x.blend")


# -- the panel's export of an avatar the user has changed -------------------------------------------
ANIMATED_EXPORT_WITHOUT_SHAPE_KEYS = """
import sys
import bpy
import numpy as np
import blender_addon

bundle, sequence, out = sys.argv[1:4]
np.savez(sequence, expression=np.zeros((5, 4), np.float32), pose=np.zeros((5, 15), np.float32))
bpy.ops.wm.read_homefile(use_empty=True)
blender_addon.register()
assert bpy.ops.diffhead.import_avatar(directory=bundle) == {"FINISHED"}
mesh = bpy.context.view_layer.objects.active.children[0]
if sys.argv[4] == "all":
    mesh.shape_key_clear()  # the user removed the shape keys
else:  # ... or some of them, as the Shape Keys panel's minus button does (docs/blender.md)
    for name in sys.argv[4].split(","):
        mesh.active_shape_key_index = mesh.data.shape_keys.key_blocks.find(name)
        with bpy.context.temp_override(object=mesh, active_object=mesh):
            bpy.ops.object.shape_key_remove()
try:
    bpy.ops.diffhead.export_avatar(filepath=out, file_format=out[-3:], sequence=sequence)
except RuntimeError as exc:
    print("REPORTED:", str(exc).strip().replace(chr(10), " | "))
blender_addon.unregister()
"""


@pytest.mark.parametrize("fmt", ["glb", "fbx"])
def test_an_animated_export_of_a_mesh_without_shape_keys_is_one_line(bundle, tmp_path, fmt):
    """It was an AttributeError traceback from the operator (``shape_keys`` is None)."""
    reported = _export_with_removed_keys(bundle, tmp_path, fmt, "all")
    assert reported == (
        "REPORTED: Error: diffhead: export failed: x has no shape keys: an animation drives its "
        "expression and corrective morph targets (re-import the avatar, or export without the sequence)"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["talk.npz"]


def _export_with_removed_keys(bundle, tmp_path, fmt, removed: str) -> str:
    out = tmp_path / f"x.{fmt}"
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            ANIMATED_EXPORT_WITHOUT_SHAPE_KEYS,
            str(bundle),
            str(tmp_path / "talk.npz"),
            str(out),
            removed,
        ],
        env=ENV,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    (reported,) = [l for l in result.stdout.splitlines() if l.startswith("REPORTED:")]
    return reported


@pytest.mark.parametrize("removed", ["Pose05", "Exp001"])
def test_an_animated_export_with_some_shape_keys_removed_is_refused(bundle, tmp_path, removed):
    """The keys were driven by their place in the list: with Pose05 gone, Pose06 got Pose05's
    weights and so on, a silently wrong animation."""
    reported = _export_with_removed_keys(bundle, tmp_path, "glb", removed)
    assert f"its shape keys are not the avatar's numbered set (missing {removed};" in reported, (
        reported
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["talk.npz"]


REMOVE_A_DRIVEN_KEY_REPEATEDLY = """
import sys
import bpy
import blender_addon

bundle, sequence, out, runs, how = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
blender_addon.register()
for run in range(runs):
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.diffhead.import_avatar(directory=bundle) == {"FINISHED"}
    mesh = bpy.context.view_layer.objects.active.children[0]
    blocks = mesh.data.shape_keys.key_blocks
    if how == "panel":  # the Shape Keys panel's minus button
        mesh.active_shape_key_index = blocks.find("Pose05")
        with bpy.context.temp_override(object=mesh, active_object=mesh):
            bpy.ops.object.shape_key_remove()
    else:  # Object.shape_key_remove: frees the key's driver, leaves the depsgraph pointing at it
        mesh.shape_key_remove(blocks["Pose05"])
    for frame in range(1, 6):
        bpy.context.scene.frame_set(frame)
    try:
        bpy.ops.diffhead.export_avatar(filepath=out, file_format="glb", sequence=sequence)
    except RuntimeError as exc:
        assert "missing Pose05" in str(exc), exc
    print("RUN", run, flush=True)
blender_addon.unregister()
"""


def _busy() -> None:
    while True:
        pass


def test_a_driven_shape_key_removed_as_the_panel_does_never_crashes_blender(bundle, tmp_path):
    """A flaky segfault: Blender's ``Object.shape_key_remove`` frees the key block's driver but,
    unlike ``shape_key_add`` and the panel's operator, does not tag the depsgraph's relations
    for a rebuild, so the next evaluation reads the freed F-curve (``BKE_animsys_eval_driver`` ->
    ``rna_path_parse``) and crashes about one time in two on a loaded machine. Removed as the
    panel does, 50 times beside two busy processes, it never crashes."""
    import multiprocessing

    np.savez(
        tmp_path / "talk.npz",
        expression=np.zeros((5, 4), np.float32),
        pose=np.zeros((5, 15), np.float32),
    )
    load = [multiprocessing.Process(target=_busy, daemon=True) for _ in range(2)]
    for p in load:
        p.start()
    try:
        args = [str(bundle), str(tmp_path / "talk.npz"), str(tmp_path / "x.glb"), "50", "panel"]
        result = subprocess.run(
            [sys.executable, "-c", REMOVE_A_DRIVEN_KEY_REPEATEDLY, *args],
            env=ENV,
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        for p in load:
            p.kill()
    runs = [line for line in result.stdout.splitlines() if line.startswith("RUN ")]
    assert result.returncode == 0 and len(runs) == 50, (result.returncode, result.stderr[-2000:])
