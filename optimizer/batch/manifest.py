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

from diffhead_formats.manifest import (
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    STATUSES,
    Entry,
    read_manifest_entries,
)

from ..atomic import atomic_write
from .rows import BatchRow

__all__ = ["Entry", "Manifest", "STATUSES"]


class Manifest:
    def __init__(self, path: Path, entries: list[Entry], settings: dict[str, Any]) -> None:
        self.path = path
        self.entries = entries
        self.settings = settings  # the batch's own settings (engine, preset, common overrides)

    @classmethod
    def for_rows(
        cls, path: Path, rows: list[BatchRow], folders: list[str], settings: dict[str, Any]
    ) -> Manifest:
        """Entries for ``rows``, carried over from an existing manifest where a row is the same."""
        earlier = {Entry(**e).key: e for e in read_manifest_entries(path)} if path.is_file() else {}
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
        data = {
            "format": MANIFEST_FORMAT,
            "version": MANIFEST_VERSION,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "settings": self.settings,
            "counts": counts,
            "rows": [dataclasses.asdict(e) for e in self.entries],
        }
        with atomic_write(self.path, "w") as fh:
            json.dump(data, fh, indent=2)
