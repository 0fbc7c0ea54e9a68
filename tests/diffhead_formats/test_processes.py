"""Stopping a child as the panel's Cancel does: a real child process, real signals (POSIX here;
the Windows branch is only checked for the options it passes, there is no Windows machine)."""

import os
import subprocess
import sys
import time

import pytest

from diffhead_formats import processes

CHILD = """
import signal, sys, time
from diffhead_formats.processes import stop_signals
stopped = []
for s in stop_signals():
    signal.signal(s, lambda signum, frame: stopped.append(signum))
print("ready", flush=True)
while not stopped:
    time.sleep(0.01)
print("stopped", signal.Signals(stopped[0]).name, flush=True)
sys.exit(130)
"""


def _child(code):
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, **processes.child_options()
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.skipif(os.name == "nt", reason="the POSIX branch")
def test_a_stop_request_reaches_the_childs_handler_and_it_exits_as_cancelled():
    proc = _child(CHILD)
    assert os.getpgid(proc.pid) == proc.pid  # a group of its own: Blender is not signalled
    processes.request_stop(proc)
    assert proc.wait(timeout=20) == 130
    assert proc.stdout.read().strip() == "stopped SIGTERM"


@pytest.mark.skipif(os.name == "nt", reason="the POSIX branch")
def test_kill_ends_the_whole_group_and_says_when_there_was_nothing_to_end():
    code = (
        "import subprocess, sys, time\n"
        "g = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
        "print('ready', flush=True); print(g.pid, flush=True); time.sleep(60)"
    )
    proc = _child(code)
    grandchild = int(proc.stdout.readline())
    assert processes.kill(proc)
    assert proc.wait(timeout=20) == -9
    for _ in range(200):  # the grandchild (same group) goes too; it is reaped by init
        try:
            os.kill(grandchild, 0)
        except ProcessLookupError:
            break
        if open(f"/proc/{grandchild}/stat").read().split()[2] == "Z":
            break
        time.sleep(0.05)
    else:
        pytest.fail("the grandchild survived the group kill")
    assert processes.kill(proc) is False
    processes.request_stop(proc)  # an ended child: nothing to do, no error


def test_windows_children_get_a_console_group_of_their_own_and_a_break_to_stop():
    assert processes.child_options("nt") == {"creationflags": processes.CREATE_NEW_PROCESS_GROUP}
    assert processes.child_options("posix") == {"start_new_session": True}
    import signal

    assert set(processes.stop_signals()) >= {signal.SIGINT, signal.SIGTERM}
    assert len(processes.stop_signals()) == 2 + hasattr(signal, "SIGBREAK")
