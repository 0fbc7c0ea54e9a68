"""How torch's CPU threads wait in a run: spinning on an idle machine, sleeping on a busy one.

Measured with the toy preset on 2 cores (``tests/tools/thread_policy.py``; ``docs/performance.md``,
Threads on a busy machine): idle, two threads are fastest, and OpenMP's default (threads spin
while they wait for each other) beats its passive wait by about a third. Beside a job that
keeps both cores busy, the spinning threads hold on to the cores the other job needs: the
same run took 2.3 x the wall time of one thread and 3.5 x its CPU, while two threads that
sleep when they wait (``OMP_WAIT_POLICY=PASSIVE``) were the fastest of all there. The wait
policy is read once, when torch's OpenMP starts, so a run samples how busy the machine is
before it imports torch (``/proc/stat``, a quarter of a second), and sets the passive wait
when other processes keep at least half a CPU busy. ``OMP_WAIT_POLICY`` or
``OMP_NUM_THREADS``, when set, are the user's choice and left alone. ``generate``, ``edit``
and ``demo`` say what was chosen once their work starts (a refusal stays one line).
"""

from __future__ import annotations

import os
import time
from collections.abc import MutableMapping
from pathlib import Path

__all__ = ["BUSY_THRESHOLD", "busy_cpus", "choose_wait_policy", "chosen"]

#: how long the other processes' CPU use is sampled at a run's start
SAMPLE_SECONDS = 0.25
#: CPUs' worth of other work from which a run's threads sleep when they wait
BUSY_THRESHOLD = 0.5
#: the line the command line's choice gave (``optimizer.cli.main``), said once the work starts
chosen: str | None = None


def _cpu_times(stat: Path) -> tuple[int, int] | None:
    """``(busy, total)`` jiffies of all CPUs from ``/proc/stat``'s first line, or None."""
    try:
        fields = stat.read_text().split("\n", 1)[0].split()
        values = [int(v) for v in fields[1:9]]
    except (OSError, ValueError):
        return None
    if not fields or fields[0] != "cpu" or len(values) < 5:
        return None
    idle = values[3] + values[4]  # idle and iowait
    return sum(values) - idle, sum(values)


def busy_cpus(seconds: float = SAMPLE_SECONDS, stat: Path = Path("/proc/stat")) -> float | None:
    """How many CPUs' worth of work the machine did over ``seconds`` while this process slept
    (so: the other processes'), or None where ``stat`` cannot be read (not Linux)."""
    before = _cpu_times(stat)
    if before is None:
        return None
    time.sleep(seconds)
    after = _cpu_times(stat)
    if after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1]) * (os.cpu_count() or 1)


def choose_wait_policy(
    environ: MutableMapping[str, str] = os.environ, busy: float | None = None
) -> str:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` in ``environ`` when the machine is busy (``busy``
    CPUs, sampled when not given), before torch is imported; returns a line that says what
    was chosen and why."""
    for name in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS"):
        if environ.get(name):
            return f"CPU threads as the environment says ({name}={environ[name]})"
    if busy is None:
        busy = busy_cpus()
    if busy is None:
        return "CPU threads: OpenMP's defaults (the machine's load could not be read)"
    if busy >= BUSY_THRESHOLD:
        environ["OMP_WAIT_POLICY"] = "PASSIVE"
        return (
            f"CPU threads sleep while they wait (OMP_WAIT_POLICY=PASSIVE): other processes "
            f"kept {busy:.1f} CPUs busy at the start"
        )
    return (
        f"CPU threads spin while they wait (OpenMP's default): the CPUs were idle ({busy:.1f} busy)"
    )
