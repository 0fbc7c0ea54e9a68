"""Running the optimiser from Blender: a child process with JSON-line progress (bpy-free).

``OptimiserJob`` starts ``PYTHON -m optimizer generate ... --progress json`` in its own process
group (Blender never imports torch), reads its stdout on a thread into a queue, and keeps
stderr for error messages. The UI polls ``poll()`` from a ``bpy.app.timers`` callback on the
main thread; batch mode calls ``wait()``.

Cancel never loses a run: the optimiser checkpoints and exits (130) at the next iteration
boundary after SIGTERM (``optimizer.train.loop.Trainer.run``), so ``request_cancel()`` sends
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

import json
import os
import queue
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .diffhead_formats import processes
from .diffhead_formats.constants import bundle_identity
from .diffhead_formats.protocol import DONE, ERROR_PREFIX, PROGRESS, parse_event_line

__all__ = ["GenerateRequest", "OptimiserJob", "check_python", "MIN_CANCEL_WAIT_S", "SLOWEST_ITERATIONS"]

MIN_CANCEL_WAIT_S = 60.0  # the least Cancel waits for the checkpoint before SIGKILL
SLOWEST_ITERATIONS = 5.0  # ... and at least this many of the slowest iteration seen


def existing_avatar(folder: str | Path, prompt: str, seed: int) -> bool:
    """Is ``folder`` already the bundle of exactly ``prompt`` and ``seed``? False when nothing is
    there; ``ValueError`` (naming the folder and what it holds) when anything else is, which a
    new run must not replace: another prompt's bundle (the name's hash collided) or a user's files."""
    folder = Path(folder)
    if not (folder.exists() or folder.is_symlink()):
        return False
    meta_path = folder / "avatar.json"
    try:
        prompt, seed_held = bundle_identity(json.loads(meta_path.read_text()))
        held = (prompt, int(seed_held))
    except (OSError, ValueError, KeyError, TypeError):
        raise ValueError(f"{folder} exists and is not a diffhead bundle (no readable avatar.json with prompt and "
                         "seed): not replaced; move it or choose another output folder") from None
    if held != (prompt, int(seed)):
        raise ValueError(f"{folder} holds the avatar of {held[0]!r} (seed {held[1]}), not {prompt!r} (seed {seed}): "
                         "not replaced; choose another output folder")
    return True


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
        if self.edit_source:
            cmd = [self.python, "-m", "optimizer", "edit", self.edit_source, self.prompt, "--out", self.out,
                   "--seed", str(self.seed), "--device", self.device, "--progress", "json"]
            options = (("--iterations", self.iterations or ""), ("--model", self.model), ("--sam", self.sam),
                       ("--keep", self.keep))
        else:
            cmd = [self.python, "-m", "optimizer", "generate", self.prompt, "--out", self.out, "--preset", self.preset,
                   "--seed", str(self.seed), "--device", self.device, "--progress", "json"]
            options = (("--iterations", self.iterations or ""), ("--model", self.model), ("--sam", self.sam),
                       ("--flame", self.flame))
        for flag, value in options:
            if value:
                cmd += [flag, str(value)]
        return cmd + list(self.extra)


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
        return False, f"{python} cannot import the optimiser: {(out.stderr.strip().splitlines() or ['?'])[-1]}"
    version, torch_version, cuda = out.stdout.split()
    return True, f"diffhead {version}, torch {torch_version}, CUDA {'available' if cuda == 'True' else 'not available'}"


class OptimiserJob:
    """The optimiser as a child process. ``command`` replaces ``request.command()`` (a stand-in
    child in tests); ``min_wait_s`` is the floor of the Cancel wait."""

    def __init__(self, request: GenerateRequest, command: list[str] | None = None,
                 min_wait_s: float = MIN_CANCEL_WAIT_S) -> None:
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
        self.stderr_lines: list[str] = []
        self.returncode: int | None = None
        self._proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if self.request.offline:
            env.update(HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", HF_DATASETS_OFFLINE="1")
        self._proc = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, env=env, **processes.child_options())
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _read_stdout(self) -> None:
        for line in self._proc.stdout:
            event = parse_event_line(line)
            if event is not None:
                self._observe(event, time.monotonic())
                self.events.put(event)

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

    def _read_stderr(self) -> None:
        for line in self._proc.stderr:
            self.stderr_lines.append(line.rstrip())
            del self.stderr_lines[:-200]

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
        if self.cancelling and time.monotonic() >= self.cancel_deadline:
            self._kill()
        if self._proc is not None and self.returncode is None and self._proc.poll() is not None:
            self._proc.wait()
            self.returncode = self._proc.returncode
        return new

    @property
    def started(self) -> bool:
        return self._proc is not None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def wait(self, timeout: float | None = None) -> int:
        self._proc.wait(timeout=timeout)
        time.sleep(0.05)  # let the reader threads drain the pipes
        self.poll()
        return self.returncode

    def request_cancel(self) -> None:
        """Send SIGTERM to the process group, once: the optimiser checkpoints at the next
        iteration boundary and exits 130. ``poll()`` SIGKILLs only ``cancel_wait_s`` later."""
        if not self.running or self.cancel_requested_at is not None:
            return
        self.cancel_requested_at = time.monotonic()
        self.cancel_deadline = self.cancel_requested_at + self.cancel_wait_s
        processes.request_stop(self._proc)

    def cancel(self) -> None:
        """Blocking Cancel: SIGTERM once, wait up to ``cancel_wait_s`` for the checkpoint, then SIGKILL."""
        self.request_cancel()
        if self.cancel_deadline is None:
            return
        try:
            self._proc.wait(timeout=max(self.cancel_deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            self._kill()
        time.sleep(0.05)  # let the reader threads drain the pipes
        self.poll()

    def _kill(self) -> None:
        """The last resort: SIGKILL the group (a checkpoint being written is lost)."""
        if not self.running:
            return
        if not processes.kill(self._proc):
            return
        self.killed = True
        self._proc.wait()

    @property
    def pid(self) -> int | None:
        """The optimiser's process id (None before ``start``)."""
        return self._proc.pid if self._proc is not None else None

    @property
    def cancel_message(self) -> str:
        """What the UI shows while and after cancelling ("" when Cancel was not asked)."""
        if self.cancel_requested_at is None:
            return ""
        if self.killed:
            return (f"the optimiser did not stop within {self.cancel_wait_s:.0f} s of Cancel and was killed: "
                    "the run may be lost (progress since its last periodic checkpoint is)")
        if self.running:
            left = max(self.cancel_deadline - time.monotonic(), 0.0)
            return f"saving checkpoint... (finishing the current iteration; forced stop in {left:.0f} s)"
        return "cancelled; the checkpoint is kept"

    @property
    def error(self) -> str:
        """The child's error as plain text (never an unpickled exception)."""
        errors = [l for l in self.stderr_lines if l.startswith(ERROR_PREFIX)]
        return errors[-1] if errors else "\n".join(self.stderr_lines[-5:])
