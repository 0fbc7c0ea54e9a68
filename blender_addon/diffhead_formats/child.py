"""The optimiser as a child process: the one client that every driver uses (standard library only).

The add-on's jobs (``blender_addon.jobs``), a batch's avatars (``optimizer.batch.avatar_run``) and the
Blender batch (``blender_addon.batch``) all start ``PYTHON -m optimizer COMMAND ... --progress
json``, read its :mod:`.protocol` events from stdout and take its error from stderr. This module
is that once:

- :func:`optimiser_command` builds the argv;
- :class:`OptimiserProcess` starts it in a process group of its own (:mod:`.processes`), reads
  stderr on a thread (its last lines kept), yields the events of stdout (:meth:`~OptimiserProcess.events`),
  asks it to stop (SIGTERM / ``CTRL_BREAK_EVENT``: it checkpoints and exits 130) or kills it, and
  gives its error as text (:meth:`~OptimiserProcess.error`).

What a driver does with the events (a queue for Blender's timer, a manifest, printed lines) stays
with the driver.
"""

from __future__ import annotations

import os
import subprocess
import threading
from collections.abc import Callable, Iterator, Sequence

from . import processes
from .protocol import ERROR_PREFIX, parse_event_line

__all__ = ["optimiser_command", "OptimiserProcess", "OFFLINE_ENV", "STDERR_LINES_KEPT"]

#: what a child started offline gets in its environment: models only from the cache or folders
OFFLINE_ENV = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
#: how many of the child's last stderr lines are kept for its error message
STDERR_LINES_KEPT = 200


def optimiser_command(
    python: str, command: str, *arguments: str, progress: bool = True
) -> list[str]:
    """``[python, "-m", "optimizer", command, *arguments, "--progress", "json"]`` (``progress``
    False: without the last two, for a command that prints no events)."""
    return [str(python), "-m", "optimizer", command, *map(str, arguments)] + (
        ["--progress", "json"] if progress else []
    )


class OptimiserProcess:
    """One run of ``argv`` (:func:`optimiser_command`). ``env`` is added to this process's
    environment (``PYTHONUNBUFFERED=1`` always: events arrive as they are printed);
    ``keep_stderr`` False lets the child's stderr through to ours instead of keeping it;
    ``preexec_fn`` runs in the child before it starts (POSIX)."""

    def __init__(
        self,
        argv: Sequence[str],
        env: dict[str, str] | None = None,
        keep_stderr: bool = True,
        preexec_fn: Callable[[], None] | None = None,
    ) -> None:
        self.argv = [str(a) for a in argv]
        self.env = dict(env or {})
        self.keep_stderr = keep_stderr
        self.preexec_fn = preexec_fn
        self.stderr_lines: list[str] = []
        self.popen: subprocess.Popen | None = None
        self._stderr_reader: threading.Thread | None = None

    def start(self) -> None:
        """Start the child (``OSError`` when the interpreter cannot be started)."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.env}
        extra = {"preexec_fn": self.preexec_fn} if self.preexec_fn is not None else {}
        self.popen = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE if self.keep_stderr else None,
            text=True,
            env=env,
            **processes.child_options(),
            **extra,
        )
        if self.keep_stderr:
            self._stderr_reader = threading.Thread(target=self._read_stderr, daemon=True)
            self._stderr_reader.start()

    def _read_stderr(self) -> None:
        for line in self.popen.stderr:
            self.stderr_lines.append(line.rstrip())
            del self.stderr_lines[:-STDERR_LINES_KEPT]

    def events(self, other: Callable[[str], None] | None = None) -> Iterator[dict]:
        """The child's events, as it prints them, until its stdout closes (blocking); its other
        lines (a library's print) go to ``other``, or are skipped."""
        for line in self.popen.stdout:
            event = parse_event_line(line)
            if event is not None:
                yield event
            elif other is not None:
                other(line)

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        """The exit code once the child has ended (None before)."""
        return None if self.popen is None else self.popen.poll()

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the child's end (``subprocess.TimeoutExpired`` after ``timeout``), then for
        its stderr to be read to the end; its exit code."""
        code = self.popen.wait(timeout=timeout)
        if self._stderr_reader is not None:
            self._stderr_reader.join(timeout=5)
        return code

    def request_stop(self) -> None:
        """Ask the child to checkpoint and stop (its whole process group)."""
        if self.popen is not None:
            processes.request_stop(self.popen)

    def kill(self) -> bool:
        """End the child's group at once (a checkpoint being written is lost); False when it had
        already ended."""
        return self.popen is not None and processes.kill(self.popen)

    def error(self, tail: int = 1) -> str:
        """The child's error as plain text: its last ``diffhead: error:`` line, else its last
        ``tail`` stderr lines, else its exit code."""
        errors = [line.strip() for line in self.stderr_lines if line.startswith(ERROR_PREFIX)]
        if errors:
            return errors[-1]
        lines = [line for line in self.stderr_lines if line.strip()][-tail:]
        return "\n".join(lines) if lines else f"exit code {self.returncode}"
