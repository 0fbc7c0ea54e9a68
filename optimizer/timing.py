"""Per-stage accounting of the training loop, for ``diffhead bench``: wall time, and (on
request) host-device synchronisation points and floating-point work.

Off (the default) it costs nothing and never synchronises: the loop runs without waiting
for the GPU. With ``enabled`` it synchronises CUDA at each stage boundary, so each stage's
time is its own (the loop is then a little slower than unprofiled; the benchmark reports
both). :meth:`StageTimer.audit` runs a block under a :class:`~optimizer.host_sync.HostSyncAudit`
and torch's ``FlopCounterMode``, attributing both to the stages; the ``draw`` stage (the
loop's host-side random draws) is host work by design and is not audited for syncs.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from typing import Iterator

import torch

from .host_sync import HostSyncAudit

__all__ = ["StageTimer", "HOST_STAGES"]

#: stages that are host work by design (random draws from the run's CPU generator)
HOST_STAGES = frozenset({"draw"})


class StageTimer:
    def __init__(self, device: torch.device | str = "cpu", enabled: bool = False) -> None:
        self.device = torch.device(device)
        self.enabled = enabled
        self.seconds: dict[str, list[float]] = defaultdict(list)
        self.syncs: HostSyncAudit | None = None  # the last audit's record
        self._audit: HostSyncAudit | None = None
        self.gflop: dict[str, float] = defaultdict(float)
        self._flops = None

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        audit, flops = self._audit, self._flops
        if not self.enabled and audit is None:
            yield
            return
        if audit is not None:
            outer = (audit.stage, audit.enabled)
            audit.stage, audit.enabled = name, name not in HOST_STAGES
        flops_before = flops.get_total_flops() if flops is not None else 0
        if self.enabled:
            self._sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            if self.enabled:
                self._sync()
                self.seconds[name].append(time.perf_counter() - start)
            if audit is not None:
                audit.stage, audit.enabled = outer
            if flops is not None:
                self.gflop[name] += (flops.get_total_flops() - flops_before) / 1e9

    @contextlib.contextmanager
    def audit(self) -> Iterator[HostSyncAudit]:
        """Record sync points and FLOPs per stage for the enclosed block (outside any stage:
        stage ``""``)."""
        from torch.utils.flop_counter import FlopCounterMode

        self.syncs = self._audit = HostSyncAudit(self.device)
        self._flops = FlopCounterMode(display=False)
        self.gflop.clear()
        try:
            with self._flops, self._audit:
                yield self._audit
        finally:
            self._audit = self._flops = None

    def reset(self) -> None:
        self.seconds.clear()
