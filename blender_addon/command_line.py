"""The add-on's command line: batch use without the UI (``python -m blender_addon.batch``, its
first name, runs the same).

With the ``bpy`` wheel::

    python -m blender_addon.command_line import BUNDLE --out FILE.blend [--render FILE.png] [--overwrite]
    python -m blender_addon.command_line generate "a zombie" --out DIR [--python PY] [--preset ...] [--seed N]
        [-- diffhead batch options: --model, --device, --engine ray, --set ...]
    python -m blender_addon.command_line export BUNDLE --format glb|fbx|obj --out FILE [--expression ...] [--pose ...]
        [--sequence FILE.npz] [--no-correctives] [--overwrite]

or with the installed extension, Blender's own command line (4.2+)::

    blender --command diffhead import BUNDLE --out FILE.blend      (and generate, export as above)

or inside Blender from a source checkout: ``blender --background --python-expr "import
blender_addon.command_line as b; b.main()" -- <command>`` (the add-on folder on Blender's path). ``generate`` takes a prompt, or a text file with one
prompt per line, runs them through the optimiser's batch scheduler (``diffhead batch``: the same
folders, manifest, resume and retries) and writes ``DIR/<slug>-<seed>/`` (the bundle) and
``DIR/<slug>-<seed>.blend`` per prompt ("a zombie" and "A Zombie!" get two folders); nothing in
``DIR`` is ever replaced. ``import`` and ``export`` refuse an existing ``--out`` (or ``--render``)
file unless ``--overwrite`` is given, as the panel's Overwrite does, and write every file
atomically (a temporary beside it, read back, renamed).
Work is synchronous; the exit code is non-zero on failure.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


class _Session:
    #: did this command line register the add-on (then it unregisters it before exiting)?
    registered = False


def _fresh_scene(bpy) -> None:
    from .registration import register

    bpy.ops.wm.read_homefile(use_empty=True)
    if not hasattr(bpy.types, "DIFFHEAD_OT_import_avatar"):  # not registered yet in this session
        register()
        _Session.registered = True


def _release() -> None:
    """Unregister what :func:`_fresh_scene` registered: bpy 4.5 hangs at interpreter exit while
    the add-on's classes are still registered."""
    if _Session.registered:
        from .registration import unregister

        _Session.registered = False
        unregister()


def _import(bpy, bundle: str) -> None:
    """Import ``bundle`` (its folder, or the avatar.json in it: the operator's
    ``bundle_folder``) into the scene."""
    where = {"filepath": str(bundle)} if Path(bundle).is_file() else {"directory": str(bundle)}
    if bpy.ops.diffhead.import_avatar(**where) != {"FINISHED"}:
        raise RuntimeError(f"could not import {bundle}")


#: how a command line allows replacing a file (:func:`.export.check_replaceable`)
ALLOW_OVERWRITE = "give --overwrite"


def import_bundle(
    bundle: str,
    blend: str,
    render: str | None = None,
    expression=None,
    pose=None,
    overwrite: bool = False,
) -> None:
    """Import ``bundle`` into a fresh scene and save it as ``blend`` (with ``render``, a PNG of it
    too). An existing ``blend`` or ``render`` is refused before anything is read, unless
    ``overwrite`` (the panel's rule, :func:`.export.check_replaceable`); both are written
    atomically (:func:`save_blend`)."""
    import bpy

    from .export import check_replaceable

    blend_path = Path(blend).resolve()
    targets = [blend_path] + ([Path(render).resolve()] if render else [])
    for target in targets:
        check_replaceable(target, overwrite, ALLOW_OVERWRITE)
    _fresh_scene(bpy)
    _import(bpy, bundle)
    if render:
        render_png(bpy, render, expression, pose)
    blend_path.parent.mkdir(parents=True, exist_ok=True)
    save_blend(bpy, blend_path)


def _partial(path: Path) -> Path:
    """The hidden sibling a file is written to before its rename (same folder: same filesystem)."""
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def _free(folder: Path) -> str:
    """The free space on ``folder``'s disk, for a message (``"12 KB"``; ``"unknown"``)."""
    import shutil

    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return "unknown"
    return next(
        f"{free / scale:.3g} {unit}"
        for scale, unit in ((1e9, "GB"), (1e6, "MB"), (1e3, "KB"), (1, "bytes"))
        if free >= scale or scale == 1
    )


def save_blend(bpy, blend: Path) -> None:
    """Save the scene as ``blend``: a copy written to a hidden sibling (relative paths remapped
    for the same folder), read back with Blender's own reader, then renamed. On a full disk
    Blender 5.0 reports "Saved" for a .blend cut short (no DNA block: it never opens again), and
    saving in place would rename that over the user's file; here it is an ``OSError`` and
    ``blend`` is as it was. (No ``NAME.blend1`` backup is made: the copy has a fresh name.)"""
    from .export import exporter_failure

    tmp = _partial(blend)
    objects = sorted(o.name for o in bpy.data.objects)
    try:
        for leftover in (
            tmp,
            Path(f"{tmp}@"),
        ):  # a crashed run's (Blender would back it up as .blend1)
            leftover.unlink(missing_ok=True)
        try:
            bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True)
        except (
            RuntimeError
        ) as exc:  # bpy 4.5 on a full disk says "No such file or directory": the space is named too
            raise OSError(
                f"{blend}: not saved (Blender: {exporter_failure(str(exc))}; {_free(blend.parent)} free "
                "there); nothing was replaced"
            ) from None
        try:
            with bpy.data.libraries.load(str(tmp)) as (saved, _):
                written = sorted(saved.objects)
        except OSError:
            written = None
        if written != objects:
            raise OSError(
                f"{blend}: the saved file does not read back ("
                + (
                    "it does not open: a short write, disk full?"
                    if written is None
                    else f"objects {written}, the scene has {objects}"
                )
                + "); nothing was replaced"
            )
        tmp.replace(blend)
    finally:
        for leftover in (tmp, Path(f"{tmp}@")):
            leftover.unlink(missing_ok=True)


def render_png(bpy, path: str, expression=None, pose=None, size: int = 512) -> None:
    """A Workbench render of the active avatar (a non-neutral face by default), written to a
    hidden sibling, read back (the whole PNG decoded), then renamed to ``path``."""
    import math

    import numpy as np

    from .file_checks import verify_png
    from .rig.animation import find_rig, get_expression, set_pose

    rig = next(find_rig(o) for o in bpy.data.objects if find_rig(o) is not None)
    if expression is None:
        expression = np.zeros(len(get_expression(rig)))
        expression[: min(2, len(expression))] = 2.0
    if pose is None:
        pose = np.zeros((5, 3))
        pose[2, 0], pose[1, 1] = 0.25, 0.3
    set_pose(rig, expression, pose)
    scene = bpy.context.scene
    cam = bpy.data.objects.new("diffhead_camera", bpy.data.cameras.new("diffhead_camera"))
    scene.collection.objects.link(cam)
    cam.location = (0.25, -0.75, 0.0)
    cam.rotation_euler = (math.pi / 2, 0.0, math.radians(18))
    cam.data.lens = 60
    scene.camera = cam
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.color_type = "TEXTURE"
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100  # the PNG is read back at size x size
    final = Path(path).resolve()
    tmp = final.with_name(f".{final.name}.partial.png")  # the .png keeps Blender from adding one
    saved = scene.render.filepath, scene.render.image_settings.file_format
    scene.render.filepath, scene.render.image_settings.file_format = str(tmp), "PNG"
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.render.render(write_still=True)
        verify_png(tmp, (size, size), final)
        tmp.replace(final)
    finally:
        scene.render.filepath, scene.render.image_settings.file_format = saved
        tmp.unlink(missing_ok=True)


def generate(
    prompts: list[str], out: str, python: str, extra: list[str], preset: str, seed: int = 0
) -> int:
    """The optimiser's batch scheduler (``PYTHON -m optimizer batch``: resumable, retries, one
    manifest; see docs/cli.md, "Many avatars"), then a .blend per finished avatar.

    The bundles are ``DIR/<slug>-<seed>/`` as ``diffhead batch`` names them ("a zombie" and
    "A Zombie!" get two folders), with ``DIR/manifest.json``; each finished one is imported into
    ``DIR/<slug>-<seed>.blend``. Nothing is replaced: a finished bundle is kept (the scheduler
    skips it), a folder that is not this row's bundle fails that row (the optimiser's output
    policy), and an existing .blend is never overwritten (kept when it is beside its bundle).
    Progress and each avatar's outcome are printed; the exit code is 1 when any avatar failed.
    ``extra``: ``diffhead batch`` options (``--model``, ``--device``, ``--set``...)."""
    import subprocess
    import tempfile

    from .diffhead_formats.child import OptimiserProcess, optimiser_command
    from .diffhead_formats.layout import MANIFEST_FILE
    from .diffhead_formats.manifest import read_entries
    from .diffhead_formats.protocol import AVATAR, BATCH

    out_dir = Path(out)
    outcome = {"generated": 0, "kept": 0, "failed": 0}

    def report(prompt: str, kind: str, message: str) -> None:
        outcome[kind] += 1
        print(
            f"diffhead batch: '{prompt}' {message}",
            file=sys.stderr if kind == "failed" else sys.stdout,
            flush=True,
        )

    with tempfile.TemporaryDirectory(prefix="diffhead-batch-") as tmp:
        listing = Path(tmp) / "prompts.txt"
        # one prompt a line: a line break inside a prompt would make two rows
        listing.write_text("".join(" ".join(p.split()) + "\n" for p in prompts), encoding="utf-8")
        process = OptimiserProcess(
            optimiser_command(
                python,
                "batch",
                listing,
                "--out",
                out_dir,
                "--preset",
                preset,
                "--seed",
                seed,
                *extra,
            ),
            keep_stderr=False,
        )
        try:
            process.start()
        except OSError as exc:
            print(
                f"diffhead batch: error: could not start the optimiser ({python}): {exc}",
                file=sys.stderr,
            )
            return 1
        ran: set[str] = set()  # the rows this batch ran (the others were done before)
        try:
            for event in process.events():
                if event.get("event") == BATCH:
                    print(
                        f"diffhead batch: {event.get('finished')} of {event.get('total')} avatars finished "
                        f"({event.get('done', 0)} done, {event.get('failed', 0)} failed)",
                        flush=True,
                    )
                elif event.get("event") == AVATAR:
                    ran.add(str(event.get("folder")))
                    print(
                        f"diffhead batch: '{event.get('prompt')}' {event.get('status')} "
                        f"({event.get('folder')})",
                        flush=True,
                    )
            code = process.wait()
        except BaseException:  # Ctrl+C here: the scheduler checkpoints its avatar, as generate does
            process.request_stop()
            try:
                process.wait(timeout=120)
            except subprocess.TimeoutExpired:
                process.kill()
            raise
    try:
        rows = read_entries(out_dir / MANIFEST_FILE)
    except ValueError as exc:
        print(
            f"diffhead batch: error: the optimiser's batch exited {code} without a readable "
            f"{out_dir / MANIFEST_FILE} ({exc})",
            file=sys.stderr,
        )
        return 1
    for row in rows:
        kind, message = _blend_for(row, out_dir, row.folder in ran)
        report(row.prompt, kind, message)
    print(
        f"diffhead batch: {outcome['generated']} generated, {outcome['kept']} kept, {outcome['failed']} failed "
        f"of {len(rows)}"
    )
    return 1 if outcome["failed"] or code != 0 else 0


def _blend_for(row, out_dir: Path, ran: bool) -> tuple[str, str]:
    """A finished row's bundle imported into ``DIR/<folder>.blend`` (never over an existing one):
    ``(outcome, message)``, the outcome ``generated``, ``kept`` or ``failed``. ``ran``: this
    batch ran the row (else it was done before)."""
    bundle, blend = out_dir / row.folder, out_dir / f"{row.folder}.blend"
    if row.status != "done":
        return "failed", f"{row.status}: {row.error}"
    if blend.exists() or blend.is_symlink():
        if ran:  # generated now: the .blend was someone else's
            return "failed", f"generated {bundle}, but {blend} exists: not replaced"
        return "kept", f"already generated: kept {bundle}, {blend} (not regenerated)"
    try:
        import_bundle(str(bundle), str(blend))
    except (RuntimeError, ValueError, OSError) as exc:
        return "failed", f"{bundle} is done, but its .blend failed: {exc}"
    return ("generated" if ran else "kept"), f"-> {bundle}, {blend}"


def _floats(text: str) -> list[float]:
    """Comma-separated finite numbers (a NaN or an infinity would be written into the mesh)."""
    import math

    try:
        values = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    bad = [x for x in values if not math.isfinite(x)]
    if bad:
        raise argparse.ArgumentTypeError(
            f"expected finite numbers, got {', '.join(map(str, bad))} in {text!r}"
        )
    return values


#: ``--pose`` values, radians: every rotation has an axis-angle of norm <= pi, so 2 pi per
#: component leaves room; far beyond, the angle's sine is noise (1e300 overflowed to a
#: "math domain error")
MAX_POSE_RADIANS = 2 * math.pi


def export_source(bundle: str, sequence: str | None) -> dict:
    """What a straight export of ``bundle`` records of it (:data:`.names.EXPORT_SOURCE_PROPERTY`):
    the identity and creation time from its ``avatar.json``, and the clip's file name."""
    from .diffhead_formats.layout import bundle_identity, bundle_meta

    meta = bundle_meta(Path(bundle).parent if Path(bundle).is_file() else bundle) or {}
    prompt, seed = bundle_identity(meta)
    return {
        "prompt": prompt,
        "seed": seed,
        "created": meta.get("created"),
        "sequence": Path(sequence).name if sequence else None,
    }


def export_bundle(
    bundle: str,
    fmt: str,
    out: str,
    expression=None,
    pose=None,
    correctives: bool = True,
    sequence: str | None = None,
    overwrite: bool = False,
):
    """Import ``bundle`` into a fresh scene and export it (``blender_addon.export``), with a
    FLAME ``sequence`` file as the animation (GLB, FBX); returns the ``ExportResult`` (the path
    and what the file could not carry). An existing ``out`` is refused before anything is read,
    unless ``overwrite`` (the panel's rule, :func:`.export.check_replaceable`)."""
    import bpy

    from .export import check_replaceable, export_avatar
    from .names import EXPORT_SOURCE_PROPERTY, EXPRESSION_PROPERTY
    from .rig.animation import avatar_mesh, expression_owner, find_rig, get_expression, set_pose

    if fmt != "obj" and (expression is not None or pose is not None):
        raise ValueError(
            "--expression / --pose apply to --format obj only (GLB and FBX carry the rig)"
        )
    import numpy as np

    for flag, values in (("--expression", expression), ("--pose", pose)):
        if values is not None and not np.isfinite(np.asarray(values, dtype=np.float64)).all():
            raise ValueError(
                f"{flag} holds a NaN or an infinity: only finite values can pose a mesh"
            )
    if pose is not None and len(pose) != 15:
        raise ValueError(f"--pose needs 15 values (5 joints x axis-angle), got {len(pose)}")
    if pose is not None and np.abs(pose).max() > MAX_POSE_RADIANS:
        raise ValueError(
            f"--pose: {max(pose, key=abs):g} is outside [-{MAX_POSE_RADIANS:.4g}, {MAX_POSE_RADIANS:.4g}] "
            "radians (every rotation has an axis-angle within pi)"
        )
    check_replaceable(Path(out).resolve(), overwrite, ALLOW_OVERWRITE)
    loaded = None
    if sequence is not None:
        from .diffhead_formats.sequence import load_sequence

        loaded = load_sequence(sequence)  # checked before the scene is touched
    _fresh_scene(bpy)
    _import(bpy, bundle)
    bpy.context.scene[EXPORT_SOURCE_PROPERTY] = json.dumps(export_source(bundle, sequence))
    rig = find_rig(bpy.context.view_layer.objects.active)
    mesh = avatar_mesh(rig)
    if mesh is None:
        raise RuntimeError(f"importing {bundle} did not leave a diffhead rig active")
    if expression is not None and len(expression) > len(get_expression(rig)):
        raise ValueError(
            f"--expression has {len(expression)} values, the avatar {len(get_expression(rig))}"
        )
    if expression is not None and len(expression):
        # the rig's own limits: Blender clamps the shape keys there, so a value beyond gave a
        # file at another expression than asked, reported as written
        limits = expression_owner(rig).id_properties_ui(EXPRESSION_PROPERTY).as_dict()
        low, high = limits.get("min", -np.inf), limits.get("max", np.inf)
        outside = [x for x in expression if not low <= x <= high]
        if outside:
            raise ValueError(
                f"--expression: {outside[0]:g} is outside the avatar's range [{low:g}, {high:g}]"
            )
    if fmt == "obj":
        set_pose(rig, expression, None if pose is None else np.reshape(pose, (5, 3)))
        bpy.context.view_layer.update()
    return export_avatar(rig, mesh, fmt, out, correctives, loaded)


def _progress_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--progress",
        choices=("text", "json"),
        default="text",
        help="json: the outcome as protocol events (diffhead_formats.protocol) on stdout, among "
        "Blender's own lines, for a program that runs this one (`diffhead export`)",
    )


class _Report:
    """How a command's outcome is printed: lines for a person (``text``), or the protocol's
    events for a program (``json``: a ``note`` per warning and a ``done`` with the ``files``
    written on stdout, where Blender's own prints land too; an error as the protocol's error line
    on stderr)."""

    def __init__(self, mode: str) -> None:
        self.json = mode == "json"

    def done(self, files: list[str], warnings: list[str]) -> None:
        from .diffhead_formats.protocol import DONE, NOTE, event_line

        if self.json:
            for warning in warnings:
                print(event_line({"event": NOTE, "message": warning}), flush=True)
            print(event_line({"event": DONE, "files": [str(f) for f in files]}), flush=True)
            return
        for warning in warnings:
            print(f"diffhead batch: warning: {warning}", file=sys.stderr)
        print("diffhead batch: wrote " + " and ".join(map(str, files)))

    def error(self, message: str) -> None:
        from .diffhead_formats.protocol import error_line

        print(
            error_line(message) if self.json else f"diffhead batch: error: {message}",
            file=sys.stderr,
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    parser = argparse.ArgumentParser(prog="blender_addon.command_line")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("import", help="import a bundle and save a .blend")
    p.add_argument("bundle")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--render", help="also render a PNG of the rigged head at a non-neutral expression"
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing --out / --render file"
    )
    _progress_option(p)
    p = sub.add_parser(
        "generate", help="optimise avatars for prompts, save a bundle and a .blend each"
    )
    p.add_argument("prompts", help="a prompt, or a text file with one prompt per line")
    p.add_argument("--out", required=True)
    p.add_argument(
        "--python", default=sys.executable, help="interpreter of the optimiser environment"
    )
    p.add_argument("--preset", default="paper")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="the optimiser's seed (part of each avatar's folder name)",
    )
    p = sub.add_parser("export", help="export a bundle as a rigged GLB / FBX or a posed OBJ")
    p.add_argument("bundle")
    p.add_argument("--format", choices=("glb", "fbx", "obj"), required=True)
    p.add_argument("--out", required=True)
    p.add_argument(
        "--expression",
        type=_floats,
        help="obj: expression coefficients, comma-separated (default 0)",
    )
    p.add_argument(
        "--pose", type=_floats, help="obj: 15 axis-angle values, root neck jaw left_eye right_eye"
    )
    p.add_argument(
        "--no-correctives",
        action="store_true",
        help="glb/fbx: leave out the pose-corrective morph targets",
    )
    p.add_argument(
        "--sequence",
        help="glb/fbx: a FLAME parameter sequence .npz to carry as the file's animation",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    _progress_option(p)
    # `-- OPTIONS` after generate's own options go to `diffhead generate` (argparse's REMAINDER
    # after the prompt would swallow --out too: docs/blender.md's example failed with "--out required")
    passthrough: list[str] = []
    if argv[:1] == ["generate"] and "--" in argv:
        cut = argv.index("--")
        argv, passthrough = argv[:cut], argv[cut + 1 :]
    args = parser.parse_args(argv)
    report = _Report(getattr(args, "progress", "text"))
    try:
        if args.command == "import":
            import_bundle(args.bundle, args.out, args.render, overwrite=args.overwrite)
            report.done([args.out] + ([args.render] if args.render else []), [])
            return 0
        if args.command == "generate":
            path = Path(args.prompts)
            prompts = (
                [l.strip() for l in path.read_text().splitlines() if l.strip()]
                if path.is_file()
                else [args.prompts]
            )
            owned = sorted(
                {a.split("=")[0] for a in passthrough}
                & {"--out", "--seed", "--seeds", "--preset", "--progress", "--resume"}
            )
            if owned:
                raise ValueError(
                    f"{', '.join(owned)}: give these as batch generate's own options (before --), "
                    "they name each avatar's folder"
                )
            return generate(prompts, args.out, args.python, passthrough, args.preset, args.seed)
        result = export_bundle(
            args.bundle,
            args.format,
            args.out,
            args.expression,
            args.pose,
            not args.no_correctives,
            args.sequence,
            args.overwrite,
        )
        report.done([str(result.path)], list(result.warnings))
        return 0
    except (RuntimeError, ValueError, OSError) as exc:
        report.error(str(exc))
        return 1
    finally:
        _release()


if __name__ == "__main__":
    sys.exit(main())
