"""A node that dies: a real two-node Ray cluster on this machine (``ray start --head`` and a
second ``ray start --address``, one CPU each, their own temp folder and ports), ``diffhead batch
--address`` of its head as a user runs it, and the second node's raylet SIGKILLed while it runs
an avatar that has checkpointed. The avatar is retried on the surviving node, resumes from its
checkpoint, and the batch ends with every bundle valid and the attempts in the manifest.

Both nodes share this machine's disk, as a real cluster shares ``--out`` on a network file
system (docs/cli.md, "Many avatars"). The optimisers run single-threaded (``OMP_NUM_THREADS=1``), so
the resumed avatar equals the uninterrupted one bit for bit."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from diffhead_formats.bundle import read_bundle
from tests.batch.helpers import ONE_THREAD, PROMPTS, same_bundle, smoke_args

psutil = pytest.importorskip("psutil", reason="psutil comes with Ray")
pytest.importorskip("ray", reason='Ray is an optional extra: pip install -e ".[ray]"')

#: a dead node is noticed within about a second and a half instead of Ray's default ~30 s
FAST_HEALTH_CHECKS = {
    "RAY_health_check_period_ms": "500",
    "RAY_health_check_timeout_ms": "500",
    "RAY_health_check_failure_threshold": "3",
    "RAY_health_check_initial_delay_ms": "0",
}


def _free_ports(n: int) -> list[int]:
    """``n`` ports free right now (each bound, read and released; the OS does not hand them
    out again at once)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _ray_start(args: list[str], env: dict) -> subprocess.Popen:
    """``ray start --block ...`` in a session of its own: it owns the node's processes."""
    ray_bin = str(Path(sys.executable).with_name("ray"))
    return subprocess.Popen(
        [ray_bin, "start", "--block", "--num-cpus", "1", "--disable-usage-stats", *args],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _raylet_of(node: subprocess.Popen, deadline: float) -> psutil.Process:
    while time.monotonic() < deadline:
        if node.poll() is not None:
            raise RuntimeError(f"ray start exited with {node.returncode}")
        for p in psutil.Process(node.pid).children(recursive=True):
            try:
                if p.name() == "raylet":
                    return p
            except psutil.NoSuchProcess:
                continue
        time.sleep(0.2)
    raise RuntimeError("the node's raylet did not start")


def _stop(nodes: list[subprocess.Popen], temp: str) -> None:
    """End every process of these nodes, by pid: the ``ray start`` processes, their process
    groups, and whatever else names this cluster's own temp folder (agents re-parented after a
    raylet died)."""
    procs = []
    for node in nodes:
        try:
            procs += [psutil.Process(node.pid), *psutil.Process(node.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            pass
    for p in psutil.process_iter(["cmdline", "open_files"]):
        try:
            names = [*(p.info["cmdline"] or []), *(f.path for f in p.info["open_files"] or [])]
        except (psutil.Error, TypeError):
            continue
        if any(temp in a for a in names) and p.pid != os.getpid():
            procs.append(p)
    for p in procs:
        try:
            p.terminate()
        except psutil.Error:
            pass
    for node in nodes:  # ``ray start --block`` stops its own processes on SIGTERM
        try:
            node.wait(timeout=10)
        except subprocess.TimeoutExpired:
            node.kill()
    _, alive = psutil.wait_procs(procs, timeout=3)
    for p in alive:
        try:
            if (
                p.status() != psutil.STATUS_ZOMBIE
            ):  # a zombie has ended already (its parent reaps it)
                p.kill()
        except psutil.Error:
            pass


@pytest.fixture
def two_node_cluster():
    """A head and a worker node, one CPU each; yields ``(address, the worker's raylet)``."""
    temp = tempfile.mkdtemp(
        prefix="dh-ray-", dir="/tmp"
    )  # short: Ray's socket paths must fit 107 bytes
    gcs, head_nm, head_om, worker_nm, worker_om, low = _free_ports(6)
    env = {**os.environ, **FAST_HEALTH_CHECKS, **ONE_THREAD}
    env.pop("RAY_ADDRESS", None)
    nodes = []
    try:
        nodes.append(
            _ray_start(
                [
                    "--head",
                    "--port",
                    str(gcs),
                    "--temp-dir",
                    temp,
                    "--include-dashboard",
                    "false",
                    "--node-manager-port",
                    str(head_nm),
                    "--object-manager-port",
                    str(head_om),
                ],
                env,
            )
        )
        deadline = time.monotonic() + 90
        _raylet_of(nodes[0], deadline)
        while not (Path(temp) / "ray_current_cluster").is_file() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = f"127.0.0.1:{gcs}"
        nodes.append(
            _ray_start(
                [
                    "--address",
                    address,
                    "--node-manager-port",
                    str(worker_nm),
                    "--object-manager-port",
                    str(worker_om),
                ],
                env,
            )
        )
        raylet = _raylet_of(nodes[1], deadline)
        yield address, raylet
    finally:
        _stop(nodes, temp)
        shutil.rmtree(temp, ignore_errors=True)


def _runner_node(pid: int, raylet: psutil.Process) -> bool:
    """The optimiser ``pid`` runs under ``raylet`` (optimiser -> Ray worker -> raylet)."""
    try:
        return raylet.pid in [p.pid for p in psutil.Process(pid).parents()]
    except psutil.NoSuchProcess:
        return False


def test_an_avatar_on_a_node_that_dies_resumes_on_the_other_node(
    tmp_path, offline_models, standin_path, local_batch, two_node_cluster
):
    address, raylet = two_node_cluster
    prompts = tmp_path / "prompts.txt"
    prompts.write_text("\n".join(PROMPTS[:2]) + "\n")
    out = tmp_path / "cast"
    args = smoke_args(offline_models, standin_path)
    start = time.monotonic()
    batch = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "optimizer",
            "batch",
            str(prompts),
            "--out",
            str(out),
            "--engine",
            "ray",
            "--address",
            address,
            *args,
            "--progress",
            "json",
        ],
        env={**os.environ, **ONE_THREAD},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    killed = None
    try:
        while batch.poll() is None and killed is None and time.monotonic() - start < 300:
            for run in out.glob("*.run"):
                try:
                    pid = json.loads((run / "lock").read_text())["pid"]
                except (OSError, ValueError, KeyError):
                    continue
                if (run / "checkpoint.pt").is_file() and _runner_node(pid, raylet):
                    raylet.send_signal(signal.SIGKILL)
                    killed = run.name.removesuffix(".run")
                    break
            time.sleep(0.05)
        stdout, stderr = batch.communicate(timeout=300)
    finally:
        if batch.poll() is None:
            batch.kill()
    print(
        f"two-node batch: {time.monotonic() - start:.1f} s, the worker node's raylet killed under {killed}"
    )
    assert killed, "no avatar ran on the second node"
    assert batch.returncode == 0, stderr[-2000:]
    rows = {r["folder"]: r for r in json.loads((out / "manifest.json").read_text())["rows"]}
    assert {r["status"] for r in rows.values()} == {"done"}
    assert rows[killed]["attempts"] == 2  # the lost one and the retry
    others = [f for f in rows if f != killed]
    assert rows[others[0]]["attempts"] == 1
    # the retry ran on the node that survived: the one the other avatar ran on
    survivor = rows[others[0]]["device"].split("ray node ")[1][:12]
    assert f"ray node {survivor}" in rows[killed]["device"]
    for folder in rows:
        bundle = read_bundle(out / folder)  # valid: every file checked
        assert bundle.prompt == rows[folder]["prompt"]
    notes = read_bundle(out / killed).meta["notes"]
    assert any(n.startswith("resumed at iteration") and not n.endswith(" 0") for n in notes), notes
    # the resumed avatar is the uninterrupted one (the local engine's)
    assert same_bundle(out / killed, local_batch[0] / killed)
