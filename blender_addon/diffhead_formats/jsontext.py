"""JSON text from files anyone may have written (the standard library only).

``json.loads`` recurses once per level of nesting, so a few hundred kilobytes of ``[`` (a
document nested 100,000 deep) raise ``RecursionError``, which no ``except ValueError`` catches.
:func:`loads` reports that as what it is, invalid JSON (``json.JSONDecodeError``, a
``ValueError``), so every reader's own handler names the file in one line.
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["loads"]


def loads(text: str | bytes) -> Any:
    """``json.loads(text)``; a document nested too deeply to parse is a ``json.JSONDecodeError``
    ("nested too deeply") like any other invalid JSON."""
    try:
        return json.loads(text)
    except RecursionError:
        doc = text if isinstance(text, str) else ""
        raise json.JSONDecodeError("nested too deeply", doc, 0) from None
