"""Running the optimiser from Blender: a child process with JSON-line progress (bpy-free).

``OptimiserJob`` starts ``PYTHON -m optimizer generate ... --progress json`` in its own process
group (Blender never imports torch), reads its stdout on a thread into a queue, and keeps
stderr for error messages. The UI polls ``poll()`` from a ``bpy.app.timers`` callback on the
main thread; batch mode calls ``wait()``. ``cancel()`` terminates, then kills, the whole group.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["GenerateRequest", "OptimiserJob", "check_python"]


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

    def command(self) -> list[str]:
        cmd = [self.python, "-m", "optimizer", "generate", self.prompt, "--out", self.out, "--preset", self.preset,
               "--seed", str(self.seed), "--device", self.device, "--progress", "json"]
        for flag, value in (("--iterations", self.iterations or ""), ("--model", self.model), ("--sam", self.sam),
                            ("--flame", self.flame)):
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
    def __init__(self, request: GenerateRequest) -> None:
        self.request = request
        self.events: queue.Queue = queue.Queue()
        self.latest: dict = {}
        self.bundle: str | None = None
        self.stderr_lines: list[str] = []
        self.returncode: int | None = None
        self._proc: subprocess.Popen | None = None

    def start(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self._proc = subprocess.Popen(self.request.command(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True, env=env, start_new_session=True)
        threading.Thread(target=self._read_stdout, daemon=True).start()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _read_stdout(self) -> None:
        for line in self._proc.stdout:
            line = line.strip()
            if line.startswith("{"):
                try:
                    self.events.put(json.loads(line))
                except json.JSONDecodeError:
                    pass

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
            if event.get("event") == "progress":
                self.latest = event
            elif event.get("event") == "done":
                self.bundle = event.get("bundle")
        if self._proc is not None and self.returncode is None and self._proc.poll() is not None:
            self._proc.wait()
            self.returncode = self._proc.returncode
        return new

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def wait(self, timeout: float | None = None) -> int:
        self._proc.wait(timeout=timeout)
        import time

        time.sleep(0.05)  # let the reader threads drain the pipes
        self.poll()
        return self.returncode

    def cancel(self, grace: float = 5.0) -> None:
        """End the whole process group: SIGTERM (the optimiser checkpoints), then SIGKILL."""
        if not self.running:
            return
        pgid = os.getpgid(self._proc.pid)
        os.killpg(pgid, signal.SIGTERM)
        try:
            self._proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            os.killpg(pgid, signal.SIGKILL)
            self._proc.wait()
        self.poll()

    @property
    def error(self) -> str:
        """The child's error as plain text (never an unpickled exception)."""
        errors = [l for l in self.stderr_lines if l.startswith("diffhead: error:")]
        return errors[-1] if errors else "\n".join(self.stderr_lines[-5:])
