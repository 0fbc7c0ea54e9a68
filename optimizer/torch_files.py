"""Reading the torch files diffhead writes (``checkpoint.pt``, ``avatar_state.pt``), which may
come from anywhere: ``torch.load(weights_only=True)`` only (tensors, numbers, strings and
containers; never an object, never code), and a refusal said in one line of our own.

torch's own refusal is a dozen lines whose first advice is to re-run with
``weights_only=False``, which would run whatever the file holds: :func:`load_failure` names
what the file holds instead, and never repeats that advice.
"""

from __future__ import annotations

import os
import re
import warnings
from typing import Any

import torch

__all__ = ["load_plain", "load_failure", "save_checkpoint_file"]


def load_plain(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``; torch's warning about the pickle protocol of a
    file it then refuses or reads is not the user's business and is silenced."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
        return torch.load(path, map_location=map_location, weights_only=True)


def save_checkpoint_file(path: str | os.PathLike, state: Any) -> None:
    """``torch.save(state)`` to ``path`` atomically. A failed write (a full disk) leaves the
    previous file as it was and raises ``OSError`` saying so: torch reports a failed write as
    a ``RuntimeError`` from its zip writer."""
    from pathlib import Path

    from .atomic import atomic_write

    path = Path(path)
    try:
        with atomic_write(path) as fh:
            torch.save(state, fh)
    except (OSError, RuntimeError) as exc:
        if path.is_file():
            then = "the previous checkpoint is kept; free disk space and continue with --resume"
        else:
            then = "there is no earlier checkpoint to resume from; free disk space and run again"
        raise OSError(
            f"{path}: could not write the checkpoint ({str(exc).splitlines()[0][:200]}); {then}"
        ) from None


def load_failure(exc: BaseException) -> str:
    """One line for why :func:`load_plain` failed: ``"refused: it holds posix.system, ..."`` for
    a file torch's allow-list refused, else the exception's type and first line."""
    text = str(exc)
    if text.startswith("Weights only load failed"):
        name = re.search(r"GLOBAL ([\w.]+)", text)
        opcode = re.search(r"Unsupported operand (\d+)", text)
        what = (
            f"it holds {name.group(1)}, which is not a tensor or plain data"
            if name
            else f"it uses pickle opcode {opcode.group(1)}, which no tensor file needs"
            if opcode
            else "it holds objects other than tensors and plain data"
        )
        return f"refused: {what} (nothing in it was run)"
    line = text.strip().splitlines()[0][:200] if text.strip() else "no detail"
    return f"{type(exc).__name__}: {line}"
