"""One avatar of a batch: ``diffhead generate`` as a child process, resumed from its checkpoint
when one is there. Both engines run this (the Ray engine inside a Ray task), so an avatar runs
the same way everywhere; nothing here imports torch.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

from diffhead_formats.protocol import CANCELLED_RETURNCODES, DONE, ERROR_PREFIX, PROGRESS, parse_event_line

from ..outputs import bundle_identity, bundle_meta, run_dir_of

__all__ = ["AvatarJob", "AvatarResult", "run_avatar", "is_done"]


@dataclasses.dataclass
class AvatarJob:
    prompt: str
    seed: int
    out: str  # the bundle folder
    args: tuple[str, ...] = ()  # the batch's generate options, then the row's --set
    python: str = sys.executable
    env: dict[str, str] | None = None  # added to the child's environment


@dataclasses.dataclass
class AvatarResult:
    status: str  # "done", "failed" (not worth retrying: bad input, a failed optimisation) or "died"
    seconds: float
    device: str
    returncode: int | None = None
    error: str | None = None
    bundle: str | None = None


def is_done(out: str | Path, prompt: str, seed: int) -> bool:
    """``out`` holds the finished bundle of exactly this prompt and seed."""
    meta = bundle_meta(Path(out))
    return meta is not None and bundle_identity(meta) == (prompt, seed)


def _die_with_parent() -> None:
    """In the child (Linux): SIGTERM when the process that started it dies (a Ray worker killed,
    the batch itself killed), so that it checkpoints and frees its folder instead of running on."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_avatar(job: AvatarJob, on_event: Callable[[dict], None] | None = None) -> AvatarResult:
    """Run (or resume) one avatar to its bundle. ``on_event`` gets the child's progress events."""
    device = f"{socket.gethostname()}: {_requested_device(job.args)}"
    start = time.perf_counter()
    if is_done(job.out, job.prompt, job.seed):
        return AvatarResult("done", 0.0, device, 0, bundle=job.out)
    resume = ["--resume"] if (run_dir_of(Path(job.out)) / "checkpoint.pt").is_file() else []
    cmd = [job.python, "-m", "optimizer", "generate", job.prompt, "--out", job.out, "--seed", str(job.seed),
           *job.args, *resume, "--progress", "json"]
    env = {**os.environ, **(job.env or {})}
    try:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
    except OSError as exc:
        return AvatarResult("failed", 0.0, device, None, f"could not start {job.python}: {exc}")
    stderr: list[str] = []
    reader = threading.Thread(target=lambda: stderr.extend(proc.stderr), daemon=True)
    reader.start()
    bundle = None
    for line in proc.stdout:
        event = parse_event_line(line)
        if event is None:
            continue
        if event.get("event") == DONE:
            bundle = event.get("bundle")
        if on_event is not None and event.get("event") in (PROGRESS, DONE):
            on_event(event)
    code = proc.wait()
    reader.join(timeout=5)
    seconds = time.perf_counter() - start
    if code == 0 and bundle:
        return AvatarResult("done", seconds, device, code, bundle=bundle)
    errors = [l.strip() for l in stderr if l.startswith(ERROR_PREFIX)]
    error = errors[-1] if errors else (stderr[-1].strip() if stderr else f"exit code {code}")
    # bad input (exit 2) or a failed optimisation (1) would fail again; a killed or interrupted
    # run resumes from its checkpoint
    died = code < 0 or code in CANCELLED_RETURNCODES or code == 137
    if died:
        error = f"the optimiser was stopped (exit {code}): {error}"
    return AvatarResult("died" if died else "failed", seconds, device, code, error)


def _requested_device(args: tuple[str, ...]) -> str:
    args = list(args)
    return args[args.index("--device") + 1] if "--device" in args[:-1] else "auto"
