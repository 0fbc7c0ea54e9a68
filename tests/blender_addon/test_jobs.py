"""The optimiser as a child process (``blender_addon.jobs``, bpy-free): the interpreter check and
Cancel, with the real optimiser and with a stand-in child."""

import sys
import time

import pytest

from blender_addon.jobs import GenerateRequest, OptimiserJob, check_python
from tests.blender_addon.helpers import stand_in


def test_check_python():
    ok, message = check_python(sys.executable)
    assert ok and "torch" in message
    ok, message = check_python("/no/such/python")
    assert not ok and "no such interpreter" in message


def test_cancel_ends_the_process_group_and_keeps_the_checkpoint(tmp_path, offline_models):
    out = tmp_path / "long"
    job = OptimiserJob(
        GenerateRequest(
            prompt="a zombie",
            out=str(out),
            preset="smoke",
            iterations=400,
            model=str(offline_models["sd"]),
            device="cpu",
            extra=["--segmenter", "background", "--set", "run.checkpoint_every=5"],
        )
    )
    job.start()
    deadline = time.time() + 300
    while time.time() < deadline and job.latest.get("iteration", 0) < 6:
        job.poll()
        time.sleep(0.2)
    assert job.latest.get("iteration", 0) >= 6, job.error
    job.cancel()
    assert not job.running and job.returncode in (130, -15, 143)
    assert (tmp_path / "long.run" / "checkpoint.pt").is_file() and not out.exists()


def test_cancel_waits_out_a_7_s_iteration_and_the_checkpoint_is_written(tmp_path):
    """The paper preset on a CPU takes ~10 s an iteration: Cancel during a 7 s one must not
    SIGKILL at 5 s (the old grace) but let the optimiser reach the boundary and checkpoint."""
    job = stand_in(tmp_path, "0.2,7")
    asked = time.monotonic()
    job.request_cancel()
    job.request_cancel()  # a second click sends nothing more
    assert job.cancelling and "saving checkpoint" in job.cancel_message
    assert job.cancel_wait_s == 60.0  # max(60 s, 5 x 0.2 s)
    while job.running:
        job.poll()  # the UI's timer path
        time.sleep(0.05)
    elapsed = time.monotonic() - asked
    job.poll()
    print(
        f"cancel during a 7 s iteration: exit {job.returncode} after {elapsed:.1f} s, wait allowed {job.cancel_wait_s:.0f} s"
    )
    assert 6.0 < elapsed < 60.0 and job.returncode == 130 and not job.killed
    assert (tmp_path / "checkpoint").read_text() == "2" and job.cancel_message.startswith(
        "cancelled"
    )


def test_a_child_ignoring_sigterm_is_killed_only_after_the_computed_wait(tmp_path):
    """Iterations of 0.5 s and a floor of 1 s: the wait is 5 x 0.5 s = 2.5 s (the slowest seen);
    the child is alive up to then, killed just after, and the message says the run may be lost."""
    job = stand_in(tmp_path, "0.5", ignore=1e9, min_wait_s=1.0)
    while job.latest.get("iteration", 0) < 2:
        job.poll()
        time.sleep(0.02)
    wait = job.cancel_wait_s
    assert 2.5 <= wait < 3.5, wait
    asked = time.monotonic()
    job.request_cancel()
    while time.monotonic() - asked < wait - 0.3:
        job.poll()
        assert job.running and not job.killed
        time.sleep(0.05)
    while job.running:
        job.poll()
        time.sleep(0.05)
    elapsed = time.monotonic() - asked
    print(f"child ignoring SIGTERM: killed after {elapsed:.2f} s (computed wait {wait:.2f} s)")
    assert wait <= elapsed < wait + 1.5 and job.killed and job.returncode == -9
    assert "may be lost" in job.cancel_message and not (tmp_path / "checkpoint").exists()


# (progress events as (received s, iteration, it_per_s), floor, expected wait s)
CANCEL_WAITS = [
    ([(0.0, 10, 1.0)], 60.0, 60.0),  # fast iterations: the 60 s floor
    (
        [(0.0, 10, 0.1)],
        60.0,
        60.0,
    ),  # the paper preset on a CPU, ~10 s an iteration: 5 x 10 s = 50 s < 60 s
    ([(0.0, 10, 0.05)], 60.0, 100.0),  # 20 s an iteration: 5 x 20 s
    (
        [(0.0, 10, 1.0), (300.0, 20, 1.0)],
        60.0,
        150.0,
    ),  # a slow stretch the mean rate hides: 30 s an iteration
    (
        [(0.0, 10, 1.0), (5.0, 10, 1.0)],
        1.0,
        5.0,
    ),  # a repeated iteration (rolled back) is not a 0-length step
]


@pytest.mark.parametrize("events, floor, expected", CANCEL_WAITS)
def test_cancel_wait_follows_the_slowest_iteration(events, floor, expected):
    job = OptimiserJob(GenerateRequest(prompt="a zombie", out="unused"), min_wait_s=floor)
    for received, iteration, rate in events:
        job._observe({"event": "progress", "iteration": iteration, "it_per_s": rate}, received)
    assert job.cancel_wait_s == pytest.approx(expected)
