"""The rows of a batch: prompt, seed and per-row settings, read from a prompts file.

- ``.txt`` (or any other suffix): one prompt a line; blank lines and ``#`` comments skipped.
- ``.json``: a list of objects (or of strings), each with ``prompt``, optional ``seed`` and
  optional ``set``: ``{"section.key": value}`` or a list of ``"section.key=value"``.
- ``.csv``: a header with ``prompt``, optional ``seed``, and any ``section.key`` columns (an
  empty cell: the batch's setting); values are JSON where they parse as JSON, else text.

``--seeds N`` makes each prompt without its own seed N rows (seeds 0..N-1); ``--seed S`` gives
them seed S. Each row's folder is ``<slug>-<seed>`` (:func:`row_folder_names`).

A seed is a whole number in ``[0, 2^63)`` (the optimiser's ``run.seed``), never a boolean; a
row's seed is its ``seed``, so a row setting ``run.seed`` is refused (it would be overridden).
A batch has at most :data:`MAX_ROWS` rows, checked before any row list is built.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from collections import Counter
from pathlib import Path
from typing import Any

from diffhead_formats.constants import avatar_folder_name, prompt_slug
from diffhead_formats.jsontext import loads as json_loads
from diffhead_formats.manifest import row_key

__all__ = [
    "BatchRow",
    "MAX_ROWS",
    "MAX_SEED",
    "read_prompt_rows",
    "row_folder_names",
    "set_arguments",
]

#: rows in one batch (``--seeds`` included): the manifest is rewritten after every change, so its
#: cost grows with the square of the rows; 10,000 avatars are ~170 GPU-hours at the paper
#: preset's 1 minute target per avatar (a few days of a small cluster), a manifest of ~5 MB
MAX_ROWS = 10_000
#: seeds are ``run.seed`` values: ``[0, 2^63)`` (the optimiser's generator takes 64-bit seeds)
MAX_SEED = 2**63 - 1
#: a row's own seed is its ``seed``: a setting of it would be overridden by that seed
ROW_SEED_KEY = "run.seed"


@dataclasses.dataclass(frozen=True)
class BatchRow:
    prompt: str
    seed: int
    overrides: tuple[
        str, ...
    ] = ()  # "section.key=value" (JSON values), after the batch's own --set

    def key(self) -> str:
        """What identifies a row across re-runs (the manifest matches rows by it)."""
        return row_key(self.prompt, self.seed, self.overrides)


def set_arguments(overrides) -> tuple[str, ...]:
    """``("--set", o1, "--set", o2, ...)``: overrides as ``diffhead generate`` arguments."""
    return tuple(a for o in overrides for a in ("--set", o))


def _check_key(path: Path, where: str, key: Any) -> str:
    if not isinstance(key, str) or "." not in key:
        raise ValueError(f"{path}: {where}: setting {key!r} must be section.key")
    if key.strip() == ROW_SEED_KEY:
        raise ValueError(
            f"{path}: {where}: setting {ROW_SEED_KEY}: a row's seed is its 'seed' (its folder and its "
            'bundle are named by it); give "seed" instead'
        )
    return key


def _override(path: Path, where: str, key: Any, value: Any) -> str:
    return f"{_check_key(path, where, key)}={json.dumps(value)}"


def _json_cell(text: str) -> Any:
    try:
        return json_loads(text)
    except json.JSONDecodeError:
        return text


def _seed(path: Path, where: str, value: Any) -> int | None:
    """A row's seed: None (the batch's), or a whole number in ``[0, MAX_SEED]``; a boolean is
    not a number here (``True`` would otherwise become seed 1)."""
    if value is None or value == "":
        return None
    if isinstance(value, bool):
        raise ValueError(f"{path}: {where}: seed {value!r} is not an integer (a boolean)")
    try:
        seed = int(value)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{path}: {where}: seed {value!r} is not an integer") from None
    if seed < 0 or seed != float(value):
        raise ValueError(f"{path}: {where}: seed {value!r} must be a whole number >= 0")
    if seed > MAX_SEED:
        raise ValueError(f"{path}: {where}: seed {value!r} is above the largest seed, 2^63 - 1")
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
                raise ValueError(
                    f"{path}: {where}: expected an object with a 'prompt' string, found {item!r}"
                )
            unknown = set(item) - {"prompt", "seed", "set"}
            if unknown:
                raise ValueError(
                    f"{path}: {where}: unknown keys {sorted(unknown)} (rows have prompt, seed, set)"
                )
            sets = item.get("set") or {}
            if isinstance(sets, dict):
                overrides = tuple(_override(path, where, k, v) for k, v in sets.items())
            elif isinstance(sets, list) and all(isinstance(s, str) and "=" in s for s in sets):
                overrides = tuple(
                    f"{_check_key(path, where, s.split('=', 1)[0])}={s.split('=', 1)[1]}"
                    for s in sets
                )
            else:
                raise ValueError(
                    f"{path}: {where}: 'set' must be an object or a list of section.key=value"
                )
            out.append((where, item["prompt"], _seed(path, where, item.get("seed")), overrides))
    elif path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        if not reader.fieldnames or "prompt" not in reader.fieldnames:
            raise ValueError(f"{path}: the CSV needs a 'prompt' column (found {reader.fieldnames})")
        for i, record in enumerate(reader):
            where = f"line {i + 2}"
            overrides = tuple(
                _override(path, where, k, _json_cell(v))
                for k, v in record.items()
                if k not in ("prompt", "seed") and v not in (None, "")
            )
            out.append(
                (where, record["prompt"] or "", _seed(path, where, record.get("seed")), overrides)
            )
    else:
        for i, line in enumerate(text.splitlines()):
            line = line.strip()
            if line and not line.startswith("#"):
                out.append((f"line {i + 1}", line, None, ()))
    return out


def read_prompt_rows(
    path: str | Path, seeds: int | None = None, seed: int | None = None
) -> list[BatchRow]:
    """The batch's rows, in file order (each prompt's seeds together). ``ValueError`` naming the
    file and line for anything malformed, before any avatar starts."""
    path = Path(path)
    if seeds is not None and not 1 <= seeds <= MAX_ROWS:
        raise ValueError(
            f"--seeds {seeds}: must be 1 to {MAX_ROWS} (a batch has at most {MAX_ROWS} avatars)"
        )
    if seed is not None and not 0 <= seed <= MAX_SEED:
        raise ValueError(f"--seed {seed}: must be a whole number in [0, 2^63 - 1]")
    entries = _entries(path)
    count = sum(1 if own_seed is not None else (seeds or 1) for _, _, own_seed, _ in entries)
    if count > MAX_ROWS:
        raise ValueError(
            f"{path}: {count} avatars ({len(entries)} rows{f' x --seeds {seeds}' if seeds else ''}): a "
            f"batch has at most {MAX_ROWS}; split it into several batches"
        )
    rows: list[BatchRow] = []
    for where, prompt, own_seed, overrides in entries:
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
    duplicates = [key for key, n in Counter(r.key() for r in rows).items() if n > 1]
    if duplicates:
        raise ValueError(
            f"{path}: the same row twice: {sorted(duplicates)[0]} (one avatar per prompt, seed and settings)"
        )
    return rows


def row_folder_names(rows: list[BatchRow]) -> list[str]:
    """``<slug>-<seed>`` per row; rows whose slug and seed collide ("a zombie" and "A Zombie!", or
    one prompt with two settings) get the hash of their exact prompt, seed and settings too."""
    plain = [f"{prompt_slug(r.prompt)}-{r.seed}" for r in rows]
    counts = Counter(plain)
    return [
        name
        if counts[name] == 1
        else f"{name}-{avatar_folder_name(r.key(), r.seed).rsplit('-', 1)[1]}"
        for name, r in zip(plain, rows)
    ]
