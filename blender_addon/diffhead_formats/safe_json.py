"""JSON text from a file the user gave, read so that any content ends in one ``ValueError``.

``json.loads`` raises ``RecursionError`` (not a ``ValueError``) on deeply nested text such as
``'[' * 100000``, and its messages do not name the file. :func:`loads_json` turns both into one
``ValueError`` that names the source, so a caller's usual ``except ValueError`` gives the user
one line. Standard library only (the add-on and the optimiser both use it).
"""

from __future__ import annotations

import json
from typing import Any

__all__ = ["loads_json"]


def loads_json(text: str, source: str) -> Any:
    """The value of the JSON ``text`` read from ``source`` (a path, for the messages);
    ``ValueError`` naming ``source`` when it is not JSON or nests too deeply for the parser
    (CPython's decoder recurses once per list or object level)."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError(f"{source}: not a usable JSON file (lists or objects nested too deeply)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{source}: not valid JSON ({exc})") from None
