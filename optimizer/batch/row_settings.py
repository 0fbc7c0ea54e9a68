"""What each avatar of a batch runs with: the batch's own arguments, then its row's.

Every avatar is a ``generate`` child (``avatar_run.py``). It gets the batch's options of
:data:`BATCH_OPTIONS` as options, then as ``--set`` the batch's own ``--set`` and its setting
flags (a flag wins, as in ``generate``), then its row's settings (a row's own value wins), and
its seed last. The command line builds the row's config from the same list
(:func:`row_overrides`) to check it before anything runs.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from .rows import set_arguments

__all__ = [
    "BATCH_OPTIONS",
    "override_key",
    "common_arguments",
    "check_row_applies",
    "row_overrides",
]

#: generate options a batch passes to every avatar as options (``(attribute, flag)``; the
#: per-avatar ones, prompt, seed and --out, are its own)
BATCH_OPTIONS = (("preset", "--preset"), ("iterations", "--iterations"), ("config", "--config"))


def override_key(override: str) -> str:
    """``"section.key"`` of a ``"section.key=value"`` override."""
    return override.split("=", 1)[0].strip()


def common_arguments(
    options: dict[str, object], sets: Iterable[str], flags: Iterable[str]
) -> tuple[str, ...]:
    """The generate arguments every avatar of the batch gets, before its row's ``--set``:
    ``options`` (attribute -> value of :data:`BATCH_OPTIONS`, None when not given), then the
    batch's ``--set`` overrides and its setting flags' overrides, as ``--set``."""
    given = [
        a
        for name, flag in BATCH_OPTIONS
        if options.get(name) is not None
        for a in (flag, str(options[name]))
    ]
    return (*given, *set_arguments([*sets, *flags]))


def check_row_applies(row, iterations: int | None) -> None:
    """Refuse (``ValueError``) a row setting that its avatar would not run with: the schedule
    lengths that the batch's ``--iterations`` sets after every ``--set``. (``run.seed`` is refused
    when the file is read; every other row setting comes last and is applied.)"""
    from ..train.config import SCALED_SCHEDULE_KEYS

    scaled = {f"schedule.{k}" for k in ("iterations", *SCALED_SCHEDULE_KEYS)}
    clash = [override_key(o) for o in row.overrides if override_key(o) in scaled]
    if iterations is not None and clash:
        raise ValueError(
            f"setting {clash[0]}: the batch's --iterations {iterations} sets the schedule of every "
            "avatar (it would override this); drop one of them"
        )


def row_overrides(sets: Iterable[str], flags: Iterable[str], row) -> list[str]:
    """The overrides a row's avatar applies, in its ``generate``'s order: the batch's ``--set``
    and flags (:func:`common_arguments`), the row's settings, its seed last."""
    return [*sets, *flags, *row.overrides, f"run.seed={json.dumps(row.seed)}"]
