"""Per-stage accounting of the training loop, for ``diffhead bench``: wall time, and (on
request) host-device synchronisation points and floating-point work.

Off (the default) it costs nothing and never synchronises: the loop runs without waiting
for the GPU. With ``enabled`` it synchronises CUDA at each stage boundary, so each stage's
time is its own (the loop is then a little slower than unprofiled; the benchmark reports
both). :meth:`StageTimer.audit` runs a block under a :class:`~optimizer.profiling.host_sync.HostSyncAudit`
torch's ``FlopCounterMode`` and an operator counter, attributing all three to the stages:
sync points, floating-point work, and operators dispatched (on a GPU, about one kernel
launch each: what the host spends launching is about their number times a few
microseconds). The ``draw`` stage (the loop's host-side random draws) is host work by
design and is not audited for syncs.
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Iterator

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from .host_sync import HostSyncAudit

__all__ = ["StageTimer", "HOST_STAGES"]

#: stages that are host work by design (random draws from the run's CPU generator)
HOST_STAGES = frozenset({"draw"})


class _OperatorCounter(TorchDispatchMode):
    """Counts the ATen operators dispatched that would launch work on a GPU (views,
    allocations and metadata queries launch none)."""

    _NO_KERNEL = (
        "aten::empty",
        "aten::sym_",
        "aten::is_",
        "aten::_local_scalar_dense",
        "aten::lift_fresh",
        "aten::detach",
        "aten::alias",
    )

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if not (func.is_view or func.name().startswith(self._NO_KERNEL)):
            self.count += 1
        return func(*args, **(kwargs or {}))


class StageTimer:
    def __init__(self, device: torch.device | str = "cpu", enabled: bool = False) -> None:
        self.device = torch.device(device)
        self.enabled = enabled
        self.seconds: dict[str, list[float]] = defaultdict(list)
        self.syncs: HostSyncAudit | None = None  # the last audit's record
        self._audit: HostSyncAudit | None = None
        self.gflop: dict[str, float] = defaultdict(float)
        self.ops: dict[str, int] = defaultdict(int)
        self._flops = None
        self._ops: _OperatorCounter | None = None

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        audit, flops, ops = self._audit, self._flops, self._ops
        if not self.enabled and audit is None:
            yield
            return
        if audit is not None:
            outer = (audit.stage, audit.enabled)
            audit.stage, audit.enabled = name, name not in HOST_STAGES
        flops_before = flops.get_total_flops() if flops is not None else 0
        ops_before = ops.count if ops is not None else 0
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
            if ops is not None:
                self.ops[name] += ops.count - ops_before

    @contextlib.contextmanager
    def audit(self) -> Iterator[HostSyncAudit]:
        """Record sync points, FLOPs and operators per stage for the enclosed block (outside
        any stage: stage ``""``), with compiled parts run eagerly (their eager operator counts:
        compiled, they launch fewer kernels)."""
        from torch.utils.flop_counter import FlopCounterMode

        self.syncs = self._audit = HostSyncAudit(self.device)
        self._flops = FlopCounterMode(display=False)
        self._ops = _OperatorCounter()
        self.gflop.clear()
        self.ops.clear()
        try:
            # compiled parts run eagerly while audited: dispatch modes cannot see into a compiled
            # graph, and tracing under them would spoil the compiled cache for the real run
            with torch.compiler.set_stance("force_eager"), self._flops, self._ops, self._audit:
                yield self._audit
        finally:
            self._audit = self._flops = self._ops = None

    def reset(self) -> None:
        self.seconds.clear()
