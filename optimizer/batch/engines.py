"""Running a batch: the rows to do, an engine that runs them, retries, the manifest, progress.

Both engines run each avatar with :func:`~optimizer.batch.avatar_run.run_avatar` and apply one rule
(:func:`_record`): ``done`` is done; ``failed`` (bad input, a failed optimisation: it would fail
again) is recorded and not retried; ``died`` (the optimiser or its worker killed: SIGKILL, OOM, a
lost node) is retried from the avatar's own checkpoint, at most ``max_retries`` times, then
``failed``. A failure never stops the other rows.

- ``local`` (the default, no Ray): one avatar after another as child processes of this one.
- ``ray``: one Ray task per avatar (``num_gpus`` = ``gpus_per_avatar``: by default 0 with
  ``--device cpu`` or on a cluster without GPUs, else 1), against ``ray.init(address=...)`` or a
  local Ray. A request that no node of the cluster can meet is refused before anything runs
  (:func:`check_feasible`). Ray itself retries nothing (``max_retries=0``): the retries are
  ours, so that each one resumes from the checkpoint and is counted. A row is ``pending`` until
  its task reports that it started (to a small actor, :class:`_Board`, on the driver's node),
  then ``running``; avatars that wait with none running are reported after
  ``report_pending_after`` seconds, with what they ask for and what the cluster has free.

SIGINT or SIGTERM (:class:`_StopOnSignal`): every running avatar is asked to stop at its
checkpoint (its optimiser gets SIGTERM), waiting tasks are cancelled, the rows that ran are
``interrupted``, the rest stay ``pending``, Ray is shut down and :class:`BatchInterrupted` is
raised (the CLI exits 130). Running the same batch again resumes them. A second signal stops
at once (``KeyboardInterrupt``; the optimisers still checkpoint, on their own).
"""

from __future__ import annotations

import dataclasses
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from diffhead_formats.layout import MANIFEST_FILE, is_bundle_of
from diffhead_formats.processes import stop_signals
from diffhead_formats.protocol import (
    AVATAR,
    AVATAR_PROGRESS,
    BATCH,
    PENDING,
    PROGRESS,
    STAGE,
    STOPPING,
    duration_text,
)

from .avatar_run import AvatarJob, AvatarResult, run_avatar
from .manifest import Manifest
from .rows import BatchRow, row_folder_names, set_arguments

__all__ = ["BatchInterrupted", "BatchSettings", "check_feasible", "gpus_per_avatar", "run_batch"]


@dataclasses.dataclass
class BatchSettings:
    out: str
    args: tuple[str, ...] = ()  # generate options shared by every row (--preset, --set, ...)
    engine: str = "local"
    address: str | None = None  # ray: "auto", "HOST:PORT", "ray://HOST:PORT"; None = a local Ray
    device: str | None = (
        None  # the avatars' --device (auto, cpu, cuda): the default GPUs per avatar
    )
    gpus_per_avatar: float | None = None  # None: gpus_per_avatar(device, the cluster's GPUs)
    cpus_per_avatar: float = 1.0
    max_retries: int = 2
    report_pending_after: float = (
        120.0  # ray: seconds of waiting (none running) before it is reported
    )
    python: str = sys.executable
    env: dict[str, str] | None = None  # added to each optimiser's environment


class BatchInterrupted(Exception):
    """The batch was stopped by a signal; ``manifest`` (written) has the rows ``interrupted``."""

    def __init__(self, manifest: Manifest, signal_name: str) -> None:
        super().__init__(f"interrupted by {signal_name}")
        self.manifest, self.signal_name = manifest, signal_name


def run_batch(
    rows: list[BatchRow],
    settings: BatchSettings,
    report: Callable[[dict], None] | None = None,
    check: Callable[[BatchRow], None] | None = None,
) -> Manifest:
    """Run every row not done yet; returns the manifest (also ``OUT/manifest.json``).
    ``check(row)`` raising ``ValueError`` fails that row with its message before anything runs
    (the CLI checks each row's settings as its optimiser will read them). Raises
    :class:`BatchInterrupted` after a SIGINT / SIGTERM, once the running avatars checkpointed."""
    if settings.engine not in ("local", "ray"):
        raise ValueError(f"--engine {settings.engine!r}: choose local or ray")
    if settings.max_retries < 0:
        raise ValueError(f"--max-retries {settings.max_retries}: must be 0 or more")
    if settings.gpus_per_avatar is not None and not 0 <= settings.gpus_per_avatar < float("inf"):
        raise ValueError(
            f"--gpus-per-avatar {settings.gpus_per_avatar:g}: must be a number, 0 or more"
        )
    out = Path(settings.out)
    folders = row_folder_names(rows)
    # read (and refuse) an earlier manifest before anything is created or started
    manifest = Manifest.for_rows(
        out / MANIFEST_FILE, rows, folders, {"engine": settings.engine, "args": list(settings.args)}
    )
    engine = _RayEngine(settings) if settings.engine == "ray" else _LocalEngine(settings)
    with engine:  # Ray started and the request checked against the cluster: refusals come here
        out.mkdir(parents=True, exist_ok=True)
        jobs = [
            AvatarJob(
                e.prompt,
                e.seed,
                str(out / e.folder),
                settings.args + set_arguments(e.settings),
                settings.python,
                settings.env,
            )
            for e in manifest.entries
        ]
        todo = []
        for i, entry in enumerate(manifest.entries):
            if entry.status == "done" and is_bundle_of(jobs[i].out, entry.prompt, entry.seed):
                continue
            entry.status, entry.error, entry.attempts, entry.seconds = "pending", None, 0, 0.0
            try:
                if check is not None:
                    check(BatchRow(entry.prompt, entry.seed, tuple(entry.settings)))
            except ValueError as exc:
                entry.status, entry.error = "failed", str(exc)
                continue
            todo.append(i)
        manifest.write()
        progress = _Progress(manifest, len(todo), report)
        try:
            with _StopOnSignal() as stop:  # after ray.init, which sets its own SIGTERM handler
                engine.run(manifest, jobs, todo, progress, stop)
        finally:
            progress.close()
    if stop.signum is not None:
        raise BatchInterrupted(manifest, stop.name)
    return manifest


class _StopOnSignal:
    """While the batch runs: the first SIGINT / SIGTERM sets ``signum`` (the engines stop their
    avatars at their checkpoints), a second raises ``KeyboardInterrupt``. Only the main thread
    can take signals; elsewhere nothing is installed."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else "none"

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self) -> _StopOnSignal:
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._handle) for s in stop_signals()}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def _record(
    manifest: Manifest, i: int, result: AvatarResult, max_retries: int, stopping: bool = False
) -> bool:
    """Apply one attempt's result to row ``i``; True when the row should run again (never once
    the batch is ``stopping``: a died attempt is then ``interrupted``, resumed by a re-run)."""
    entry = manifest.entries[i]
    entry.seconds += result.seconds
    if result.status != "unstarted":
        entry.device = result.device
    retry = result.status == "died" and entry.attempts <= max_retries and not stopping
    if result.status == "done":
        entry.status, entry.bundle, entry.error = "done", result.bundle, None
    elif result.status == "unstarted":
        entry.status = "pending"
    elif result.status == "interrupted" or (stopping and result.status == "died"):
        entry.status, entry.error = "interrupted", result.error
    else:
        entry.status = "pending" if retry else "failed"
        entry.error = result.error
    manifest.write()
    return retry


def _start(
    manifest: Manifest, i: int, attempt: int | None = None, device: str | None = None
) -> None:
    """Row ``i`` is running (its ``attempt``-th attempt: by default one more)."""
    entry = manifest.entries[i]
    entry.status = "running"
    entry.attempts = entry.attempts + 1 if attempt is None else attempt
    if device is not None:
        entry.device = device
    manifest.write()


class _LocalEngine:
    def __init__(self, settings: BatchSettings) -> None:
        self.settings = settings

    def __enter__(self) -> _LocalEngine:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def run(self, manifest, jobs, todo, progress, stop: _StopOnSignal) -> None:
        for i in todo:
            while not stop.requested:
                _start(manifest, i)
                result = run_avatar(
                    jobs[i],
                    on_event=lambda event, i=i: progress.iteration(i, event),
                    should_stop=lambda: stop.requested,
                )
                if not _record(manifest, i, result, self.settings.max_retries, stop.requested):
                    break
            if stop.requested:
                return
            progress.finished(i)


def gpus_per_avatar(device: str | None, cluster_gpus: float) -> float:
    """The default GPUs a Ray task asks for: none for ``--device cpu`` or on a cluster without
    GPUs (``cluster_gpus`` 0), one otherwise (``--device cuda`` on a cluster without GPUs asks
    for one, and is refused by :func:`check_feasible`)."""
    if device == "cpu":
        return 0.0
    if device == "cuda":
        return 1.0
    return 1.0 if cluster_gpus > 0 else 0.0


def _describe(resources: dict[str, float]) -> str:
    shown = {k: resources.get(k, 0.0) for k in ("CPU", "GPU")}
    shown.update(
        {
            k: v
            for k, v in resources.items()
            if k not in shown
            and k != "memory"
            and k != "object_store_memory"
            and not k.startswith("node:")
            and not k.startswith("accelerator_type")
        }
    )
    return ", ".join(f"{k} {v:g}" for k, v in shown.items())


def check_feasible(
    demand: dict[str, float], nodes: list[dict[str, float]], cluster: dict[str, float], asked: str
) -> None:
    """Refuse (``ValueError``, one line) a per-task ``demand`` that no node of the cluster has,
    before anything runs (Ray would keep such a task pending for ever). ``nodes``: each alive
    node's resources; ``cluster``: the totals, for the message; ``asked``: what made the demand."""
    fits = any(all(node.get(k, 0.0) >= v for k, v in demand.items() if v > 0) for node in nodes)
    if not fits:
        largest = max(nodes, key=lambda n: (n.get("GPU", 0.0), n.get("CPU", 0.0)), default={})
        where = (
            f"{len(nodes)} nodes, {_describe(cluster)} in all, the largest {_describe(largest)}"
            if len(nodes) > 1
            else f"{len(nodes)} node, {_describe(cluster)}"
        )
        raise ValueError(
            f"{asked}: each avatar asks Ray for {_describe(demand)}, which no node of the cluster has "
            f"(it has {where}); ask for less (--gpus-per-avatar 0 runs on CPUs) or add nodes"
        )


class _RayEngine:
    """One Ray task per avatar; ``with`` starts (or joins) Ray and checks the request."""

    def __init__(self, settings: BatchSettings) -> None:
        self.settings = settings
        self.started_here = False
        self.demand: dict[str, float] = {}

    def __enter__(self) -> _RayEngine:
        try:
            import ray
        except ImportError:
            raise ValueError(
                '--engine ray needs Ray: pip install -e ".[ray]" (or pip install ray)'
            ) from None
        s = self.settings
        self.started_here = not ray.is_initialized()
        if self.started_here:
            # Ray's own INFO lines ("Started a local Ray instance") stay off the batch's stderr
            if s.address:
                ray.init(address=s.address, log_to_driver=False, logging_level=logging.WARNING)
            else:
                ray.init(
                    include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING
                )
        try:
            cluster = ray.cluster_resources()
            gpus = (
                s.gpus_per_avatar
                if s.gpus_per_avatar is not None
                else gpus_per_avatar(s.device, cluster.get("GPU", 0.0))
            )
            self.demand = {"CPU": s.cpus_per_avatar, "GPU": gpus}
            asked = (
                f"--gpus-per-avatar {gpus:g}"
                if s.gpus_per_avatar is not None
                else f"--device {s.device or 'auto'} ({gpus:g} GPU per avatar)"
            )
            nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
            check_feasible(self.demand, nodes, cluster, asked)
        except BaseException:
            self._shutdown()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        if self.started_here:
            import ray

            ray.shutdown()
            self.started_here = False

    def run(self, manifest, jobs, todo, progress, stop: _StopOnSignal) -> None:
        import ray

        s = self.settings
        task = ray.remote(num_gpus=self.demand["GPU"], num_cpus=self.demand["CPU"], max_retries=0)(
            _ray_avatar
        )
        board = _board(ray)
        attempt = {i: 0 for i in todo}
        refs: dict = {}

        def submit(i: int) -> None:
            attempt[i] += 1
            refs[task.remote(jobs[i], board, i, attempt[i])] = i

        for i in todo:
            submit(i)
        waiting = _Waiting(s.report_pending_after)
        stopping = False
        while refs:
            for i, n, device in _drain(ray, board):
                entry = manifest.entries[i]
                if n == attempt[i] and entry.status == "pending":
                    _start(manifest, i, n, device)
                    waiting.moved()
            for i, n, event in _drain(ray, board, "drain_progress"):
                if n == attempt[i] and manifest.entries[i].status == "running":
                    progress.iteration(i, event)
            if stop.requested and not stopping:
                stopping = True
                board.stop.remote()
                running = sum(manifest.entries[i].status == "running" for i in refs.values())
                progress.note(
                    f"stopping: {running} running avatars are writing their checkpoints (a second signal "
                    "stops at once)",
                    {"event": STOPPING, "running": running},
                )
                for ref, i in refs.items():
                    if manifest.entries[i].status != "running":
                        ray.cancel(ref)  # still waiting for resources: never starts
            ready, _ = ray.wait(list(refs), num_returns=len(refs), timeout=0.5)
            for ref in ready:
                i = refs.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.TaskCancelledError:
                    result = AvatarResult("unstarted", 0.0, "ray")
                except ray.exceptions.RayError as exc:  # the worker or its node died
                    result = AvatarResult(
                        "died", 0.0, "ray", None, f"the Ray task died: {str(exc).splitlines()[0]}"
                    )
                entry = manifest.entries[i]
                if result.status != "unstarted":
                    entry.attempts = attempt[i]  # also when its start report did not arrive
                waiting.moved()
                if _record(manifest, i, result, s.max_retries, stopping):
                    submit(i)
                elif not stopping:
                    progress.finished(i)
            pending = [i for i in refs.values() if manifest.entries[i].status == "pending"]
            if not stopping and waiting.due(len(pending), len(refs) - len(pending)):
                free = ray.available_resources()
                progress.note(
                    f"{len(pending)} avatars have waited {waiting.after:g} s for Ray resources, each asking "
                    f"for {_describe(self.demand)}, and none is running; the cluster has free "
                    f"{_describe(free)} of {_describe(ray.cluster_resources())} (`ray status` shows what "
                    "holds them)",
                    {
                        "event": PENDING,
                        "waiting": len(pending),
                        "seconds": waiting.after,
                        "demand": self.demand,
                        "available": free,
                    },
                )


class _Waiting:
    """When to report avatars that wait for resources: once ``after`` seconds passed with some
    waiting and none running since the last start or finish (or the last report)."""

    def __init__(self, after: float) -> None:
        self.after = after
        self.since = time.monotonic()

    def moved(self) -> None:
        self.since = time.monotonic()

    def due(self, waiting: int, running: int) -> bool:
        if waiting == 0 or running > 0:
            self.since = time.monotonic()
            return False
        if time.monotonic() - self.since < self.after:
            return False
        self.since = time.monotonic()
        return True


class _Board:
    """A Ray actor on the driver's node: tasks report their start to it (so that the manifest
    says ``running`` only once an avatar really runs) and read from it whether to stop."""

    def __init__(self) -> None:
        self.started: list = []
        self.latest: dict = {}  # task -> (attempt, its optimiser's latest progress event)
        self.stopping = False

    def start(self, i: int, attempt: int, device: str) -> bool:
        """Task ``i`` (its ``attempt``) begins on ``device``; False: the batch is stopping, do not."""
        if self.stopping:
            return False
        self.started.append((i, attempt, device))
        return True

    def drain(self) -> list:
        out, self.started = self.started, []
        return out

    def progress(self, i: int, attempt: int, event: dict) -> None:
        """Task ``i``'s optimiser reported ``event`` (a ``progress`` event); the latest is kept."""
        self.latest[i] = (attempt, event)

    def drain_progress(self) -> list:
        out = [(i, attempt, event) for i, (attempt, event) in self.latest.items()]
        self.latest = {}
        return out

    def stop(self) -> None:
        self.stopping = True

    def is_stopping(self) -> bool:
        return self.stopping


def _board(ray):
    """The :class:`_Board` actor, pinned to the driver's node (it lives as long as the driver)."""
    options = {"num_cpus": 0, "max_restarts": 0}
    try:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(
            ray.get_runtime_context().get_node_id(), soft=False
        )
    except (ImportError, AttributeError, RuntimeError):
        pass
    return ray.remote(**options)(_Board).remote()


def _drain(ray, board, method: str = "drain") -> list:
    try:
        return ray.get(getattr(board, method).remote(), timeout=30)
    except ray.exceptions.RayError:
        return []


def _ray_avatar(job: AvatarJob, board, i: int, attempt: int) -> AvatarResult:
    """Inside a Ray task: report the start to ``board``, then the avatar on the GPUs Ray gave
    this task, stopped at its checkpoint when the board says the batch is stopping."""
    import os

    import ray

    gpus = ray.get_gpu_ids()
    node = ray.get_runtime_context().get_node_id()
    where = (
        f"ray node {node[:12]}, gpus {','.join(str(g) for g in gpus) or 'none'}, pid {os.getpid()}"
    )
    if not ray.get(board.start.remote(i, attempt, f"{socket.gethostname()}: ({where})")):
        return AvatarResult("unstarted", 0.0, "ray")
    env = dict(job.env or {})
    if gpus:
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(g) for g in gpus)
    checked = {"at": 0.0, "stop": False}

    def should_stop() -> bool:  # the board at most once a second
        if not checked["stop"] and time.monotonic() - checked["at"] >= 1.0:
            checked["at"] = time.monotonic()
            try:
                checked["stop"] = ray.get(board.is_stopping.remote(), timeout=10)
            except (
                ray.exceptions.RayError
            ):  # the driver is gone: the worker goes too (and the child with it)
                pass
        return checked["stop"]

    sent = {"at": 0.0}

    def report(event: dict) -> None:  # the optimiser's progress to the board, at most once a second
        if event.get("event") == PROGRESS and time.monotonic() - sent["at"] >= PROGRESS_EVERY_S:
            sent["at"] = time.monotonic()
            board.progress.remote(i, attempt, event)

    result = run_avatar(dataclasses.replace(job, env=env), on_event=report, should_stop=should_stop)
    result.device = f"{result.device} ({where})"
    return result


#: the least time between two reports of one avatar's progress (Ray's board, JSON events)
PROGRESS_EVERY_S = 1.0


class _Progress:
    """A bar over avatars on stderr (or JSON events), with an ETA from the avatars done so far,
    and each running avatar's iteration and ETA (from its optimiser's progress events)."""

    def __init__(
        self, manifest: Manifest, total: int, report: Callable[[dict], None] | None
    ) -> None:
        self.manifest, self.total, self.report = manifest, total, report
        self.start = time.perf_counter()
        self.count = 0
        self.running: dict[int, dict] = {}  # row -> its optimiser's latest progress event
        self.reported: dict[int, float] = {}  # row -> when its progress was last reported (JSON)
        self.bar = None
        if report is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="diffhead batch", unit="avatar", file=sys.stderr)

    def note(self, message: str, event: dict) -> None:
        """Something the user should know now: a line under the bar, or ``event`` with ``message``."""
        if self.bar is not None:
            self.bar.write(f"diffhead batch: {message}", file=sys.stderr)
        else:
            self.report({**event, "message": message})

    def iteration(self, i: int, event: dict) -> None:
        """Row ``i``'s optimiser reported ``event``: its iteration and ETA on the bar, or an
        ``avatar_progress`` event (at most one a second per avatar)."""
        if event.get("event") == STAGE and self.bar is not None:  # its set-up, said on the bar
            self.running[i] = {"stage": event.get("message", "")}
            self._show()
            return
        if event.get("event") != PROGRESS:
            return
        self.running[i] = event
        if self.bar is not None:
            self._show()
            return
        now = time.monotonic()
        if now - self.reported.get(i, -PROGRESS_EVERY_S) < PROGRESS_EVERY_S and event.get(
            "iteration"
        ) != event.get("total"):
            return
        self.reported[i] = now
        entry = self.manifest.entries[i]
        self.report(
            {
                "event": AVATAR_PROGRESS,
                "prompt": entry.prompt,
                "seed": entry.seed,
                "folder": entry.folder,
                "iteration": event.get("iteration"),
                "total": event.get("total"),
                "eta_s": event.get("eta_s"),
                "device": event.get("device"),
            }
        )

    def _show(self) -> None:
        """The bar's postfix: done and failed, and each running avatar's iteration and ETA."""
        counts = {s: sum(e.status == s for e in self.manifest.entries) for s in ("done", "failed")}
        parts = [f"{counts['done']} done, {counts['failed']} failed"]
        for i, event in list(self.running.items())[:3]:
            if "stage" in event:
                parts.append(f"'{self.manifest.entries[i].prompt[:24]}' {event['stage'][:60]}")
                continue
            parts.append(
                f"'{self.manifest.entries[i].prompt[:24]}' {event.get('iteration')}/{event.get('total')} it, "
                f"ETA {duration_text(event.get('eta_s'))}"
            )
        self.bar.set_postfix_str("; ".join(parts), refresh=True)

    def finished(self, i: int) -> None:
        self.count += 1
        self.running.pop(i, None)
        entry = self.manifest.entries[i]
        elapsed = time.perf_counter() - self.start
        eta = elapsed / self.count * (self.total - self.count)
        counts = {s: sum(e.status == s for e in self.manifest.entries) for s in ("done", "failed")}
        if self.bar is not None:
            self.bar.update(1)
            self._show()
            if entry.status == "failed":
                self.bar.write(
                    f"diffhead batch: '{entry.prompt}' (seed {entry.seed}) failed: {entry.error}"
                )
        else:
            self.report(
                {
                    "event": AVATAR,
                    "prompt": entry.prompt,
                    "seed": entry.seed,
                    "folder": entry.folder,
                    "status": entry.status,
                    "attempts": entry.attempts,
                    "seconds": round(entry.seconds, 2),
                    "error": entry.error,
                }
            )
            self.report(
                {
                    "event": BATCH,
                    "finished": self.count,
                    "total": self.total,
                    **counts,
                    "eta_s": round(eta, 1),
                }
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
