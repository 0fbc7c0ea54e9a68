"""The optimiser's progress protocol and the shared naming rule, as both halves use them."""

from __future__ import annotations

import json

import numpy as np

from diffhead_formats.constants import avatar_folder_name, prompt_slug
from diffhead_formats.protocol import (
    CANCELLED_RETURNCODES,
    ERROR_PREFIX,
    EXIT_INTERRUPTED,
    PROGRESS,
    error_line,
    event_line,
    parse_event_line,
)


def test_an_event_line_round_trips_and_other_lines_are_not_events():
    event = {"event": PROGRESS, "iteration": 3, "losses": {"sds": np.float32(0.5)}}
    line = event_line(event)
    assert "\n" not in line and json.loads(line)["losses"]["sds"] == 0.5
    assert parse_event_line(line + "\n") == {
        "event": PROGRESS,
        "iteration": 3,
        "losses": {"sds": 0.5},
    }
    for other in (
        "",
        "Loading pipeline components...",
        "{not json",
        "[1, 2]",
        '{"iteration": 3}',
        '{"event"',
    ):
        assert parse_event_line(other) is None


def test_errors_and_exit_codes():
    assert (
        error_line("--out x: refused")
        == f"{ERROR_PREFIX} --out x: refused"
        == "diffhead: error: --out x: refused"
    )
    assert EXIT_INTERRUPTED in CANCELLED_RETURNCODES and -15 in CANCELLED_RETURNCODES


def test_one_slug_rule_and_one_folder_per_prompt_and_seed():
    assert prompt_slug("a, zombie") == prompt_slug("A Zombie!") == "a_zombie"
    assert prompt_slug("!!!") == "avatar" and len(prompt_slug("x" * 200)) == 48
    names = {avatar_folder_name(p, s) for p in ("a zombie", "A Zombie!") for s in (0, 1)}
    assert len(names) == 4 and all(n.startswith("a_zombie-") for n in names)
    # stable across processes and versions: a batch or a panel finds its avatars again by it
    assert avatar_folder_name("a zombie", 0) == "a_zombie-43edfb49"
    assert avatar_folder_name("a zombie", 1) == "a_zombie-30ca281b"


def test_durations_for_a_person():
    from diffhead_formats.protocol import duration_text

    assert [duration_text(s) for s in (0, 44.6, 89, 90, 3000, 5399, 5400, 158400)] == [
        "0 s",
        "45 s",
        "89 s",
        "2 min",
        "50 min",
        "90 min",
        "1.5 h",
        "44.0 h",
    ]
    assert {duration_text(s) for s in (None, float("nan"), -1, float("inf"), "x")} == {"?"}
