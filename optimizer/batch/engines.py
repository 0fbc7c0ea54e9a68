"""Running a batch: the rows to do, an engine that runs them, retries, the manifest, progress.

Both engines run each avatar with :func:`~optimizer.batch.avatar.run_avatar` and apply one rule
(:func:`_record`): ``done`` is done; ``failed`` (bad input, a failed optimisation: it would fail
again) is recorded and not retried; ``died`` (the optimiser or its worker killed: SIGKILL, OOM, a
lost node) is retried from the avatar's own checkpoint, at most ``max_retries`` times, then
``failed``. A failure never stops the other rows.

- ``local`` (the default, no Ray): one avatar after another as child processes of this one.
- ``ray``: one Ray task per avatar (``num_gpus`` = ``gpus_per_avatar``, 0 on CPU-only clusters),
  against ``ray.init(address=...)`` or a local Ray; Ray itself retries nothing (``max_retries=0``):
  the retries are ours, so that each one resumes from the checkpoint and is counted.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Callable

from diffhead_formats.protocol import AVATAR, BATCH

from .avatar import AvatarJob, AvatarResult, is_done, run_avatar
from .manifest import Manifest
from .rows import BatchRow, row_folder_names, set_arguments

__all__ = ["BatchSettings", "run_batch"]


@dataclasses.dataclass
class BatchSettings:
    out: str
    args: tuple[str, ...] = ()  # generate options shared by every row (--preset, --flame, --set, ...)
    engine: str = "local"
    address: str | None = None  # ray: "auto", "ray://HOST:PORT"; None = a local Ray
    gpus_per_avatar: float = 1.0
    cpus_per_avatar: float = 1.0
    max_retries: int = 2
    python: str = sys.executable
    env: dict[str, str] | None = None  # added to each optimiser's environment


def run_batch(rows: list[BatchRow], settings: BatchSettings, report: Callable[[dict], None] | None = None,
              check: Callable[[BatchRow], None] | None = None) -> Manifest:
    """Run every row not done yet; returns the manifest (also ``OUT/manifest.json``).
    ``check(row)`` raising ``ValueError`` fails that row with its message before anything runs
    (the CLI checks each row's settings as its optimiser will read them)."""
    if settings.engine not in ("local", "ray"):
        raise ValueError(f"--engine {settings.engine!r}: choose local or ray")
    if settings.max_retries < 0:
        raise ValueError(f"--max-retries {settings.max_retries}: must be 0 or more")
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    folders = row_folder_names(rows)
    manifest = Manifest.for_rows(out / "manifest.json", rows, folders,
                                 {"engine": settings.engine, "args": list(settings.args)})
    jobs = [AvatarJob(e.prompt, e.seed, str(out / e.folder), settings.args + set_arguments(e.settings), settings.python,
                      settings.env) for e in manifest.entries]
    todo = []
    for i, entry in enumerate(manifest.entries):
        if entry.status == "done" and is_done(jobs[i].out, entry.prompt, entry.seed):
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
    (_run_ray if settings.engine == "ray" else _run_local)(manifest, jobs, todo, settings, progress)
    progress.close()
    return manifest


def _record(manifest: Manifest, i: int, result: AvatarResult, max_retries: int) -> bool:
    """Apply one attempt's result to row ``i``; True when the row should run again."""
    entry = manifest.entries[i]
    entry.seconds += result.seconds
    entry.device = result.device
    retry = result.status == "died" and entry.attempts <= max_retries
    if result.status == "done":
        entry.status, entry.bundle, entry.error = "done", result.bundle, None
    else:
        entry.status = "pending" if retry else "failed"
        entry.error = result.error
    manifest.write()
    return retry


def _start(manifest: Manifest, i: int) -> None:
    entry = manifest.entries[i]
    entry.status = "running"
    entry.attempts += 1
    manifest.write()


def _run_local(manifest, jobs, todo, settings, progress) -> None:
    for i in todo:
        while True:
            _start(manifest, i)
            result = run_avatar(jobs[i])
            if not _record(manifest, i, result, settings.max_retries):
                break
        progress.finished(i)


def _run_ray(manifest, jobs, todo, settings, progress) -> None:
    try:
        import ray
    except ImportError:
        raise ValueError("--engine ray needs Ray: pip install -e \".[ray]\" (or pip install ray)") from None
    started_here = not ray.is_initialized()
    if started_here:
        if settings.address:
            ray.init(address=settings.address, log_to_driver=False)
        else:
            ray.init(include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_gpus=settings.gpus_per_avatar, num_cpus=settings.cpus_per_avatar, max_retries=0)(
            _ray_avatar)
        pending = {}
        for i in todo:
            _start(manifest, i)
            pending[task.remote(jobs[i])] = i
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in ready:
                i = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker or its node died
                    result = AvatarResult("died", 0.0, "ray", None, f"the Ray task died: {str(exc).splitlines()[0]}")
                if _record(manifest, i, result, settings.max_retries):
                    _start(manifest, i)
                    pending[task.remote(jobs[i])] = i
                else:
                    progress.finished(i)
    finally:
        if started_here:
            ray.shutdown()


def _ray_avatar(job: AvatarJob) -> AvatarResult:
    """Inside a Ray task: the avatar on the GPUs Ray gave this task."""
    import os

    import ray

    gpus = ray.get_gpu_ids()
    env = dict(job.env or {})
    if gpus:
        env["CUDA_VISIBLE_DEVICES"] = ",".join(str(g) for g in gpus)
    result = run_avatar(dataclasses.replace(job, env=env))
    result.device = f"{result.device} (gpus {','.join(str(g) for g in gpus) or 'none'}, pid {os.getpid()})"
    return result


class _Progress:
    """A bar over avatars on stderr (or JSON events), with an ETA from the avatars done so far."""

    def __init__(self, manifest: Manifest, total: int, report: Callable[[dict], None] | None) -> None:
        self.manifest, self.total, self.report = manifest, total, report
        self.start = time.perf_counter()
        self.count = 0
        self.bar = None
        if report is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="diffhead batch", unit="avatar", file=sys.stderr)

    def finished(self, i: int) -> None:
        self.count += 1
        entry = self.manifest.entries[i]
        elapsed = time.perf_counter() - self.start
        eta = elapsed / self.count * (self.total - self.count)
        counts = {s: sum(e.status == s for e in self.manifest.entries) for s in ("done", "failed")}
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix_str(f"{counts['done']} done, {counts['failed']} failed", refresh=True)
            if entry.status == "failed":
                self.bar.write(f"diffhead batch: '{entry.prompt}' (seed {entry.seed}) failed: {entry.error}")
        else:
            self.report({"event": AVATAR, "prompt": entry.prompt, "seed": entry.seed, "folder": entry.folder,
                         "status": entry.status, "attempts": entry.attempts, "seconds": round(entry.seconds, 2),
                         "error": entry.error})
            self.report({"event": BATCH, "finished": self.count, "total": self.total, **counts,
                         "eta_s": round(eta, 1)})

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
