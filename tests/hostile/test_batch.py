"""Hostile batch inputs (issue 24): prompts files, rows, seeds and manifests.

Refused inputs are data, ``(name, files, argv, fragment)``: ``files`` (name -> text) are written
into ``tmp``, together with a finished-looking row folder ``cast/a_zombie-0/`` holding a file of
the user's; ``diffhead batch`` then runs in this process (``optimizer.cli.main``) and must exit 2
with ``fragment`` in its one ``diffhead: error:`` line, no traceback, every file in ``tmp``
byte for byte as it was and nothing new (no ``cast/`` contents, no manifest, no ``OUT.run``).
A corrupt manifest in particular never costs a row its bundle.

Row settings the batch would otherwise override are refused for that row alone (exit 1, the
row ``failed`` with the message, nothing run); a row's own setting of a key that a batch flag
also sets is applied (the row's value wins, so a bad one fails that row).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from optimizer.cli import main
from tests.batch.helpers import smoke_args

_MANIFEST_ROW = {
    "prompt": "a zombie",
    "seed": 0,
    "settings": [],
    "folder": "a_zombie-0",
    "status": "done",
    "attempts": 1,
    "seconds": 1.0,
    "device": None,
    "bundle": None,
    "error": None,
}


def _manifest(**row_changes) -> str:
    return json.dumps(
        {"format": "diffhead-batch", "version": 1, "rows": [{**_MANIFEST_ROW, **row_changes}]}
    )


# (name, files, extra argv, fragment of the error line); the prompts file is {p} (p.txt unless given)
REFUSED = [
    (
        "seeds beyond the row limit",
        {},
        ["--seeds", "100000000000"],
        "--seeds 100000000000: must be 1 to 10000 (a batch has at most 10000 avatars)",
    ),
    (
        "seeds times prompts beyond the row limit",
        {"p.txt": "a zombie\na ghost\n"},
        ["--seeds", "6000"],
        "12000 avatars (2 rows x --seeds 6000): a batch has at most 10000",
    ),
    (
        "--seed above 2^63 - 1",
        {},
        ["--seed", str(2**63)],
        f"--seed {2**63}: must be a whole number in [0, 2^63 - 1]",
    ),
    (
        "a boolean seed",
        {"p.json": '[{"prompt": "a zombie", "seed": true}]'},
        [],
        "row 1: seed True is not an integer (a boolean)",
    ),
    (
        "a seed above 2^63 - 1",
        {"p.json": json.dumps([{"prompt": "a zombie", "seed": 2**63}])},
        [],
        f"row 1: seed {2**63} is above the largest seed",
    ),
    (
        "run.seed in a row's set",
        {"p.json": '[{"prompt": "a zombie", "set": {"run.seed": "x"}}]'},
        [],
        "row 1: setting run.seed: a row's seed is its 'seed'",
    ),
    (
        "run.seed in a row's set list",
        {"p.json": '[{"prompt": "a zombie", "seed": 1, "set": ["run.seed=2"]}]'},
        [],
        "row 1: setting run.seed: a row's seed is its 'seed'",
    ),
    (
        "run.seed as a CSV column",
        {"p.csv": "prompt,run.seed\na zombie,3\n"},
        [],
        "line 2: setting run.seed: a row's seed is its 'seed'",
    ),
    (
        "run.seed in the batch's --set",
        {},
        ["--set", "run.seed=5"],
        "--set run.seed: each avatar's seed is its row's",
    ),
    # (deeply nested prompts and manifest files: tests/hostile/test_files.py's json family)
    (
        "a manifest that is a list",
        {"cast/manifest.json": "[]"},
        [],
        'manifest.json: not a readable batch manifest (expected an object with "format": "diffhead-batch"',
    ),
    (
        "a manifest row that is not an object",
        {"cast/manifest.json": '{"format": "diffhead-batch", "rows": [1]}'},
        [],
        "manifest.json: not a readable batch manifest (row 1: expected an object with prompt, seed",
    ),
    (
        "a manifest row with text attempts",
        {"cast/manifest.json": _manifest(attempts="x")},
        [],
        "manifest.json: not a readable batch manifest (row 1: attempts 'x')",
    ),
    (
        "a manifest row with an unknown status",
        {"cast/manifest.json": _manifest(status="finished")},
        [],
        "manifest.json: not a readable batch manifest (row 1: status 'finished'",
    ),
    (
        "a manifest row with a boolean seed",
        {"cast/manifest.json": _manifest(seed=True)},
        [],
        "manifest.json: not a readable batch manifest (row 1: seed True)",
    ),
]


def _write(tmp: Path, files: dict) -> Path:
    prompts = tmp / "p.txt"
    for name, text in files.items():
        path = tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        if not name.startswith("cast/"):
            prompts = path
    if not prompts.exists():
        prompts.write_text("a zombie\n")
    # a row's folder with something of the user's: a refusal must leave it as it is
    mine = tmp / "cast" / "a_zombie-0"
    mine.mkdir(parents=True, exist_ok=True)
    (mine / "notes.txt").write_text("mine\n")
    return prompts


def _snapshot(tmp: Path) -> dict:
    return {
        str(p.relative_to(tmp)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(tmp.rglob("*"))
    }


@pytest.mark.parametrize("name, files, extra, fragment", REFUSED, ids=[c[0] for c in REFUSED])
def test_refused_batch_inputs(
    tmp_path, capsys, offline_models, standin_path, name, files, extra, fragment
):
    prompts = _write(tmp_path, files)
    before = _snapshot(tmp_path)
    code = main(
        [
            "batch",
            str(prompts),
            "--out",
            str(tmp_path / "cast"),
            *smoke_args(offline_models, standin_path),
            *extra,
        ]
    )
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("diffhead: error: ") and fragment in lines[0], (
        err
    )
    assert (
        _snapshot(tmp_path) == before
    )  # nothing changed, nothing new: the user's folder is intact


# (name, the row's "set", extra argv, fragment of the row's error): the row fails alone, unrun
ROW_REFUSED = [
    (
        "a schedule length under the batch's --iterations",
        {"schedule.iterations": 50},
        ["--iterations", "12"],
        "setting schedule.iterations: the batch's --iterations 12 sets the schedule of every avatar",
    ),
    (
        "a row's segmenter over the batch's --segmenter",
        {"segment.kind": "bogus"},
        [],
        "segment.kind",
    ),
    ("a row's device over the batch's --device", {"run.device": "tpu"}, [], "run.device"),
]


@pytest.mark.parametrize(
    "name, sets, extra, fragment", ROW_REFUSED, ids=[c[0] for c in ROW_REFUSED]
)
def test_row_settings_are_applied_or_refused(
    tmp_path, capsys, offline_models, standin_path, name, sets, extra, fragment
):
    prompts = tmp_path / "p.json"
    prompts.write_text(json.dumps([{"prompt": "a zombie", "set": sets}]))
    out = tmp_path / "cast"
    code = main(
        [
            "batch",
            str(prompts),
            "--out",
            str(out),
            *smoke_args(offline_models, standin_path),
            *extra,
        ]
    )
    err = capsys.readouterr().err
    assert code == 1, err
    row = json.loads((out / "manifest.json").read_text())["rows"][0]
    assert row["status"] == "failed" and row["attempts"] == 0 and fragment in row["error"], row
    assert f"'a zombie' (seed 0) failed: {row['error']}" in err
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]  # nothing ran
