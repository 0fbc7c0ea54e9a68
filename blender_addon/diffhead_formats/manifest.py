"""A batch's ``DIR/manifest.json``, as both halves read it (standard library only).

The batch (``optimizer.batch.manifest``) writes it; the Blender batch reads back each row's
outcome. One entry per row: ``prompt``, ``seed``, ``settings`` (the row's overrides), ``folder``,
``status`` (:data:`STATUSES`), ``attempts``, ``seconds``, ``device``, ``bundle``, ``error``
(docs/cli.md, "Many avatars: diffhead batch"). A file that is not one is refused with one line naming it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from .jsontext import loads as json_loads

__all__ = [
    "Entry",
    "STATUSES",
    "MANIFEST_FORMAT",
    "MANIFEST_VERSION",
    "row_key",
    "read_manifest_entries",
    "read_entries",
]

MANIFEST_FORMAT = "diffhead-batch"
MANIFEST_VERSION = 1
STATUSES = ("pending", "running", "done", "failed", "interrupted")


def row_key(prompt: str, seed: int, settings) -> str:
    """What identifies a row across re-runs (the manifest matches rows by it)."""
    return json.dumps([prompt, seed, list(settings)])


@dataclasses.dataclass
class Entry:
    prompt: str
    seed: int
    settings: list[str]
    folder: str
    status: str = "pending"
    attempts: int = 0
    seconds: float = 0.0
    device: str | None = None
    bundle: str | None = None
    error: str | None = None

    @property
    def key(self) -> str:
        return row_key(self.prompt, self.seed, self.settings)


#: an entry's fields and the types an earlier manifest must give them
_FIELDS = {
    "prompt": (str,),
    "seed": (int,),
    "settings": (list,),
    "folder": (str,),
    "status": (str,),
    "attempts": (int,),
    "seconds": (int, float),
    "device": (str, type(None)),
    "bundle": (str, type(None)),
    "error": (str, type(None)),
}


def read_manifest_entries(path: Path) -> list[dict]:
    """The rows of the manifest at ``path``, each checked field by field; ``ValueError`` (one
    line naming the file) for anything else."""

    def refuse(why: str) -> ValueError:
        return ValueError(
            f"{path}: not a readable batch manifest ({why}); move it away to start afresh "
            "(the bundles beside it are kept as they are)"
        )

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise refuse(str(exc)) from None
    try:
        data = json_loads(text)
    except ValueError as exc:
        raise refuse(str(exc)) from None
    if (
        not isinstance(data, dict)
        or data.get("format") != MANIFEST_FORMAT
        or not isinstance(data.get("rows"), list)
    ):
        raise refuse('expected an object with "format": "diffhead-batch" and a list of "rows"')
    for n, row in enumerate(data["rows"], 1):
        if not isinstance(row, dict) or set(row) != set(_FIELDS):
            raise refuse(f"row {n}: expected an object with {', '.join(_FIELDS)}")
        bad = next(
            (
                k
                for k, types in _FIELDS.items()
                if not isinstance(row[k], types) or isinstance(row[k], bool)
            ),
            None,
        )
        if bad is not None:
            raise refuse(f"row {n}: {bad} {row[bad]!r}")
        if row["status"] not in STATUSES or not all(isinstance(o, str) for o in row["settings"]):
            raise refuse(f"row {n}: status {row['status']!r} or settings {row['settings']!r}")
    return data["rows"]


def read_entries(path: str | Path) -> list[Entry]:
    """The manifest at ``path`` as its entries (``ValueError`` naming it, for anything else)."""
    return [Entry(**row) for row in read_manifest_entries(Path(path))]
