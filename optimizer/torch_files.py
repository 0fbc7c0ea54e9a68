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

__all__ = ["load_plain", "load_failure"]


def load_plain(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)``; torch's warning about the pickle protocol of a
    file it then refuses or reads is not the user's business and is silenced."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
        return torch.load(path, map_location=map_location, weights_only=True)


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
