"""The lines that tell a user what to run next, written the way they started diffhead.

A command printed as ``diffhead ...`` fails in a shell where the virtual environment is not
activated (``bash: diffhead: command not found``), so every such line starts with
:func:`invocation`: ``diffhead`` only where that name on ``PATH`` is this very program, else the
path the user typed (``.venv/bin/diffhead``), else ``python -m optimizer`` with this interpreter.
"""

from __future__ import annotations

import os
import shlex
import shutil
import sys
from pathlib import Path

__all__ = ["invocation", "after_generate", "after_batch"]


def _shown(path: Path) -> str:
    """``path`` relative to the working folder when it lies inside it, else absolute; quoted."""
    relative = os.path.relpath(path)
    return shlex.quote(relative if not relative.startswith("..") else str(path))


def invocation(argv0: str | None = None) -> str:
    """How to start this diffhead again from the user's shell (module docstring)."""
    argv0 = sys.argv[0] if argv0 is None else argv0
    program = Path(argv0)
    if program.name == "diffhead" and program.is_file():
        on_path = shutil.which("diffhead")
        if on_path and Path(on_path).resolve() == program.resolve():
            return "diffhead"
        return _shown(program.absolute())
    return f"{_shown(Path(sys.executable).absolute())} -m optimizer"


def after_generate(bundle: Path) -> list[str]:
    """After ``generate``: where the previews are, then the viewer and an export."""
    run = invocation()
    return [
        f"previews: {_shown(bundle / 'previews' / 'final.png')} (decoded views above, textureless below)",
        "next:",
        f"  {run} view {_shown(bundle)}                  # in the browser (once: {run} view --install-three)",
        f"  {run} export {_shown(bundle)} --out {_shown(bundle.with_suffix('.fbx'))}   # GLB, FBX or OBJ for an engine",
    ]


def after_batch(folder: Path, contact: Path | None) -> list[str]:
    """After ``batch``: the contact sheet of every avatar's preview, and how to look closer."""
    run = invocation()
    lines = [f"contact sheet: {_shown(contact)}"] if contact is not None else []
    return [
        *lines,
        "next:",
        f"  {run} view {_shown(folder)}/AVATAR       # one avatar in the browser",
        f"  {run} evaluate {_shown(folder)}/*/       # CLIP R-Precision of them all",
    ]
