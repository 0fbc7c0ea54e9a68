"""The rows of a batch: prompt, seed and per-row settings, read from a prompts file.

- ``.txt`` (or any other suffix): one prompt a line; blank lines and ``#`` comments skipped.
- ``.json``: a list of objects (or of strings), each with ``prompt``, optional ``seed`` and
  optional ``set``: ``{"section.key": value}`` or a list of ``"section.key=value"``.
- ``.csv``: a header with ``prompt``, optional ``seed``, and any ``section.key`` columns (an
  empty cell: the batch's setting); values are JSON where they parse as JSON, else text.

``--seeds N`` makes each prompt without its own seed N rows (seeds 0..N-1); ``--seed S`` gives
them seed S. Each row's folder is ``<slug>-<seed>`` (:func:`row_folder_names`).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

from diffhead_formats.constants import avatar_folder_name, prompt_slug
from diffhead_formats.jsontext import loads as json_loads

__all__ = ["BatchRow", "read_rows", "row_folder_names", "set_arguments"]


@dataclasses.dataclass(frozen=True)
class BatchRow:
    prompt: str
    seed: int
    overrides: tuple[str, ...] = ()  # "section.key=value" (JSON values), after the batch's own --set

    def key(self) -> str:
        """What identifies a row across re-runs (the manifest matches rows by it)."""
        return json.dumps([self.prompt, self.seed, list(self.overrides)])


def set_arguments(overrides) -> tuple[str, ...]:
    """``("--set", o1, "--set", o2, ...)``: overrides as ``diffhead generate`` arguments."""
    return tuple(a for o in overrides for a in ("--set", o))


def _override(path: Path, where: str, key: str, value: Any) -> str:
    if not isinstance(key, str) or "." not in key:
        raise ValueError(f"{path}: {where}: setting {key!r} must be section.key")
    return f"{key}={json.dumps(value)}"


def _json_cell(text: str) -> Any:
    try:
        return json_loads(text)
    except json.JSONDecodeError:
        return text


def _seed(path: Path, where: str, value: Any) -> int | None:
    if value is None or value == "":
        return None
    try:
        seed = int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {where}: seed {value!r} is not an integer") from None
    if seed < 0 or seed != float(value):
        raise ValueError(f"{path}: {where}: seed {value!r} must be a whole number >= 0")
    return seed


def _entries(path: Path) -> list[tuple[str, str, int | None, tuple[str, ...]]]:
    """``(where, prompt, seed or None, overrides)`` per entry of the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the prompts file ({exc})") from None
    out = []
    if path.suffix.lower() == ".json":
        try:
            data = json_loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, list):
            raise ValueError(f"{path}: expected a JSON list of rows, found a {type(data).__name__}")
        for i, item in enumerate(data):
            where = f"row {i + 1}"
            item = {"prompt": item} if isinstance(item, str) else item
            if not isinstance(item, dict) or not isinstance(item.get("prompt"), str):
                raise ValueError(f"{path}: {where}: expected an object with a 'prompt' string, found {item!r}")
            unknown = set(item) - {"prompt", "seed", "set"}
            if unknown:
                raise ValueError(f"{path}: {where}: unknown keys {sorted(unknown)} (rows have prompt, seed, set)")
            sets = item.get("set") or {}
            if isinstance(sets, dict):
                overrides = tuple(_override(path, where, k, v) for k, v in sets.items())
            elif isinstance(sets, list) and all(isinstance(s, str) and "=" in s for s in sets):
                overrides = tuple(sets)
            else:
                raise ValueError(f"{path}: {where}: 'set' must be an object or a list of section.key=value")
            out.append((where, item["prompt"], _seed(path, where, item.get("seed")), overrides))
    elif path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        if not reader.fieldnames or "prompt" not in reader.fieldnames:
            raise ValueError(f"{path}: the CSV needs a 'prompt' column (found {reader.fieldnames})")
        for i, record in enumerate(reader):
            where = f"line {i + 2}"
            overrides = tuple(_override(path, where, k, _json_cell(v)) for k, v in record.items()
                              if k not in ("prompt", "seed") and v not in (None, ""))
            out.append((where, record["prompt"] or "", _seed(path, where, record.get("seed")), overrides))
    else:
        for i, line in enumerate(text.splitlines()):
            line = line.strip()
            if line and not line.startswith("#"):
                out.append((f"line {i + 1}", line, None, ()))
    return out


def read_rows(path: str | Path, seeds: int | None = None, seed: int | None = None) -> list[BatchRow]:
    """The batch's rows, in file order (each prompt's seeds together). ``ValueError`` naming the
    file and line for anything malformed, before any avatar starts."""
    path = Path(path)
    if seeds is not None and seeds < 1:
        raise ValueError(f"--seeds {seeds}: must be at least 1")
    rows: list[BatchRow] = []
    for where, prompt, own_seed, overrides in _entries(path):
        if not prompt.strip():
            raise ValueError(f"{path}: {where}: empty prompt")
        if own_seed is not None:
            row_seeds = [own_seed]
        elif seeds is not None:
            row_seeds = list(range(seeds))
        else:
            row_seeds = [seed or 0]
        rows += [BatchRow(prompt.strip(), s, overrides) for s in row_seeds]
    if not rows:
        raise ValueError(f"{path}: no prompts (one a line; '#' starts a comment)")
    duplicates = {r.key() for r in rows if sum(q.key() == r.key() for q in rows) > 1}
    if duplicates:
        raise ValueError(f"{path}: the same row twice: {sorted(duplicates)[0]} (one avatar per prompt, seed and settings)")
    return rows


def row_folder_names(rows: list[BatchRow]) -> list[str]:
    """``<slug>-<seed>`` per row; rows whose slug and seed collide ("a zombie" and "A Zombie!", or
    one prompt with two settings) get the hash of their exact prompt, seed and settings too."""
    plain = [f"{prompt_slug(r.prompt)}-{r.seed}" for r in rows]
    return [name if plain.count(name) == 1 else f"{name}-{avatar_folder_name(r.key(), r.seed).rsplit('-', 1)[1]}"
            for name, r in zip(plain, rows)]
