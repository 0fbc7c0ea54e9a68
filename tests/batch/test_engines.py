"""The batch on the CPU with the smoke preset and the tiny offline models: a local Ray runs 4
prompts to 4 bundles; the local engine gives the same bundles; a killed optimiser resumes from
its checkpoint to the same avatar (2 attempts); a row with a bad setting fails alone and a
re-run retries only what is not done. Each optimiser runs single-threaded (``OMP_NUM_THREADS=1``)
so that a run is bit-for-bit reproducible, which comparing engines and resumes needs."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from diffhead_formats.bundle import read_bundle
from optimizer.batch.engines import BatchSettings, run_batch
from optimizer.batch.rows import BatchRow, read_rows, row_folder_names
from optimizer.cli import main

PROMPTS = ["a zombie", "a ghost", "a witch", "a vampire"]
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _args(offline_models, standin_path) -> tuple[str, ...]:
    return ("--preset", "smoke", "--flame", str(standin_path), "--model", str(offline_models["sd"]),
            "--segmenter", "background", "--device", "cpu")


def _same_bundle(a: Path, b: Path) -> bool:
    x, y = read_bundle(a), read_bundle(b)
    return (all(np.array_equal(x.rig[k], y.rig[k]) for k in x.rig)
            and np.array_equal(x.texture_latent, y.texture_latent))


def _manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


@pytest.fixture(scope="module")
def local_batch(tmp_path_factory, offline_models, standin_path):
    """Two of the prompts through the local engine (the reference for the others)."""
    out = tmp_path_factory.mktemp("local") / "out"
    rows = [BatchRow(p, 0) for p in PROMPTS[:2]]
    start = time.perf_counter()
    manifest = run_batch(rows, BatchSettings(str(out), _args(offline_models, standin_path), env=ONE_THREAD),
                         report=lambda e: None)
    print(f"local engine: {len(rows)} avatars in {time.perf_counter() - start:.1f} s")
    return out, manifest


def test_a_local_ray_runs_four_prompts_to_four_bundles_as_the_local_engine_does(tmp_path, offline_models,
                                                                              standin_path, local_batch):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install -e \".[ray]\"")
    start = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    started = time.perf_counter() - start
    try:
        out = tmp_path / "ray"
        events = []
        settings = BatchSettings(str(out), _args(offline_models, standin_path), engine="ray", gpus_per_avatar=0,
                                 env=ONE_THREAD)
        manifest = run_batch([BatchRow(p, 0) for p in PROMPTS], settings, report=events.append)
    finally:
        ray.shutdown()
    print(f"ray engine: Ray started in {started:.1f} s; {len(PROMPTS)} avatars in {time.perf_counter() - start:.1f} s "
          "with Ray's start-up")
    data = _manifest(out)
    assert data["counts"] == {"pending": 0, "running": 0, "done": 4, "failed": 0}
    for row in data["rows"]:
        assert row["status"] == "done" and row["attempts"] == 1 and row["seconds"] > 0 and "gpus none" in row["device"]
        assert read_bundle(out / row["folder"]).prompt == row["prompt"]
    assert [e for e in events if e["event"] == "batch"][-1]["done"] == 4
    local_out, _ = local_batch
    for folder in row_folder_names([BatchRow(p, 0) for p in PROMPTS[:2]]):
        assert _same_bundle(out / folder, local_out / folder), folder  # same rows and seeds, same bundles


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


def test_a_killed_avatar_resumes_to_the_same_bundle_and_a_bad_row_fails_alone(tmp_path, offline_models,
                                                                             standin_path, local_batch, capsys):
    prompts = tmp_path / "rows.json"
    prompts.write_text(json.dumps([{"prompt": "a zombie"}, {"prompt": "a ghost", "set": {"run.log_every": 0}}]))
    out = tmp_path / "out"
    folder = row_folder_names(read_rows(prompts))[0]
    killed: list = []
    killer = threading.Thread(target=_kill_after_first_checkpoint, args=(out / f"{folder}.run", killed), daemon=True)
    killer.start()
    os.environ.update(ONE_THREAD)  # the CLI's children inherit it
    try:
        code = main(["batch", str(prompts), "--out", str(out), *_args(offline_models, standin_path)])
    finally:
        for k in ONE_THREAD:
            os.environ.pop(k, None)
    killer.join(timeout=1)
    err = capsys.readouterr().err
    assert killed and code == 1  # one row failed
    data = _manifest(out)
    zombie, ghost = data["rows"]
    assert zombie["status"] == "done" and zombie["attempts"] == 2  # killed once, resumed
    local_out, _ = local_batch
    assert _same_bundle(out / folder, local_out / folder)  # identical to the uninterrupted run
    assert ghost["status"] == "failed" and "run.log_every must be at least 1" in ghost["error"]
    assert "'a ghost' (seed 0) failed: config: run.log_every must be at least 1" in err
    before = (out / folder / "avatar.json").stat().st_mtime_ns
    # a re-run retries only what is not done: the bundle is kept as it is, the bad row fails again
    assert main(["batch", str(prompts), "--out", str(out), *_args(offline_models, standin_path)]) == 1
    again = _manifest(out)["rows"]
    assert again[0]["status"] == "done" and again[0]["attempts"] == 2  # untouched
    assert (out / folder / "avatar.json").stat().st_mtime_ns == before
    assert again[1]["status"] == "failed"
