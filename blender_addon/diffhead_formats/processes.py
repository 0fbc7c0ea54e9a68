"""Starting and stopping the optimiser as a child process, on POSIX and on Windows
(standard library only: the add-on's jobs use it, the optimiser's stop signals come from it).

- POSIX: the child leads a new session, so its whole process group can be signalled; a stop
  request is SIGTERM to the group, the last resort SIGKILL to the group.
- Windows has no process groups in that sense and no SIGTERM to send: the child gets
  ``CREATE_NEW_PROCESS_GROUP`` (so a console break reaches it and not Blender), a stop request is
  ``CTRL_BREAK_EVENT``, which Python delivers as ``SIGBREAK``, and the last resort is
  ``TerminateProcess`` (``Popen.kill``).

The optimiser checkpoints and exits on every signal of :func:`stop_signals`.
"""

from __future__ import annotations

import os
import signal
import subprocess

__all__ = ["child_options", "stop_signals", "request_stop", "kill"]

#: ``subprocess.CREATE_NEW_PROCESS_GROUP`` (defined by ``subprocess`` on Windows only)
CREATE_NEW_PROCESS_GROUP = 0x00000200


def child_options(platform: str = os.name) -> dict:
    """The ``subprocess.Popen`` keyword arguments that put the child in a group of its own."""
    if platform == "nt":
        return {
            "creationflags": getattr(
                subprocess, "CREATE_NEW_PROCESS_GROUP", CREATE_NEW_PROCESS_GROUP
            )
        }
    return {"start_new_session": True}


def stop_signals() -> tuple[signal.Signals, ...]:
    """The signals that ask a run to checkpoint and stop: SIGINT, SIGTERM and, where it exists
    (Windows), SIGBREAK."""
    found = [signal.SIGINT, signal.SIGTERM]
    if hasattr(signal, "SIGBREAK"):
        found.append(signal.SIGBREAK)
    return tuple(found)


def request_stop(proc: subprocess.Popen, platform: str = os.name) -> None:
    """Ask ``proc`` (started with :func:`child_options`) to checkpoint and stop."""
    try:
        if platform == "nt":
            proc.send_signal(signal.CTRL_BREAK_EVENT)
        else:
            os.killpg(os.getpgid(proc.pid), signal.SIGTERM)
    except (ProcessLookupError, OSError):  # it ended just now
        pass


def kill(proc: subprocess.Popen, platform: str = os.name) -> bool:
    """End ``proc`` (and, on POSIX, its group) at once; False when it had already ended."""
    try:
        if platform == "nt":
            proc.kill()
        else:
            os.killpg(os.getpgid(proc.pid), signal.SIGKILL)
    except (ProcessLookupError, OSError):
        return False
    return True
