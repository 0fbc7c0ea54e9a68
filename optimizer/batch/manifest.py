"""``DIR/manifest.json``: one entry per row, written atomically after every change.

Each entry: ``prompt``, ``seed``, ``settings`` (the row's overrides), ``folder``, ``status``
(``pending``, ``running``, ``done``, ``failed``), ``attempts``, ``seconds`` (of all attempts),
``device``, ``bundle`` (the folder, once done), ``error`` (the last failure's message);
``attempts`` and ``seconds`` count the latest batch run of that row.
A re-run reads it back: a ``done`` row whose bundle is still there is skipped; everything else
runs (a ``running`` one was cut short: it resumes from its checkpoint).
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

STATUSES = ("pending", "running", "done", "failed")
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


class Manifest:
    def __init__(self, path: Path, entries: list[Entry], settings: dict[str, Any]) -> None:
        self.path = path
        self.entries = entries
        self.settings = settings  # the batch's own settings (engine, preset, common overrides)

    @classmethod
    def for_rows(cls, path: Path, rows: list[BatchRow], folders: list[str], settings: dict[str, Any]) -> "Manifest":
        """Entries for ``rows``, carried over from an existing manifest where a row is the same."""
        earlier: dict[str, dict] = {}
        if path.is_file():
            try:
                data = json_loads(path.read_text())
                if not isinstance(data, dict) or not isinstance(data.get("rows", []), list):
                    raise ValueError(f"expected an object with a list of 'rows', found a {type(data).__name__}")
                earlier = {Entry(**e).key: e for e in data.get("rows", [])}
            except (OSError, ValueError, TypeError) as exc:
                raise ValueError(f"{path}: not a readable batch manifest ({exc}); move it away to start afresh") from None
        entries = []
        for row, folder in zip(rows, folders):
            entry = Entry(row.prompt, row.seed, list(row.overrides), folder)
            old = earlier.get(entry.key)
            if old is not None and old.get("folder") == folder:
                entry = Entry(**old)
                if entry.status == "running":  # the batch itself was cut short
                    entry.status = "pending"
            entries.append(entry)
        return cls(path, entries, settings)

    def write(self) -> None:
        counts = {s: sum(e.status == s for e in self.entries) for s in STATUSES}
        data = {"format": "diffhead-batch", "version": VERSION, "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "settings": self.settings, "counts": counts, "rows": [dataclasses.asdict(e) for e in self.entries]}
        with atomic_write(self.path, "w") as fh:
            json.dump(data, fh, indent=2)
