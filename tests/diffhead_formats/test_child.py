"""The one client of the optimiser's child process: a real child that speaks the protocol
(events on stdout among other prints, an error line on stderr, the stop signals)."""

import os
import sys

import pytest

from diffhead_formats.child import OptimiserProcess, optimiser_command
from diffhead_formats.protocol import ERROR_PREFIX, EXIT_INTERRUPTED

#: prints what an optimiser prints: events among a library's lines, then an error or a stop
SPEAKER = """
import json, os, signal, sys, time
from diffhead_formats.processes import stop_signals
print("Loading weights 100%", flush=True)                      # a library's bar, not an event
print(json.dumps({"event": "progress", "iteration": 1, "total": 2}), flush=True)
print("{not json", flush=True)
mode = sys.argv[1]
if mode == "fail":
    print("Traceback (most recent call last):", file=sys.stderr)
    print("%s no such file: /x/head.pkl" % sys.argv[2], file=sys.stderr)
    print("more noise after it", file=sys.stderr, flush=True)
    sys.exit(2)
if mode == "wait":
    stopped = []
    for s in stop_signals():
        signal.signal(s, lambda n, f: stopped.append(n))
    print(json.dumps({"event": "note", "message": "ready"}), flush=True)
    while not stopped:
        time.sleep(0.01)
    sys.exit(130)
print("only noise", file=sys.stderr, flush=True)
print(json.dumps({"event": "done", "mark": os.environ.get("DIFFHEAD_TEST_MARK")}), flush=True)
"""


def _speaker(mode, *args, env=None):
    return OptimiserProcess([sys.executable, "-c", SPEAKER, mode, *args], env=env)


def test_the_command_is_the_optimiser_module_with_json_progress():
    assert optimiser_command("py", "generate", "a zombie", "--seed", 3) == [
        "py",
        "-m",
        "optimizer",
        "generate",
        "a zombie",
        "--seed",
        "3",
        "--progress",
        "json",
    ]
    assert optimiser_command("py", "view", "B", progress=False) == [
        "py",
        "-m",
        "optimizer",
        "view",
        "B",
    ]


def test_events_are_the_protocol_lines_only_and_the_environment_is_added_to_ours():
    process = _speaker("ok", env={"DIFFHEAD_TEST_MARK": "1"})
    process.start()
    events = list(process.events())
    assert [e["event"] for e in events] == ["progress", "done"] and events[-1]["mark"] == "1"
    assert process.wait(timeout=30) == 0
    assert process.error() == "only noise"  # no error line: the last stderr line


def test_the_error_is_the_last_error_line_not_the_noise_after_it():
    process = _speaker("fail", ERROR_PREFIX)
    process.start()
    list(process.events())
    assert process.wait(timeout=30) == 2
    assert process.error() == f"{ERROR_PREFIX} no such file: /x/head.pkl"
    assert len(process.stderr_lines) == 3


@pytest.mark.skipif(os.name == "nt", reason="the POSIX branch")
def test_a_stop_request_ends_it_as_cancelled():
    process = _speaker("wait")
    process.start()
    events = process.events()
    assert next(events)["event"] == "progress" and next(events)["message"] == "ready"
    assert process.running and os.getpgid(process.pid) == process.pid
    process.request_stop()
    assert process.wait(timeout=30) == EXIT_INTERRUPTED and not process.running
    assert process.error() == f"exit code {EXIT_INTERRUPTED}"
    assert not process.kill()  # nothing left to end


def test_an_interpreter_that_is_not_there_is_an_os_error():
    with pytest.raises(OSError):
        OptimiserProcess(["/no/such/python", "-m", "optimizer"]).start()
