"""The toy preset's generate at several torch thread settings, on an idle CPU and beside a
competing job (busy loops, one per core), in one run: wall time, the CPU time the run used
(user + system, from the child's rusage) and its ratio to the idle 1-thread run's. Prints a
markdown table (docs/performance.md, "Threads on a busy machine").

    python tests/tools/thread_policy.py [--iterations 120] [--busy 2] [--repeats 1] [--loads idle,busy]

Each setting is a fresh ``python -m optimizer generate`` with the environment shown
(``OMP_NUM_THREADS`` sets torch's intra-op threads at start; ``OMP_WAIT_POLICY=PASSIVE``
makes OpenMP's idle threads sleep instead of spinning); ``default`` sets nothing.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SETTINGS = (
    ("default", {}),
    ("1 thread", {"OMP_NUM_THREADS": "1"}),
    ("2 threads", {"OMP_NUM_THREADS": "2"}),
    ("2 threads, passive wait", {"OMP_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE"}),
)
PROMPT = "a blue person wearing a hat"


def _generate(env: dict, iterations: int, out: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one generate child."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    clean = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "optimizer",
            "generate",
            PROMPT,
            "--preset",
            "toy",
            "--iterations",
            str(iterations),
            "--out",
            str(out),
            "--progress",
            "json",
        ],
        cwd=REPO,
        env={**clean, **env},
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"generate failed ({env}): {done.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=120)
    parser.add_argument("--busy", type=int, default=os.cpu_count() or 2, help="busy loops beside")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each setting")
    parser.add_argument("--loads", default="idle,busy", help="idle, busy or both")
    parser.add_argument("--settings", default=None, help="comma-separated setting indices")
    args = parser.parse_args()
    chosen = [SETTINGS[int(k)] for k in args.settings.split(",")] if args.settings else SETTINGS
    loads = {"idle": "idle", "busy": f"beside {args.busy} busy loops"}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for load in [loads[name] for name in args.loads.split(",")]:
            loops = []
            if load != "idle":
                loops = [
                    subprocess.Popen([sys.executable, "-c", "while True: pass"])
                    for _ in range(args.busy)
                ]
            try:
                for r in range(args.repeats):
                    for k, (name, env) in enumerate(chosen):
                        out = Path(tmp) / f"{load[:4]}{k}_{r}"
                        wall, cpu = _generate(env, args.iterations, out)
                        rows.append((load, name, wall, cpu))
                        print(f"{load}, {name}: {wall:.1f} s wall, {cpu:.1f} s CPU", flush=True)
            finally:
                for loop in loops:
                    loop.kill()
                    loop.wait()
    base = next((cpu for load, name, _, cpu in rows if load == "idle" and name == "1 thread"), None)
    base = base or rows[0][3]
    print("\n| Machine | Setting | Wall (s) | CPU (s) | CPU / first idle row |")
    print("|---|---|---:|---:|---:|")
    for load, name, wall, cpu in rows:
        print(f"| {load} | {name} | {wall:.1f} | {cpu:.1f} | {cpu / base:.2f} |")
    print(f"\n{args.iterations} iterations of the toy preset, {os.cpu_count()} CPUs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
