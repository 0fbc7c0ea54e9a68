"""The batch on the CPU with the smoke preset and the tiny offline models: a local Ray (2 CPUs,
no GPU) runs 4 prompts to 4 bundles with the CPU-only default, as the local engine does; a
request no node can meet is refused before anything runs; avatars waiting for resources are
"pending" and reported; SIGTERM (Ray) and SIGINT (local) to a real ``diffhead batch`` stop the
avatars at their checkpoints (exit 130, rows "interrupted") and a re-run resumes them to the
uninterrupted bundles; a killed optimiser resumes from its checkpoint to the same avatar (2
attempts); a row with a bad setting fails alone and a re-run retries only what is not done."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from diffhead_formats.bundle import read_bundle
from optimizer.batch.engines import BatchSettings, run_batch
from optimizer.batch.rows import BatchRow, read_prompt_rows, row_folder_names
from optimizer.cli import main
from tests.batch.helpers import ONE_THREAD, PROMPTS, same_bundle, smoke_args

_args = smoke_args
_same_bundle = same_bundle


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray as on this machine: 2 CPUs, no GPU."""
    ray = pytest.importorskip("ray", reason='Ray is an optional extra: pip install -e ".[ray]"')
    start = time.perf_counter()
    ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, log_to_driver=False)
    print(f"Ray started in {time.perf_counter() - start:.1f} s")
    yield ray
    ray.shutdown()


def test_a_local_ray_runs_four_prompts_to_four_bundles_as_the_local_engine_does(
    tmp_path, offline_models, standin_path, local_batch, local_ray
):
    start = time.perf_counter()
    out = tmp_path / "ray"
    events = []
    # no gpus_per_avatar: --device cpu asks for none (it asked for 1 GPU and hung for ever)
    settings = BatchSettings(
        str(out), _args(offline_models, standin_path), engine="ray", device="cpu", env=ONE_THREAD
    )
    run_batch([BatchRow(p, 0) for p in PROMPTS], settings, report=events.append)
    print(f"ray engine: {len(PROMPTS)} avatars in {time.perf_counter() - start:.1f} s")
    data = _manifest(out)
    assert data["counts"] == {"pending": 0, "running": 0, "done": 4, "failed": 0, "interrupted": 0}
    for row in data["rows"]:
        assert (
            row["status"] == "done"
            and row["attempts"] == 1
            and row["seconds"] > 0
            and "gpus none" in row["device"]
        )
        assert read_bundle(out / row["folder"]).prompt == row["prompt"]
        assert (
            ": cpu (" in row["device"]
        )  # the device the run used, as its events say (not the "auto" asked for)
    assert [e for e in events if e["event"] == "batch"][-1]["done"] == 4
    local_out, _, local_events = local_batch
    # issue 28 #9: each running avatar's own iteration and ETA, through Ray's board and locally
    for name, seen, prompts in (("ray", events, PROMPTS), ("local", local_events, PROMPTS[:2])):
        moving = [e for e in seen if e["event"] == "avatar_progress"]
        assert {e["prompt"] for e in moving} == set(prompts), name
        assert all(
            0 < e["iteration"] <= e["total"] and e["eta_s"] >= 0 and e["device"] == "cpu"
            for e in moving
        ), name
        for prompt in prompts:  # reported before the avatar's own "avatar" event
            first = next(k for k, e in enumerate(seen) if e.get("prompt") == prompt)
            assert seen[first]["event"] == "avatar_progress", (name, seen[first])
    assert all(
        row["device"].endswith(": cpu") for row in _manifest(local_out)["rows"]
    )  # issue 28 #9: was "host: auto"
    for folder in row_folder_names([BatchRow(p, 0) for p in PROMPTS[:2]]):
        assert _same_bundle(out / folder, local_out / folder), (
            folder
        )  # same rows and seeds, same bundles


def test_a_request_no_node_can_meet_is_refused_before_anything_runs(
    tmp_path, offline_models, standin_path, local_ray, capsys
):
    prompts = tmp_path / "p.txt"
    prompts.write_text("a zombie\n")
    out = tmp_path / "cast"
    for extra, asked in (
        (["--gpus-per-avatar", "1"], "--gpus-per-avatar 1"),
        (["--device", "cuda"], "--device cuda (1 GPU per avatar)"),
    ):
        argv = [
            "batch",
            str(prompts),
            "--out",
            str(out),
            "--engine",
            "ray",
            *_args(offline_models, standin_path),
        ]
        argv = [a for a in argv if a not in ("--device", "cpu")] + extra
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [
            f"diffhead: error: {asked}: each avatar asks Ray for CPU 1, GPU 1, which no node of the "
            "cluster has (it has 1 node, CPU 2, GPU 0); ask for less (--gpus-per-avatar 0 runs on CPUs) "
            "or add nodes"
        ]
        assert not out.exists()  # nothing written, nothing run


def test_avatars_waiting_for_resources_are_pending_and_reported(
    tmp_path, offline_models, standin_path, local_ray
):
    ray = local_ray

    @ray.remote(num_cpus=2)
    class Hog:  # holds both CPUs, as another job on the cluster would
        def ready(self):
            return True

    hog = Hog.remote()
    ray.get(hog.ready.remote())
    out = tmp_path / "cast"
    seen = []

    def report(event):
        if event["event"] == "pending":
            seen.append((event, _manifest(out)["counts"]))
            ray.kill(hog)  # the resources come free: the avatar starts

    settings = BatchSettings(
        str(out),
        _args(offline_models, standin_path),
        engine="ray",
        device="cpu",
        report_pending_after=1.0,
        env=ONE_THREAD,
    )
    run_batch([BatchRow("a witch", 0)], settings, report=report)
    assert seen  # again every second until the worker starts (a few seconds on a busy machine)
    event, counts = seen[0]
    assert event["waiting"] == 1 and event["demand"] == {"CPU": 1.0, "GPU": 0.0}
    assert event["available"].get("CPU", 0) == 0
    assert (
        "1 avatars have waited 1 s for Ray resources, each asking for CPU 1, GPU 0, and none is running"
        in event["message"]
    )
    assert counts["pending"] == 1 and counts["running"] == 0  # waiting is not running
    assert _manifest(out)["rows"][0]["status"] == "done"


def _batch_process(prompts: Path, out: Path, args, *extra) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "optimizer",
            "batch",
            str(prompts),
            "--out",
            str(out),
            *args,
            *extra,
            "--progress",
            "json",
        ],
        env={**os.environ, **ONE_THREAD},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _signal_after_first_checkpoint(proc: subprocess.Popen, out: Path, signum: int) -> None:
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if any(out.glob("*.run/checkpoint.pt")):
            proc.send_signal(signum)
            return
        time.sleep(0.05)
    raise AssertionError("no checkpoint was written")


@pytest.mark.parametrize("engine, signum", [("ray", signal.SIGTERM), ("local", signal.SIGINT)])
def test_a_signal_stops_the_batch_at_its_checkpoints_and_a_rerun_resumes(
    tmp_path, offline_models, standin_path, local_batch, engine, signum
):
    if engine == "ray":
        pytest.importorskip("ray", reason='Ray is an optional extra: pip install -e ".[ray]"')
    prompts = tmp_path / "p.txt"
    prompts.write_text("\n".join(PROMPTS[:2]) + "\n")
    out = tmp_path / "cast"
    args = [
        *_args(offline_models, standin_path),
        "--engine",
        engine,
    ]  # ray: a local Ray, the CPU-only default
    batch = _batch_process(prompts, out, args)
    _signal_after_first_checkpoint(batch, out, signum)
    stdout, stderr = batch.communicate(timeout=300)
    assert batch.returncode == 130, stderr
    assert (
        "Traceback" not in stderr
        and "SIGTERM received" not in stderr
        and "Stack trace" not in stderr
    ), stderr
    assert "interrupted (" in stderr and "run the same command again to resume" in stderr
    rows = _manifest(out)["rows"]
    statuses = sorted(r["status"] for r in rows)
    # ray: both run at once (2 CPUs); local: the second never started
    assert statuses == (
        ["interrupted", "interrupted"] if engine == "ray" else ["interrupted", "pending"]
    ), rows
    for row in rows:
        run = out / f"{row['folder']}.run"
        assert (row["status"] == "interrupted") == (run / "checkpoint.pt").is_file()
        assert not (run / "lock").exists() or not _locked(run / "lock")  # no optimiser left running
        assert not (out / row["folder"]).exists()
    again = _batch_process(prompts, out, args)
    stdout, stderr = again.communicate(timeout=300)
    assert again.returncode == 0, stderr
    for row in _manifest(out)["rows"]:
        assert (
            row["status"] == "done" and row["attempts"] == 1
        )  # attempts count this run of the batch
        assert _same_bundle(out / row["folder"], local_batch[0] / row["folder"]), row["folder"]
    resumed = [
        r
        for r in _manifest(out)["rows"]
        if any(
            n.startswith("resumed at iteration")
            for n in read_bundle(out / r["folder"]).meta["notes"]
        )
    ]
    assert len(resumed) == (2 if engine == "ray" else 1)


def _locked(lock: Path) -> bool:
    import fcntl

    with open(lock) as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
        return False


def _kill_after_first_checkpoint(run_dir: Path, killed: list) -> None:
    """SIGKILL the optimiser holding ``run_dir``'s lock once its first checkpoint is written."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if (run_dir / "checkpoint.pt").is_file() and (run_dir / "lock").is_file():
            try:
                pid = json.loads((run_dir / "lock").read_text())["pid"]
            except (ValueError, KeyError, OSError):
                time.sleep(0.02)
                continue
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.02)


def test_a_killed_avatar_resumes_to_the_same_bundle_and_a_bad_row_fails_alone(
    tmp_path, offline_models, standin_path, local_batch, capsys
):
    prompts = tmp_path / "rows.json"
    prompts.write_text(
        json.dumps([{"prompt": "a zombie"}, {"prompt": "a ghost", "set": {"run.log_every": 0}}])
    )
    out = tmp_path / "out"
    folder = row_folder_names(read_prompt_rows(prompts))[0]
    killed: list = []
    killer = threading.Thread(
        target=_kill_after_first_checkpoint, args=(out / f"{folder}.run", killed), daemon=True
    )
    killer.start()
    os.environ.update(ONE_THREAD)  # the CLI's children inherit it
    try:
        code = main(
            ["batch", str(prompts), "--out", str(out), *_args(offline_models, standin_path)]
        )
    finally:
        for k in ONE_THREAD:
            os.environ.pop(k, None)
    killer.join(timeout=1)
    err = capsys.readouterr().err
    assert killed and code == 1  # one row failed
    data = _manifest(out)
    zombie, ghost = data["rows"]
    assert zombie["status"] == "done" and zombie["attempts"] == 2  # killed once, resumed
    local_out, _, local_events = local_batch
    assert _same_bundle(out / folder, local_out / folder)  # identical to the uninterrupted run
    assert ghost["status"] == "failed" and "run.log_every must be at least 1" in ghost["error"]
    assert "'a ghost' (seed 0) failed: config: run.log_every must be at least 1" in err
    assert (
        "'a zombie' 24/24 it, ETA 0 s" in err or "'a zombie' " in err and " it, ETA " in err
    )  # issue 28 #9
    before = (out / folder / "avatar.json").stat().st_mtime_ns
    # a re-run retries only what is not done: the bundle is kept as it is, the bad row fails again
    assert (
        main(["batch", str(prompts), "--out", str(out), *_args(offline_models, standin_path)]) == 1
    )
    again = _manifest(out)["rows"]
    assert again[0]["status"] == "done" and again[0]["attempts"] == 2  # untouched
    assert (out / folder / "avatar.json").stat().st_mtime_ns == before
    assert again[1]["status"] == "failed"


def test_the_contact_sheet_shows_every_finished_avatar(local_batch, tmp_path):
    import numpy as np
    from PIL import Image

    from optimizer.batch.contact import CONTACT_FILE, TILE_WIDTH, write_contact_sheet

    out, manifest, _ = local_batch
    sheet, why_not = write_contact_sheet(out, manifest)
    assert why_not is None and sheet == out / CONTACT_FILE
    image = np.asarray(Image.open(sheet).convert("RGB"), dtype=np.float64)
    done = [e for e in manifest.entries if e.status == "done"]
    assert len(done) == 2 and image.shape[1] == 2 * TILE_WIDTH  # two avatars side by side
    for k, entry in enumerate(done):  # each tile is that avatar's preview, scaled
        with Image.open(out / entry.folder / "previews" / "final.png") as preview:
            height = round(preview.height * TILE_WIDTH / preview.width)
            want = np.asarray(preview.convert("RGB").resize((TILE_WIDTH, height), Image.LANCZOS))
        tile = image[:height, k * TILE_WIDTH : (k + 1) * TILE_WIDTH]
        assert np.abs(tile - want).mean() < 1.0, entry.prompt
    # its own sheet is replaced; a contact.png of the user's is not
    assert write_contact_sheet(out, manifest)[0] == sheet
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / CONTACT_FILE).write_bytes(b"my picture")
    assert write_contact_sheet(mine, manifest) == (
        None,
        f"{mine / CONTACT_FILE} exists and was not written by diffhead: left as it is",
    )
    assert (mine / CONTACT_FILE).read_bytes() == b"my picture"


def test_the_bar_says_what_each_avatar_is_setting_up(tmp_path):
    from optimizer.batch.engines import _Progress
    from optimizer.batch.manifest import Manifest

    rows = [BatchRow("a zombie", 0)]
    manifest = Manifest.for_rows(
        tmp_path / "manifest.json", rows, row_folder_names(rows), {"engine": "local", "args": []}
    )
    progress = _Progress(manifest, 1, None)
    try:
        progress.iteration(0, {"event": "stage", "message": "loading the diffusion model X"})
        assert "'a zombie' loading the diffusion model X" in progress.bar.postfix
        progress.iteration(
            0, {"event": "progress", "iteration": 3, "total": 10, "eta_s": 20.0, "losses": {}}
        )
        assert "'a zombie' 3/10 it" in progress.bar.postfix
    finally:
        progress.close()
