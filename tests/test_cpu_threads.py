"""The CPU wait policy a run chooses at its start (optimizer/cpu_threads.py): passive beside
other work, OpenMP's default on an idle machine, the user's environment left alone."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from optimizer.cpu_threads import BUSY_THRESHOLD, busy_cpus, choose_wait_policy

REPO = Path(__file__).resolve().parents[1]


def test_a_busy_machine_gets_the_passive_wait_and_an_idle_one_the_default():
    busy = {}
    line = choose_wait_policy(busy, busy=1.9)
    assert busy == {"OMP_WAIT_POLICY": "PASSIVE"} and "1.9 CPUs busy" in line
    idle = {}
    line = choose_wait_policy(idle, busy=BUSY_THRESHOLD - 0.1)
    assert idle == {} and "idle" in line


@pytest.mark.parametrize("name", ["OMP_WAIT_POLICY", "OMP_NUM_THREADS"])
def test_the_users_openmp_settings_are_left_alone(name):
    environ = {name: "1" if name == "OMP_NUM_THREADS" else "ACTIVE"}
    line = choose_wait_policy(environ, busy=2.0)
    assert environ == {name: environ[name]} and f"{name}=" in line


@pytest.mark.skipif(not Path("/proc/stat").is_file(), reason="reads Linux's /proc/stat")
def test_a_busy_loop_beside_is_counted():
    loop = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        busy = busy_cpus(0.5)
    finally:
        loop.kill()
        loop.wait()
    assert busy is not None and BUSY_THRESHOLD <= busy <= (os.cpu_count() or 1) + 0.01


def test_without_proc_stat_nothing_is_chosen(tmp_path):
    assert busy_cpus(0.01, stat=tmp_path / "missing") is None
    (tmp_path / "stat").write_text("not a stat file\n")
    assert busy_cpus(0.01, stat=tmp_path / "stat") is None


@pytest.mark.parametrize("environ", [{}, {"OMP_NUM_THREADS": "1"}], ids=["chosen", "the user's"])
def test_generate_says_how_its_threads_wait_once_the_work_starts(tmp_path, offline_models, environ):
    """The choice is made before torch loads and said on stderr once the work starts (a refusal,
    by contrast, stays one line: tests/hostile/test_outputs.py; stdout's events are the run's)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
    done = subprocess.run(
        [sys.executable, "-m", "optimizer", "generate", "a zombie", "--preset", "smoke",
         "--model", str(offline_models["sd"]), "--segmenter", "background", "--device", "cpu",
         "--iterations", "2", "--out", str(tmp_path / "z"), "--progress", "json"],
        capture_output=True, text=True, cwd=REPO, env={**env, **environ}, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    said = [line for line in done.stderr.splitlines() if line.startswith("diffhead: CPU threads ")]
    assert len(said) == 1, done.stderr[-2000:]
    assert not any("CPU threads" in line for line in done.stdout.splitlines())
    if environ:
        assert said[0] == "diffhead: CPU threads as the environment says (OMP_NUM_THREADS=1)"
