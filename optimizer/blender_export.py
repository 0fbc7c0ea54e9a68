"""Blender's side from the command line: the add-on's own importer and exporter
(``blender_addon.command_line``) in a child Python that has ``bpy``, with the add-on on its path.

``diffhead export``, the demo's Blender step and ``diffhead view BUNDLE`` all go through
:func:`run_blender_batch`, so they work from any folder (the add-on lies beside this package in a
clone; it is never imported here, and neither is bpy). The child reports in the protocol
(``--progress json``: a ``note`` per warning, ``done`` with the files written; an error as the
protocol's error line), which keeps Blender's own prints (the Draco encoder's INFO lines,
"Armature must be the parent of skinned mesh") apart: they are kept for the error message, or
passed to stderr with ``verbose``, and never reach stdout.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import sys
from pathlib import Path

from diffhead_formats.child import OptimiserProcess
from diffhead_formats.protocol import DONE, ERROR_PREFIX, NOTE

__all__ = [
    "ExportError",
    "BlenderResult",
    "ADDON_DIR",
    "FORMATS",
    "blender_problem",
    "run_blender_batch",
    "export_bundle",
    "export_format",
]

#: the add-on, beside this package in a clone of the repository
ADDON_DIR = Path(__file__).resolve().parents[1] / "blender_addon"
FORMATS = ("glb", "fbx", "obj")


class ExportError(ValueError):
    """The Blender step cannot run or failed; the message names the file or the fix."""


@dataclasses.dataclass
class BlenderResult:
    files: list[str]  # what the child wrote
    warnings: list[str]  # what the written files could not carry
    log: list[str]  # Blender's own lines (stdout and stderr), for a failure's message


def blender_problem(python: str = sys.executable) -> str | None:
    """Why the Blender step cannot run with ``python`` (None when it can): the add-on is not
    beside this installation, or this Python has no ``bpy`` (another ``python`` is trusted, and
    its failure reported when it runs)."""
    if not (ADDON_DIR / "batch.py").is_file():
        return (
            f"the Blender add-on is not beside this installation ({ADDON_DIR}): run diffhead from a clone of "
            "the repository (pip install -e .), or export in Blender (Diffhead panel > Export)"
        )
    if python == sys.executable and importlib.util.find_spec("bpy") is None:
        return (
            "this Python has no bpy, Blender's module: pip install 'bpy==5.0.1' (the `blender` extra; it needs "
            "numpy < 2), or give --python with an environment that has it"
        )
    return None


def run_blender_batch(
    command: str, *arguments: str, python: str = sys.executable, verbose: bool = False
) -> BlenderResult:
    """``python -m blender_addon.command_line COMMAND ARGUMENTS --progress json``, from any folder;
    :class:`ExportError` when it cannot start or fails (with the child's error, else the last lines
    of its log). ``verbose``: Blender's own lines go to stderr as they come."""
    problem = blender_problem(python)
    if problem is not None:
        raise ExportError(problem)
    path = os.pathsep.join([str(ADDON_DIR.parent), *filter(None, [os.environ.get("PYTHONPATH")])])
    process = OptimiserProcess(
        [
            python,
            "-m",
            "blender_addon.command_line",
            command,
            *map(str, arguments),
            "--progress",
            "json",
        ],
        env={"PYTHONPATH": path},
        keep_stderr=not verbose,
    )
    log: list[str] = []

    def other(line: str) -> None:
        if verbose:
            print(line.rstrip(), file=sys.stderr, flush=True)
        else:
            log.append(line.rstrip())

    try:
        process.start()
    except OSError as exc:
        raise ExportError(f"could not start {python}: {exc}") from None
    files: list[str] = []
    warnings: list[str] = []
    try:
        for event in process.events(other=other):
            if event.get("event") == NOTE:
                warnings.append(str(event.get("message", "")))
            elif event.get("event") == DONE:
                files = [str(f) for f in event.get("files", [])]
        code = process.wait()
    except BaseException:
        process.kill()
        process.wait()
        raise
    log += process.stderr_lines
    if code != 0 or not files:
        error = process.error(tail=5)
        if error.startswith(ERROR_PREFIX):  # the add-on's own message names the file and the fix
            raise ExportError(error[len(ERROR_PREFIX) :].strip())
        tail = "\n".join(line for line in log if line.strip())[-800:]
        raise ExportError(f"Blender's {command} failed (exit {code}): {tail or error}")
    return BlenderResult(files, warnings, log)


def export_format(out: str, fmt: str | None) -> str:
    """The format to write: ``fmt``, else the one ``out``'s suffix names (``ExportError`` when
    neither says, or they disagree)."""
    suffix = Path(out).suffix.lower().lstrip(".")
    if fmt is None:
        if suffix not in FORMATS:
            raise ExportError(
                f"--out {out}: give --format ({'/'.join(FORMATS)}) or end the file name in "
                f"{', '.join('.' + f for f in FORMATS)}"
            )
        return suffix
    if suffix in FORMATS and suffix != fmt:
        raise ExportError(
            f"--out {out} ends in .{suffix}, but --format is {fmt}: name the file .{fmt}"
        )
    return fmt


def export_bundle(
    bundle: str | os.PathLike,
    out: str | os.PathLike,
    fmt: str | None = None,
    sequence: str | None = None,
    expression: str | None = None,
    pose: str | None = None,
    correctives: bool = True,
    overwrite: bool = False,
    python: str = sys.executable,
    verbose: bool = False,
) -> BlenderResult:
    """Export ``bundle`` as a rigged GLB / FBX (``sequence``: a FLAME parameter sequence as its
    animation) or a posed OBJ (``expression``, ``pose``: comma-separated values) to ``out``.
    The bundle and the sequence are read here first, so that a broken one is named before
    Blender starts."""
    from diffhead_formats.bundle import read_bundle

    fmt = export_format(str(out), fmt)
    if not overwrite and (os.path.lexists(out)):
        raise ExportError(
            f"--out {out}: exists; give --overwrite to replace it, or choose another name"
        )
    read_bundle(bundle)
    if sequence is not None:
        from diffhead_formats.sequence import load_sequence

        load_sequence(sequence)
    arguments = [str(Path(bundle).resolve()), "--format", fmt, "--out", str(Path(out).resolve())]
    if sequence is not None:
        arguments += ["--sequence", str(Path(sequence).resolve())]
    for flag, values in (("--expression", expression), ("--pose", pose)):
        if values is not None:
            arguments.append(
                f"{flag}={values}"
            )  # "=": a value that starts with "-" is not an option
    if not correctives:
        arguments.append("--no-correctives")
    if overwrite:
        arguments.append("--overwrite")
    return run_blender_batch("export", *arguments, python=python, verbose=verbose)
