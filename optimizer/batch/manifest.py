"""``DIR/manifest.json``: one entry per row, written atomically after every change.

Each entry: ``prompt``, ``seed``, ``settings`` (the row's overrides), ``folder``, ``status``
(``pending``: waiting to start, ``running``: its optimiser started, ``done``, ``failed``,
``interrupted``: stopped at its checkpoint by a signal to the batch), ``attempts`` (started),
``seconds`` (of all attempts), ``device``, ``bundle`` (the folder, once done), ``error`` (the
last failure's message); ``attempts`` and ``seconds`` count the latest batch run of that row.
A re-run reads it back: a ``done`` row whose bundle is still there is skipped; everything else
runs (an ``interrupted`` or ``running`` one, cut short, resumes from its checkpoint).

An existing manifest that is not one (not JSON, nested too deeply, rows of the wrong shape) is
refused with one line naming it, before anything is written or run: it is never replaced and
no bundle is touched (the user moves it away to start afresh).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from diffhead_formats.jsontext import loads as json_loads

from ..atomic import atomic_write
from .rows import BatchRow

__all__ = ["Entry", "Manifest", "STATUSES"]

STATUSES = ("pending", "running", "done", "failed", "interrupted")
VERSION = 1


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
        return BatchRow(self.prompt, self.seed, tuple(self.settings)).key()


#: an entry's fields and the types an earlier manifest must give them
_FIELDS = {"prompt": (str,), "seed": (int,), "settings": (list,), "folder": (str,), "status": (str,),
           "attempts": (int,), "seconds": (int, float), "device": (str, type(None)), "bundle": (str, type(None)),
           "error": (str, type(None))}


def _read_rows(path: Path) -> list[dict]:
    """The rows of the manifest at ``path``, each checked field by field; ``ValueError`` (one
    line naming the file) for anything else."""
    def refuse(why: str) -> ValueError:
        return ValueError(f"{path}: not a readable batch manifest ({why}); move it away to start afresh "
                          "(the bundles beside it are kept as they are)")

    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise refuse(str(exc)) from None
    try:
        data = json_loads(text)
    except ValueError as exc:
        raise refuse(str(exc)) from None
    if not isinstance(data, dict) or data.get("format") != "diffhead-batch" or not isinstance(data.get("rows"), list):
        raise refuse("expected an object with \"format\": \"diffhead-batch\" and a list of \"rows\"")
    for n, row in enumerate(data["rows"], 1):
        if not isinstance(row, dict) or set(row) != set(_FIELDS):
            raise refuse(f"row {n}: expected an object with {', '.join(_FIELDS)}")
        bad = next((k for k, types in _FIELDS.items() if not isinstance(row[k], types) or isinstance(row[k], bool)), None)
        if bad is not None:
            raise refuse(f"row {n}: {bad} {row[bad]!r}")
        if row["status"] not in STATUSES or not all(isinstance(o, str) for o in row["settings"]):
            raise refuse(f"row {n}: status {row['status']!r} or settings {row['settings']!r}")
    return data["rows"]


class Manifest:
    def __init__(self, path: Path, entries: list[Entry], settings: dict[str, Any]) -> None:
        self.path = path
        self.entries = entries
        self.settings = settings  # the batch's own settings (engine, preset, common overrides)

    @classmethod
    def for_rows(cls, path: Path, rows: list[BatchRow], folders: list[str], settings: dict[str, Any]) -> "Manifest":
        """Entries for ``rows``, carried over from an existing manifest where a row is the same."""
        earlier = {Entry(**e).key: e for e in _read_rows(path)} if path.is_file() else {}
        entries = []
        for row, folder in zip(rows, folders):
            entry = Entry(row.prompt, row.seed, list(row.overrides), folder)
            old = earlier.get(entry.key)
            if old is not None and old.get("folder") == folder:
                entry = Entry(**old)
                if entry.status == "running":  # the batch itself was cut short (SIGKILL)
                    entry.status = "pending"
            entries.append(entry)
        return cls(path, entries, settings)

    def write(self) -> None:
        counts = {s: sum(e.status == s for e in self.entries) for s in STATUSES}
        data = {"format": "diffhead-batch", "version": VERSION, "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "settings": self.settings, "counts": counts, "rows": [dataclasses.asdict(e) for e in self.entries]}
        with atomic_write(self.path, "w") as fh:
            json.dump(data, fh, indent=2)
