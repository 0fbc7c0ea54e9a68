"""One avatar of a batch: ``diffhead generate`` as a child process, resumed from its checkpoint
when one is there. Both engines run this (the Ray engine inside a Ray task), so an avatar runs
the same way everywhere; nothing here imports torch.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable

from diffhead_formats.child import OptimiserProcess, optimiser_command
from diffhead_formats.layout import CHECKPOINT_FILE, is_bundle_of, run_folder
from diffhead_formats.protocol import CANCELLED_RETURNCODES, DONE, PROGRESS

__all__ = ["AvatarJob", "AvatarResult", "run_avatar", "requested_device"]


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
    # "done"; "failed" (not worth retrying: bad input, a failed optimisation); "died" (killed, its
    # worker or node lost: resumed); "interrupted" (stopped at its checkpoint by the batch's stop);
    # "unstarted" (the batch stopped before this attempt began)
    status: str
    seconds: float
    device: str
    returncode: int | None = None
    error: str | None = None
    bundle: str | None = None


def _die_with_parent() -> None:
    """In the child (Linux): SIGTERM when the process that started it dies (a Ray worker killed,
    the batch itself killed), so that it checkpoints and frees its folder instead of running on."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def run_avatar(
    job: AvatarJob,
    on_event: Callable[[dict], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> AvatarResult:
    """Run (or resume) one avatar to its bundle. ``on_event`` gets the child's progress events.

    ``should_stop()`` is polled every :data:`STOP_POLL_S` while the child runs; once it is true
    the child gets SIGTERM (to its process group), checkpoints and exits, and the result is
    ``interrupted`` (``done`` when the bundle was finished first). An exception here (a
    ``KeyboardInterrupt``, Ray cancelling the task) stops the child the same way and waits for
    its checkpoint before it propagates, so that no optimiser is left running without a parent
    that reads it."""
    device = f"{socket.gethostname()}: {requested_device(job.args)}"
    start = time.perf_counter()
    if is_bundle_of(job.out, job.prompt, job.seed):
        return AvatarResult("done", 0.0, device, 0, bundle=job.out)
    resume = ["--resume"] if (run_folder(job.out) / CHECKPOINT_FILE).is_file() else []
    # a session of its own: a Ctrl-C at the terminal reaches the batch, which stops the child
    # (once), instead of reaching both
    process = OptimiserProcess(
        optimiser_command(
            job.python,
            "generate",
            job.prompt,
            "--out",
            job.out,
            "--seed",
            job.seed,
            *job.args,
            *resume,
        ),
        env=job.env,
        preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
    )
    try:
        process.start()
    except OSError as exc:
        return AvatarResult("failed", 0.0, device, None, f"could not start {job.python}: {exc}")
    stop_sent = threading.Event()
    if should_stop is not None:
        threading.Thread(
            target=_stop_when, args=(process, should_stop, stop_sent), daemon=True
        ).start()
    bundle = None
    try:
        for event in process.events():
            if event.get("event") == DONE:
                bundle = event.get("bundle")
            if event.get("event") in (PROGRESS, DONE) and event.get("device"):
                # the device the run uses, not the one asked for (not "vm: auto")
                device = f"{socket.gethostname()}: {event['device']}"
            if on_event is not None and event.get("event") in (PROGRESS, DONE):
                on_event(event)
        code = process.wait()
    except BaseException:
        stop_sent.set()
        process.request_stop()
        process.wait()
        raise
    seconds = time.perf_counter() - start
    if code == 0 and bundle:
        return AvatarResult("done", seconds, device, code, bundle=bundle)
    error = process.error()
    # bad input (exit 2) or a failed optimisation (1) would fail again; a killed or interrupted
    # run resumes from its checkpoint
    died = code < 0 or code in CANCELLED_RETURNCODES or code == 137
    if died and stop_sent.is_set():
        return AvatarResult(
            "interrupted", seconds, device, code, f"stopped by the batch (exit {code})"
        )
    if died:
        error = f"the optimiser was stopped (exit {code}): {error}"
    return AvatarResult("died" if died else "failed", seconds, device, code, error)


#: seconds between two polls of ``should_stop`` (a stop reaches the optimiser within this)
STOP_POLL_S = 0.2


def _stop_when(
    process: OptimiserProcess, should_stop: Callable[[], bool], sent: threading.Event
) -> None:
    """Ask ``process`` to stop once ``should_stop()`` (polled while it runs); sets ``sent``."""
    while process.running:
        if should_stop():
            sent.set()
            process.request_stop()
            return
        time.sleep(STOP_POLL_S)


def requested_device(args: tuple[str, ...]) -> str:
    """The device the arguments ask for: the last ``--set run.device=...`` (or ``--device``)."""
    device = "auto"
    args = list(args)
    for flag, value in zip(args, args[1:]):
        if flag == "--device":
            device = value
        elif flag == "--set" and value.split("=", 1)[0].strip() == "run.device":
            try:
                device = str(json.loads(value.split("=", 1)[1]))
            except ValueError:
                device = value.split("=", 1)[1]
    return device
