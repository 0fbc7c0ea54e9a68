"""A run's life around its iterations (threestudio's hooks apart from ``training_step``):
the outputs it claims, the signals that stop it, the JSON progress stream. The Trainer calls
these; the command line and the viewer use the same stop-signal rules. No torch here.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from diffhead_formats.processes import stop_signals
from diffhead_formats.protocol import event_line

from ..outputs import OutputLock, clean_run_dir, make_run_dir, recover_leftovers

__all__ = ["main_thread", "interrupt", "handling_stop_signals", "claim_outputs", "write_json_line"]


def main_thread() -> bool:
    """Signal handlers can only be set (and signals only be raised usefully) on the main thread."""
    return threading.current_thread() is threading.main_thread()


def interrupt(signum, frame) -> None:
    """A stop signal's handler that stops as Ctrl-C does: ``KeyboardInterrupt`` where the main
    thread is, so that the command's clean-up runs."""
    raise KeyboardInterrupt


@contextlib.contextmanager
def handling_stop_signals(handler: Callable, signals=None) -> Iterator[None]:
    """``handler`` for every stop signal (:func:`diffhead_formats.processes.stop_signals`, or
    ``signals``) while the block runs, the previous handlers back after it; nothing off the main
    thread (a run started from a thread is stopped by its caller)."""
    chosen = tuple(signals) if signals is not None else stop_signals()
    previous = {s: signal.signal(s, handler) for s in chosen} if main_thread() else {}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def claim_outputs(
    out: Path, run_dir: Path, check: Callable[[], list[str]]
) -> tuple[OutputLock, list[str]]:
    """Make ``run_dir``, take its lock, recover leftovers of an interrupted write beside ``out``
    and run ``check`` (the output policy) under the lock; returns the held lock and the notes.
    On a refusal nothing is left held, and a run folder made here is removed."""
    created = make_run_dir(run_dir)
    lock = OutputLock(run_dir)
    try:
        lock.acquire()
        notes = lock.notes + recover_leftovers(out)
        notes += check()
    except BaseException:
        lock.release()
        if created:
            clean_run_dir(run_dir)
        raise
    return lock, notes


def write_json_line(event: dict) -> None:
    """``--progress json``: one event a line on stdout. A reader that went away (``| head -1``,
    a closed panel) is a request to stop: the run checkpoints and stops, as after SIGTERM,
    instead of dying of a BrokenPipeError (later writes go to /dev/null)."""
    try:
        print(event_line(event), flush=True)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # Python's advice: no second error at exit
        os.close(devnull)
        if main_thread():
            signal.raise_signal(signal.SIGTERM)
