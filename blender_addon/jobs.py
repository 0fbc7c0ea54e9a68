"""Running the optimiser from Blender: a child process with JSON-line progress (bpy-free).

``OptimiserJob`` starts ``PYTHON -m optimizer generate ... --progress json`` in its own process
group (Blender never imports torch), reads its stdout on a thread into a queue, and keeps
stderr for error messages. The UI polls ``poll()`` from a ``bpy.app.timers`` callback on the
main thread; batch mode calls ``wait()``.

Cancel never loses a run: after SIGTERM the optimiser abandons the iteration in progress (or
finishes an optimiser step under way), checkpoints the last iteration boundary and exits (130)
(``optimizer.train.loop.Trainer.run``), so ``request_cancel()`` sends
SIGTERM once to the process group (on Windows ``CTRL_BREAK_EVENT`` to the child's console group:
:mod:`.diffhead_formats.processes`) and waits for that boundary: ``cancel_wait_s`` =
max(60 s, 5 x the slowest iteration seen), the slowest iteration taken from the progress
events (``1 / it_per_s``, the run's mean rate, and the time between two events divided by the
iterations between them, which sees one slow stretch). The paper preset on a CPU is about
10 s an iteration, so Cancel waits 60 s there; only after that wait is the group SIGKILLed,
with a message that progress since the last periodic checkpoint may be lost. ``poll()`` does
the escalation for the UI (non-blocking, the panel shows "saving checkpoint..."); ``cancel()``
is the blocking form.
"""

from __future__ import annotations

import queue
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .diffhead_formats.child import OFFLINE_ENV, OptimiserProcess, optimiser_command
from .diffhead_formats.protocol import DONE, PROGRESS

__all__ = [
    "GenerateRequest",
    "TrackRequest",
    "OptimiserJob",
    "check_python",
    "MIN_CANCEL_WAIT_S",
    "SLOWEST_ITERATIONS",
]

MIN_CANCEL_WAIT_S = 60.0  # the least Cancel waits for the checkpoint before SIGKILL
SLOWEST_ITERATIONS = 5.0  # ... and at least this many of the slowest iteration seen


@dataclass
class GenerateRequest:
    prompt: str
    out: str
    python: str = sys.executable
    preset: str = "paper"
    seed: int = 0
    iterations: int = 0  # 0 = the preset's
    model: str = ""
    sam: str = ""
    flame: str = ""
    device: str = "auto"
    extra: list[str] = field(default_factory=list)
    #: Blender's online access is off: the child gets HF_HUB_OFFLINE=1 (models only from the cache or folders)
    offline: bool = False
    #: an edit: the bundle it continues (``diffhead edit``; its head model and preset are the source's)
    edit_source: str = ""
    keep: str = ""  # an edit's --keep: "", "geometry" or "texture"

    def command(self) -> list[str]:
        """The optimiser's argv: ``diffhead generate`` (``diffhead edit`` of ``edit_source``)."""
        if self.edit_source:
            cmd = optimiser_command(
                self.python,
                "edit",
                self.edit_source,
                self.prompt,
                "--out",
                self.out,
                "--seed",
                self.seed,
                "--device",
                self.device,
            )
            options = (
                ("--iterations", self.iterations or ""),
                ("--model", self.model),
                ("--sam", self.sam),
                ("--keep", self.keep),
            )
        else:
            cmd = optimiser_command(
                self.python,
                "generate",
                self.prompt,
                "--out",
                self.out,
                "--preset",
                self.preset,
                "--seed",
                self.seed,
                "--device",
                self.device,
            )
            options = (
                ("--iterations", self.iterations or ""),
                ("--model", self.model),
                ("--sam", self.sam),
                ("--flame", self.flame),
            )
        for flag, value in options:
            if value:
                cmd += [flag, str(value)]
        return cmd + list(self.extra)


@dataclass
class TrackRequest:
    """Animate from Video: ``diffhead track VIDEO --bundle BUNDLE --out OUT`` for the avatar
    ``rig`` (its armature's name), the sequence then keyed on it."""

    video: str
    bundle: str
    out: str
    rig: str
    python: str = sys.executable
    smoothing: float = 0.0
    offline: bool = False  # the tracker loads no model from a hub

    def command(self) -> list[str]:
        cmd = optimiser_command(
            self.python, "track", self.video, "--bundle", self.bundle, "--out", self.out,
            "--progress", "json",
        )  # fmt: skip
        if self.smoothing:
            cmd += ["--smoothing", str(self.smoothing)]
        return cmd


def check_python(python: str) -> tuple[bool, str]:
    """Can ``python`` import the optimiser and torch? Returns ``(ok, message)``."""
    if not python or not Path(python).exists():
        return False, f"no such interpreter: {python!r}"
    code = "import torch, optimizer; print(optimizer.__version__, torch.__version__, torch.cuda.is_available())"
    try:
        out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"{python}: {exc}"
    if out.returncode != 0:
        return (
            False,
            f"{python} cannot import the optimiser: {(out.stderr.strip().splitlines() or ['?'])[-1]}",
        )
    version, torch_version, cuda = out.stdout.split()
    return (
        True,
        f"diffhead {version}, torch {torch_version}, CUDA {'available' if cuda == 'True' else 'not available'}",
    )


class OptimiserJob:
    """The optimiser as a child process. ``command`` replaces ``request.command()`` (a stand-in
    child in tests); ``min_wait_s`` is the floor of the Cancel wait."""

    def __init__(
        self,
        request: GenerateRequest | TrackRequest,
        command: list[str] | None = None,
        min_wait_s: float = MIN_CANCEL_WAIT_S,
    ) -> None:
        self.request = request
        self.command = list(command) if command is not None else request.command()
        self.min_wait_s = float(min_wait_s)
        self.slowest_iteration_s = 0.0  # measured from the progress events (reader thread)
        self._last_progress: tuple[int, float] | None = None  # (iteration, monotonic time)
        self.cancel_requested_at: float | None = None
        self.cancel_deadline: float | None = None
        self.killed = False
        self.events: queue.Queue = queue.Queue()
        self.latest: dict = {}
        self.bundle: str | None = None
        self.sequence: str | None = None  # a track's output (its done event)
        self.returncode: int | None = None
        self.process = OptimiserProcess(self.command, env=OFFLINE_ENV if request.offline else None)

    def start(self) -> None:
        self.process.start()
        threading.Thread(target=self._read_events, daemon=True).start()

    def _read_events(self) -> None:
        for event in self.process.events():
            self._observe(event, time.monotonic())
            self.events.put(event)

    @property
    def stderr_lines(self) -> list[str]:
        return self.process.stderr_lines

    def _observe(self, event: dict, now: float) -> None:
        """Keep the slowest iteration seen: ``1 / it_per_s`` and the time between two progress
        events over the iterations between them (received times: the child prints unbuffered)."""
        if event.get("event") != PROGRESS:
            return
        try:
            iteration, rate = int(event["iteration"]), float(event.get("it_per_s", 0.0))
        except (KeyError, TypeError, ValueError):
            return
        seconds = [1.0 / rate] if rate > 0 and rate == rate else []
        if self._last_progress is not None and iteration > self._last_progress[0]:
            seconds.append((now - self._last_progress[1]) / (iteration - self._last_progress[0]))
        self._last_progress = (iteration, now)
        self.slowest_iteration_s = max([self.slowest_iteration_s, *seconds])

    @property
    def cancel_wait_s(self) -> float:
        """How long Cancel waits for the checkpoint before SIGKILL."""
        return max(self.min_wait_s, SLOWEST_ITERATIONS * self.slowest_iteration_s)

    @property
    def cancelling(self) -> bool:
        """Cancel was asked and the child is still saving its checkpoint."""
        return self.cancel_requested_at is not None and self.running

    def poll(self) -> list[dict]:
        """New events since the last call (main thread); updates ``latest`` and ``bundle``."""
        new = []
        while True:
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                break
            new.append(event)
            if event.get("event") == PROGRESS:
                self.latest = event
            elif event.get("event") == DONE:
                self.bundle = event.get("bundle")
                self.sequence = event.get("sequence")
        if self.cancelling and time.monotonic() >= self.cancel_deadline:
            self._kill()
        if self.returncode is None:  # never blocks: Blender's main thread calls this from a timer
            self.returncode = self.process.returncode
        return new

    @property
    def started(self) -> bool:
        return self.process.popen is not None

    @property
    def running(self) -> bool:
        return self.process.running

    def wait(self, timeout: float | None = None) -> int:
        self.process.wait(timeout=timeout)
        time.sleep(0.05)  # let the reader threads drain the pipes
        self.poll()
        return self.returncode

    def request_cancel(self) -> None:
        """Send SIGTERM to the process group, once: the optimiser abandons its iteration,
        checkpoints and exits 130. ``poll()`` SIGKILLs only ``cancel_wait_s`` later."""
        if not self.running or self.cancel_requested_at is not None:
            return
        self.cancel_requested_at = time.monotonic()
        self.cancel_deadline = self.cancel_requested_at + self.cancel_wait_s
        self.process.request_stop()

    def cancel(self) -> None:
        """Blocking Cancel: SIGTERM once, wait up to ``cancel_wait_s`` for the checkpoint, then SIGKILL."""
        self.request_cancel()
        if self.cancel_deadline is None:
            return
        try:
            self.process.wait(timeout=max(self.cancel_deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            self._kill()
        time.sleep(0.05)  # let the reader threads drain the pipes
        self.poll()

    def _kill(self) -> None:
        """The last resort: SIGKILL the group (a checkpoint being written is lost)."""
        if not self.running:
            return
        if not self.process.kill():
            return
        self.killed = True
        self.process.wait()

    @property
    def pid(self) -> int | None:
        """The optimiser's process id (None before ``start``)."""
        return self.process.pid

    @property
    def cancel_message(self) -> str:
        """What the UI shows while and after cancelling ("" when Cancel was not asked)."""
        if self.cancel_requested_at is None:
            return ""
        if self.killed:
            return (
                f"the optimiser did not stop within {self.cancel_wait_s:.0f} s of Cancel and was killed: "
                "the run may be lost (progress since its last periodic checkpoint is)"
            )
        if self.running:
            left = max(self.cancel_deadline - time.monotonic(), 0.0)
            return f"saving checkpoint... (forced stop in {left:.0f} s)"
        return "cancelled; the checkpoint is kept"

    @property
    def error(self) -> str:
        """The child's error as plain text (never an unpickled exception)."""
        return self.process.error(tail=5)
