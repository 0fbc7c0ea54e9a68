"""Hostile tests of the output policy (issue 15, items 1, 5 and 7): a user's files are never
deleted or replaced, a pending run is never overwritten, one run per output, and an
interrupted bundle write is recovered.

The CLI cases are data: each is a setup, the arguments after ``generate x --out OUT``, the
expected exit code and message fragment, and the files whose bytes must be unchanged
afterwards. They are refused before any model loads (a few seconds each, no models given).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from diffhead_formats.bundle import read_bundle
from optimizer.bundle.writer import write_bundle
from optimizer.outputs import MARKER, OutputError, OutputLock, clean_run_dir, recover_leftovers
from optimizer.train.checkpoint import check_outputs
from optimizer.train.config import build_config
from optimizer.train.loop import Trainer
from tests.flame_files import random_bundle_rig

REPO = Path(__file__).resolve().parents[2]


def _rig():
    return random_bundle_rig(num_components=4)


def _bundle(folder: Path, prompt: str = "x", seed: int = 0) -> Path:
    return write_bundle(
        folder,
        {"prompt": prompt, "config": {"run": {"seed": seed}}},
        _rig(),
        np.zeros((8, 8, 3), np.uint8),
        np.zeros((4, 8, 8), np.float32),
    )


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (hidden ones too) -> its bytes."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def _checkpoint(run_dir: Path, prompt="x", iteration=11) -> None:
    config = build_config(prompt, "smoke").to_dict()
    run_dir.mkdir(parents=True)
    (run_dir / ".diffhead-run").touch()  # as a run makes it
    torch.save({"config": config, "iteration": iteration}, run_dir / "checkpoint.pt")


# -- the CLI cases ---------------------------------------------------------------------------------


def _thesis(tmp):
    (tmp / "d").mkdir()
    (tmp / "d" / "thesis.txt").write_text("thesis")


def _file(tmp):
    (tmp / "d").write_text("my notes")


def _other_avatar(tmp):
    _bundle(tmp / "d", prompt="a vampire", seed=3)


def _pending(tmp):
    _checkpoint(tmp / "d.run")


def _foreign_run_dir(tmp):
    (tmp / "d.run").mkdir()
    (tmp / "d.run" / "draft.docx").write_text("mine")


def _unmarked_run_dir_with_our_names(tmp):
    """Issue 24 D4: a folder of the user's that happens to use only names a run writes."""
    (tmp / "d.run" / "previews").mkdir(parents=True)
    (tmp / "d.run" / "previews" / "shot.png").write_bytes(b"my render")
    (tmp / "d.run" / "standin").mkdir()
    (tmp / "d.run" / "standin" / "head.obj").write_text("my head")


def _inside_another_bundle(tmp):
    """Issue 24 D3: --out d/inner where d is a bundle (of the same prompt and seed, even)."""
    _bundle(tmp / "d")


CASES = [  # id, setup, extra arguments, exit code, message fragment
    ("non-bundle-folder", _thesis, [], 2, "exists and is not a diffhead bundle (holds thesis.txt)"),
    (
        "non-bundle-folder-overwrite",
        _thesis,
        ["--overwrite"],
        2,
        "never deletes it, even with --overwrite",
    ),
    ("a-file", _file, [], 2, "exists and is a file, not a diffhead bundle folder"),
    ("a-file-overwrite", _file, ["--overwrite"], 2, "never replaces it"),
    (
        "another-avatar",
        _other_avatar,
        [],
        2,
        "holds the avatar of 'a vampire' (seed 3), not of 'x' (seed 0)",
    ),
    ("pending-checkpoint", _pending, [], 2, "a pending run ('x', seed 0, at iteration 11 of 24)"),
    (
        "foreign-run-folder",
        _foreign_run_dir,
        [],
        2,
        "is not diffhead's run folder (holds draft.docx)",
    ),
    (
        "foreign-run-folder-resume",
        _foreign_run_dir,
        ["--resume"],
        2,
        "is not diffhead's run folder",
    ),
    (
        "unmarked-run-folder-with-our-names",
        _unmarked_run_dir_with_our_names,
        [],
        2,
        "is not diffhead's run folder (holds previews, standin) without its .diffhead-run marker",
    ),
    (
        "inside-another-bundle",
        _inside_another_bundle,
        ["--overwrite"],
        2,
        "is inside the diffhead bundle",
    ),
    (
        "unmarked-run-folder-with-our-names-resume",
        _unmarked_run_dir_with_our_names,
        ["--resume"],
        2,
        "touch",
    ),
]


def _generate(tmp: Path, *extra: str, out: str = "d") -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "optimizer",
            "generate",
            "x",
            "--out",
            str(tmp / out),
            "--preset",
            "smoke",
            "--device",
            "cpu",
            "--model",
            str(tmp / "no-model"),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_generate_refuses_and_changes_nothing(tmp_path, case):
    _, setup, extra, code, message = case
    setup(tmp_path)
    before = _snapshot(tmp_path)
    names = sorted(os.listdir(tmp_path))
    result = _generate(tmp_path, *extra, out="d/inner" if setup is _inside_another_bundle else "d")
    assert result.returncode == code, result.stderr[-2000:]
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("diffhead: error: ") and message in err[0], (
        result.stderr
    )
    assert (
        _snapshot(tmp_path) == before
    )  # every byte of the user's files, the checkpoint's included
    assert (
        sorted(os.listdir(tmp_path)) == names
    )  # nothing added beside --out (no hidden .old / .tmp, no .run)


def test_a_second_run_into_a_locked_output_is_refused(tmp_path):
    (tmp_path / "d.run").mkdir()
    (tmp_path / "d.run" / ".diffhead-run").touch()  # as the first run made it
    with OutputLock(tmp_path / "d.run"):  # this process is "the first run"
        result = _generate(tmp_path)
        assert (
            result.returncode == 2
            and f"another diffhead run (pid {os.getpid()} on" in result.stderr
        )
        with pytest.raises(OutputError, match=f"pid {os.getpid()}"):
            check_outputs(tmp_path / "d", build_config("x", "smoke"))
    assert not (tmp_path / "d.run" / "lock").exists()  # released and removed
    check_outputs(tmp_path / "d", build_config("x", "smoke"))  # free again


def test_a_lock_left_by_a_dead_run_is_taken_over_with_a_note(tmp_path):
    run_dir = tmp_path / "d.run"
    run_dir.mkdir()
    # a holder killed hard: its lock file stays, its flock died with it
    subprocess.run(
        [
            sys.executable,
            "-c",
            "import os, sys; from optimizer.outputs import OutputLock; "
            f"OutputLock({str(run_dir)!r}).acquire(); os._exit(9)",
        ],
        cwd=REPO,
        check=False,
    )
    holder = json.loads((run_dir / "lock").read_text())["pid"]
    lock = OutputLock(run_dir).acquire()
    assert any(f"left by pid {holder}" in n for n in lock.notes)
    lock.release()


# -- what generate accepts -----------------------------------------------------------------------


def test_generate_accepts_new_empty_and_own_outputs(tmp_path):
    config = build_config("x", "smoke")
    assert check_outputs(tmp_path / "new", config) == []
    (tmp_path / "empty").mkdir()
    assert check_outputs(tmp_path / "empty", config) == []
    _bundle(tmp_path / "mine", prompt="x", seed=0)
    assert (
        "replacing the earlier bundle of 'x' (seed 0)"
        in check_outputs(tmp_path / "mine", config)[0]
    )
    _bundle(tmp_path / "other", prompt="y", seed=0)
    assert (
        "--overwrite: replacing the avatar of 'y'"
        in check_outputs(tmp_path / "other", config, overwrite=True)[0]
    )
    _checkpoint(tmp_path / "p.run")
    assert check_outputs(tmp_path / "p", config, resume=True) == []
    assert "discarding the pending run" in check_outputs(tmp_path / "p", config, overwrite=True)[0]


def test_trainer_refuses_before_loading_anything(tmp_path):
    _thesis(tmp_path)
    with pytest.raises(OutputError, match="holds thesis.txt"):
        Trainer(build_config("x", "smoke", overrides={"run.device": "cpu"}), tmp_path / "d")
    assert sorted(os.listdir(tmp_path)) == ["d"]  # no stand-in head written into a d.run


# -- interrupted writes (item 7) -------------------------------------------------------------------

KILL_BETWEEN_RENAMES = """
import os, sys
import numpy as np
sys.path.insert(0, {tests!r})
from tests.hostile.test_outputs import _bundle
calls = []
real = os.replace
def replace(a, b):
    calls.append(a)
    if len(calls) == 2:  # the old bundle is aside, the new one not yet in: killed hard
        os._exit(9)
    real(a, b)
import optimizer.bundle.writer as f
f.os.replace = replace
_bundle({out!r}, prompt="second")
"""


def test_a_kill_between_the_renames_is_recovered_by_the_next_write(tmp_path):
    out = tmp_path / "d"
    _bundle(out, prompt="first")
    first = _snapshot(out)
    result = subprocess.run(
        [sys.executable, "-c", KILL_BETWEEN_RENAMES.format(tests=str(REPO), out=str(out))],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 9, result.stderr
    left = sorted(os.listdir(tmp_path))
    assert (
        "d" not in left and len(left) == 2
    )  # --out missing: both bundles hidden (the finding)
    assert all((tmp_path / n / MARKER).is_file() for n in left)  # ...but both marked as ours
    notes = recover_leftovers(out)
    assert (
        os.listdir(tmp_path) == ["d"] and _snapshot(out) == first
    )  # the old bundle is back, byte for byte
    assert any("restored the bundle" in n for n in notes) and any(".tmp" in n for n in notes)
    assert read_bundle(_bundle(out, prompt="third")).prompt == "third"
    assert os.listdir(tmp_path) == ["d"] and not (out / MARKER).exists()


def test_an_exception_between_the_renames_puts_the_old_bundle_back(tmp_path, monkeypatch):
    import optimizer.bundle.writer as f

    out = _bundle(tmp_path / "d", prompt="first")
    first = _snapshot(out)
    real, calls = os.replace, []

    def replace(a, b):
        calls.append(a)
        if len(calls) == 2:
            raise KeyboardInterrupt  # Ctrl-C between the two renames
        real(a, b)

    monkeypatch.setattr(f.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        _bundle(out, prompt="second")
    monkeypatch.setattr(f.os, "replace", real)
    assert os.listdir(tmp_path) == ["d"] and _snapshot(out) == first


LEFTOVERS = [  # name beside --out, marked?, removed?
    (".d.a1b2.tmp", True, True),
    (".d.c3d4.old", True, True),  # --out exists: a marked set-aside bundle is stale
    (".d.e5f6.old", False, False),  # an earlier version's, or the user's: never removed
    (".d.g7h8.tmp", False, False),
]


def test_leftovers_are_cleaned_only_when_marked(tmp_path):
    out = _bundle(tmp_path / "d")
    for name, marked, _ in LEFTOVERS:
        (tmp_path / name).mkdir()
        (tmp_path / name / "avatar.npz").write_bytes(b"13 MB of leftovers")
        if marked:
            (tmp_path / name / MARKER).touch()
    keep = {n: _snapshot(tmp_path / n) for n, _, removed in LEFTOVERS if not removed}
    _bundle(out, prompt="again")  # the next write cleans up
    left = sorted(os.listdir(tmp_path))
    assert left == sorted(["d"] + list(keep))
    assert {n: _snapshot(tmp_path / n) for n in keep} == keep
    notes = recover_leftovers(out)
    assert notes == [f"left alone beside d (not marked as diffhead's): {', '.join(sorted(keep))}"]


def test_write_bundle_refuses_what_is_not_a_bundle(tmp_path):
    _thesis(tmp_path)
    with pytest.raises(OutputError, match="holds thesis.txt"):
        _bundle(tmp_path / "d")
    _file(tmp_path / "d")
    assert (tmp_path / "d" / "thesis.txt").read_text() == "thesis" and sorted(
        os.listdir(tmp_path)
    ) == ["d"]


def test_the_run_folder_is_removed_only_of_what_the_run_wrote(tmp_path):
    run_dir = tmp_path / "d.run"
    (run_dir / "previews").mkdir(parents=True)
    (run_dir / ".diffhead-run").touch()  # made by the run
    (run_dir / "checkpoint.pt").write_bytes(b"x")
    (run_dir / "notes.txt").write_text("mine")
    notes = clean_run_dir(run_dir)
    assert sorted(os.listdir(run_dir)) == ["notes.txt"] and "notes.txt" in notes[0]


# -- a signal during the final write -------------------------------------------------------------


class _SignalDuringBake:
    """The tiny guidance, sending this process SIGINT the first time the final bake decodes."""

    def __init__(self, guidance, trainer_ref):
        self._g, self._ref, self.sent = guidance, trainer_ref, False

    def __getattr__(self, name):
        return getattr(self._g, name)

    def loss(self, *args, **kwargs):
        return self._g.loss(*args, **kwargs)

    def decode(self, latents):
        if self._ref[0]._finishing and not self.sent:
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)
        return self._g.decode(latents)


def test_a_signal_during_the_final_write_is_deferred_until_the_bundle_is_complete(
    tmp_path, tiny_guidance
):
    from tests.train.helpers import smoke_config

    ref = []
    guidance = _SignalDuringBake(tiny_guidance, ref)
    events = []
    trainer = Trainer(
        smoke_config(tmp_path, **{"schedule.iterations": 4}),
        tmp_path / "d",
        guidance=guidance,
        progress=events.append,
    )
    ref.append(trainer)
    bundle = trainer.run()
    assert guidance.sent
    assert read_bundle(bundle).meta["counts"]["iterations"] == 4
    assert any("SIGINT arrived during the final write" in e.get("message", "") for e in events)
    assert sorted(os.listdir(tmp_path)) == ["d"]  # no run folder, no hidden leftovers


# -- issue 24: a replaced bundle keeps what the user put in it (D1); --out inside a bundle (D3) -------


def _users_files(folder: Path) -> None:
    (folder / "notes.txt").write_text("notes")
    (folder / "myrenders").mkdir()
    (folder / "myrenders" / "shot.png").write_bytes(b"x")
    (folder / "previews").mkdir(exist_ok=True)
    (folder / "previews" / "sketch.png").write_bytes(
        b"my sketch"
    )  # theirs: avatar.json does not list it


USERS_FILES = {
    "notes.txt": b"notes",
    "myrenders/shot.png": b"x",
    "previews/sketch.png": b"my sketch",
}


def test_rerunning_generate_into_a_bundle_keeps_the_users_files(
    tmp_path, offline_models, standin_path
):
    """The issue's reproduction, through the command: the same prompt and seed twice (and then
    another prompt with --overwrite) into one folder holding the user's notes and renders."""
    out = tmp_path / "b2"
    cmd = [
        sys.executable,
        "-m",
        "optimizer",
        "generate",
        "a zombie",
        "--out",
        str(out),
        "--preset",
        "smoke",
        "--flame",
        str(standin_path),
        "--model",
        str(offline_models["sd"]),
        "--segmenter",
        "background",
        "--device",
        "cpu",
        "--iterations",
        "2",
    ]
    for run, extra in enumerate(([], [], ["--overwrite"])):
        if extra:
            cmd[4] = "a ghost"
        result = subprocess.run(cmd + extra, capture_output=True, text=True, timeout=600, cwd=REPO)
        assert result.returncode == 0, result.stderr[-2000:]
        if run == 0:
            _users_files(out)
        else:
            said = result.stdout + result.stderr  # the bar writes its notes to stdout
            assert "keeping what diffhead did not write" in said and "notes.txt" in said, said[
                -3000:
            ]
        assert {k: v for k, v in _snapshot(out).items() if k in USERS_FILES} == USERS_FILES
        assert read_bundle(out).prompt == cmd[4]
        assert sorted(os.listdir(tmp_path)) == ["b2"]  # no .old left behind, no run folder


def test_a_write_killed_while_moving_the_users_files_is_finished_by_the_next(tmp_path):
    """The state a kill leaves after the new bundle is in: the old one aside and marked, some of the
    user's files moved, some not. The next write moves the rest; none is lost."""
    out = _bundle(tmp_path / "d", prompt="first")
    _users_files(out)
    (out / MARKER).touch()
    aside = tmp_path / ".d.k1ll.old"
    os.replace(out, aside)
    _bundle(
        out, prompt="second"
    )  # recovers nothing yet: d exists; then retires the stale .old into d
    assert {k: v for k, v in _snapshot(out).items() if k in USERS_FILES} == USERS_FILES
    assert sorted(os.listdir(tmp_path)) == ["d"] and read_bundle(out).prompt == "second"


def test_a_users_file_under_a_name_the_new_bundle_has_stays_aside_and_is_named(tmp_path):
    out = _bundle(tmp_path / "d", prompt="first")
    (out / "previews").mkdir(exist_ok=True)
    (out / "previews" / "final.png").write_bytes(b"mine, not listed in avatar.json")
    notes: list[str] = []
    write_bundle(
        out,
        {"prompt": "again", "config": {"run": {"seed": 0}}},
        _rig(),
        np.zeros((8, 8, 3), np.uint8),
        None,
        {"final": np.zeros((4, 4, 3), np.uint8)},
        notes=notes,
    )
    aside = [n for n in os.listdir(tmp_path) if n.endswith(".old")]
    assert len(aside) == 1 and (
        tmp_path / aside[0] / "previews" / "final.png"
    ).read_bytes().startswith(b"mine")
    assert notes and "previews/final.png" in notes[0] and "move them by hand" in notes[0]
    assert read_bundle(out).prompt == "again"


def test_edit_refuses_an_out_inside_its_source(tmp_path, smoke_bundle, capsys):
    import shutil

    from optimizer.cli import main

    source = tmp_path / "src"
    shutil.copytree(smoke_bundle, source)
    (tmp_path / "link").symlink_to(source)
    before = _snapshot(tmp_path)
    for out in (source / "inner", source / "previews" / "x", tmp_path / "link" / "inner"):
        code = main(["edit", str(source), "a ghost", "--out", str(out), "--device", "cpu"])
        err = capsys.readouterr().err
        assert code == 2 and "is inside the diffhead bundle" in err and "Traceback" not in err, err
    assert _snapshot(tmp_path) == before


# -- issue 24: a full disk (a real one: a 512 KiB tmpfs, as root) ------------------------------------


@pytest.fixture
def tiny_disk(tmp_path):
    """A 512 KiB file system of its own (tmpfs; needs root, as CI runs): a real ENOSPC."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mount)], capture_output=True
    )
    if made.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({made.stderr.decode().strip()[:100]})")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


@pytest.mark.parametrize("flame", [True, False], ids=["first checkpoint", "stand-in head"])
def test_a_full_disk_names_the_file_and_leaves_nothing_half_made(
    tiny_disk, offline_models, standin_path, flame
):
    """The first checkpoint does not fit: one line naming the file, no advice to --resume what
    does not exist, no OUT.run left. Without --flame too: the stand-in head is made in memory,
    so the checkpoint is still the run's first file."""
    cmd = [
        sys.executable,
        "-m",
        "optimizer",
        "generate",
        "a zombie",
        "--out",
        str(tiny_disk / "b"),
        "--preset",
        "smoke",
        "--model",
        str(offline_models["sd"]),
        "--segmenter",
        "background",
        "--device",
        "cpu",
        "--iterations",
        "12",
    ]
    result = subprocess.run(
        cmd + (["--flame", str(standin_path)] if flame else []),
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )
    errors = [line for line in result.stderr.replace("\r", "\n").splitlines() if "error:" in line]
    assert result.returncode == 1 and len(errors) == 1 and "Traceback" not in result.stderr, (
        result.stderr[-2000:]
    )
    assert "b.run/checkpoint.pt: could not write the checkpoint" in errors[0], errors[0]
    assert "--resume" not in errors[0]
    assert os.listdir(tiny_disk) == []  # no half-made run folder
