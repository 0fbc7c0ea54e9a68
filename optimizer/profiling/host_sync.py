"""Which calls in a block of device work would make the host wait for the GPU.

A CUDA kernel launch returns at once; the host only waits when it needs a value or a shape
that the GPU has not produced yet, or when it copies pageable host memory to the device
(PyTorch then synchronises the stream). Each wait empties the launch queue: the GPU idles
while the host catches up. The training loop is meant to have none between its log points.

:class:`HostSyncAudit` is a ``TorchFunctionMode`` that records such calls by kind, with the
source line that made them, and works on any device (so the CPU tests check the loop):

- ``read``: a value brought to the host: ``item``, ``float()``, ``int()``, ``bool()``,
  ``tolist``, ``numpy``, ``cpu``, printing or formatting a tensor, ``in``, ``equal``, ``allclose``;
- ``shape``: an output whose size depends on the data: ``nonzero``, boolean-mask indexing,
  ``masked_select``, ``unique``, ``repeat_interleave`` of tensor counts without
  ``output_size``, one-argument ``where``;
- ``upload``: host data copied to the compute device without ``non_blocking=True``
  (``torch.tensor(..., device=)``, ``as_tensor``, ``new_tensor``, ``.to(device)``).

On a CPU machine host and device are the same memory; the audit then treats every tensor
as a device tensor and a ``device=`` argument naming the compute device as an upload, which
is what the same code does on a GPU. Host-side work (random draws from the run's CPU
generator) is kept out of audited blocks by the caller: the training loop does it in its
``draw`` stage, which :class:`~optimizer.profiling.timing.StageTimer` leaves out of the audit.
A second layer, a ``TorchDispatchMode``, sees the ATen operators underneath, including the
ones autograd runs in ``backward`` and the ones nested inside a Python-level call (a
``repr``, an ``np.asarray``): ``_local_scalar_dense``, ``equal``, ``nonzero``,
``masked_select``, the ``unique`` family, ``bincount``, ``_coalesce``, boolean or host-tensor
indices, ``repeat_interleave`` without ``output_size``, and copies between host and device.
It records them with the kind above and the operator's name; a call the function layer has
already recorded is not counted again.

On CUDA, ``torch.cuda.set_sync_debug_mode`` is the ground truth; the benchmark records it too.
"""

from __future__ import annotations

import collections
import os
import sys
from typing import Any

import torch
from torch import Tensor
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

from ..device import same_device

__all__ = ["HostSyncAudit"]

_READS = {
    Tensor.item,
    Tensor.__float__,
    Tensor.__int__,
    Tensor.__bool__,
    Tensor.__index__,
    Tensor.tolist,
    Tensor.numpy,
    Tensor.cpu,
    Tensor.__array__,
    Tensor.__repr__,
    Tensor.__format__,
    Tensor.__contains__,
    torch.equal,
    torch.allclose,
    Tensor.equal,
    Tensor.allclose,
}
_SHAPES = {
    torch.nonzero,
    Tensor.nonzero,
    torch.argwhere,
    Tensor.argwhere,
    torch.masked_select,
    Tensor.masked_select,
    torch.unique,
    Tensor.unique,
    torch.unique_consecutive,
    Tensor.unique_consecutive,
}
_INDEXING = {
    Tensor.__getitem__,
    Tensor.__setitem__,
    Tensor.index_put,
    Tensor.index_put_,
    torch.index_put,
}
_TRANSFERS = {Tensor.to, Tensor.cuda, Tensor.copy_}
_FACTORIES = {torch.tensor, torch.as_tensor, Tensor.new_tensor}
_HERE = os.path.dirname(os.path.abspath(__file__))


def _has_bool_index(index: Any) -> bool:
    items = index if isinstance(index, (tuple, list)) else (index,)
    return any(isinstance(i, Tensor) and i.dtype == torch.bool and i.dim() > 0 for i in items)


def _target_device(args: tuple, kwargs: dict) -> torch.device | None:
    if "device" in kwargs and kwargs["device"] is not None:
        return torch.device(kwargs["device"])
    for a in args[1:]:
        if isinstance(a, (str, torch.device)):
            return torch.device(a)
        if isinstance(a, Tensor):
            return a.device
    return None


def _caller() -> str:
    """``file:line`` of the innermost frame of this project's code outside this module."""
    frame = sys._getframe(2)
    first = None
    while frame is not None:
        path = os.path.abspath(frame.f_code.co_filename)
        if path != os.path.abspath(__file__):
            first = first or f"{os.path.basename(path)}:{frame.f_lineno}"
            if path.startswith(_HERE):
                return f"{os.path.relpath(path, os.path.dirname(_HERE))}:{frame.f_lineno}"
        frame = frame.f_back
    return first or "?"


_ATEN_READS = ("aten::_local_scalar_dense", "aten::equal", "aten::is_nonzero")
_ATEN_SHAPES = (
    "aten::nonzero",
    "aten::masked_select",
    "aten::_unique",
    "aten::unique",
    "aten::bincount",
    "aten::_coalesce",
    "aten::argwhere",
)
_ATEN_INDEXING = (
    "aten::index.Tensor",
    "aten::index_put",
    "aten::_index_put_impl",
    "aten::index_put_",
)


class _OperatorAudit(TorchDispatchMode):
    """The dispatch layer of :class:`HostSyncAudit` (module docstring)."""

    def __init__(self, owner: HostSyncAudit) -> None:
        super().__init__()
        self.owner = owner

    def _kind(self, func, args: tuple, kwargs: dict) -> str | None:
        name = func.name()
        compute = self.owner.device.type
        if name.startswith(_ATEN_READS):
            return "read"
        if name.startswith(_ATEN_SHAPES):
            return "shape"
        if name == "aten::repeat_interleave.Tensor" and kwargs.get("output_size") is None:
            return "shape"
        if name.startswith(_ATEN_INDEXING):
            indices = args[1] if len(args) > 1 else kwargs.get("indices", ())
            tensors = [i for i in (indices or ()) if isinstance(i, Tensor)]
            if any(i.dtype == torch.bool for i in tensors):
                return "shape"
            if compute != "cpu" and any(i.device.type == "cpu" and i.dim() > 0 for i in tensors):
                return "upload"  # host indices for a device tensor: copied there first
            return None
        if compute != "cpu" and name in ("aten::_to_copy", "aten::copy_"):
            if name == "aten::copy_":
                dst, src = args[0], args[1]
                source, target, non_blocking = (
                    src.device,
                    dst.device,
                    bool(args[2]) if len(args) > 2 else False,
                )
            else:
                source = args[0].device
                target = kwargs.get("device") or source
                non_blocking = kwargs.get("non_blocking", False)
            source, target = torch.device(source), torch.device(target)
            if source.type == "cpu" and target.type == compute and not non_blocking:
                return "upload"
            if source.type == compute and target.type == "cpu":
                return "read"
        return None

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        owner = self.owner
        if owner.enabled and not owner._recorded:
            kind = self._kind(func, args, kwargs)
            if kind is not None:
                owner.events[(owner.stage, kind, f"{_caller()} ({func.name()})")] += 1
        return func(*args, **kwargs)


class HostSyncAudit(TorchFunctionMode):
    """Record host-device synchronisation points (module docstring) while ``enabled``.

    ``events`` counts ``(stage, kind, where)``; ``stage`` is set by whoever drives the audit
    (the stage timer). Use as a context manager around the audited work.
    """

    def __init__(self, device: torch.device | str) -> None:
        super().__init__()
        self.device = torch.device(device)
        self.enabled = True
        self.stage = ""
        self.events: collections.Counter[tuple[str, str, str]] = collections.Counter()
        self._recorded = (
            0  # inside a call the function layer recorded: the operators are not counted again
        )
        self._operators = _OperatorAudit(self)

    def __enter__(self):
        self._operators.__enter__()
        return super().__enter__()

    def __exit__(self, *exc):
        try:
            return super().__exit__(*exc)
        finally:
            self._operators.__exit__(*exc)

    def _on_device(self, t: Tensor) -> bool:
        return t.device.type == self.device.type

    def _kind(self, func, args: tuple, kwargs: dict) -> str | None:
        first = args[0] if args else None
        if func in _READS:
            return "read" if isinstance(first, Tensor) and self._on_device(first) else None
        if func in _SHAPES:
            return "shape"
        if func is torch.where and len(args) + len(kwargs) == 1:
            return "shape"
        if func in (torch.repeat_interleave, Tensor.repeat_interleave):
            repeats = args[1] if len(args) > 1 else kwargs.get("repeats")
            return (
                "shape"
                if isinstance(repeats, Tensor) and kwargs.get("output_size") is None
                else None
            )
        if func in _INDEXING:
            index = args[1] if len(args) > 1 else kwargs.get("indices")
            return "shape" if _has_bool_index(index) else None
        if func in _FACTORIES:
            data = args[1] if func is Tensor.new_tensor else first
            if isinstance(data, Tensor) and data.device.type == self.device.type:
                return None  # already there: no copy
            device = kwargs.get("device")
            if func is Tensor.new_tensor and device is None:
                device = first.device
            return (
                "upload"
                if device is not None and torch.device(device).type == self.device.type
                else None
            )
        if func in _TRANSFERS:
            if func is Tensor.copy_:
                src = args[1] if len(args) > 1 else kwargs.get("src")
                moves = (
                    isinstance(src, Tensor)
                    and src.device != first.device
                    and self._on_device(first)
                )
            else:
                target = (
                    torch.device("cuda") if func is Tensor.cuda else _target_device(args, kwargs)
                )
                elsewhere = target is not None and not same_device(first.device, target)
                moves = (
                    target is not None
                    and target.type == self.device.type
                    and (elsewhere or self.device.type == "cpu")
                )
            non_blocking = kwargs.get("non_blocking", False) or (
                func is Tensor.copy_ and len(args) > 2 and args[2]
            )
            return "upload" if moves and not non_blocking else None
        return None

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        kind = self._kind(func, args, kwargs) if self.enabled else None
        if kind is None:
            return func(*args, **kwargs)
        self.events[(self.stage, kind, _caller())] += 1
        self._recorded += 1
        try:
            return func(*args, **kwargs)
        finally:
            self._recorded -= 1

    def count(self, stage: str | None = None, kind: str | None = None) -> int:
        return sum(
            n
            for (s, k, _), n in self.events.items()
            if (stage is None or s == stage) and (kind is None or k == kind)
        )

    def by_stage(self) -> dict[str, dict[str, int]]:
        """``{stage: {kind: calls}}``."""
        out: dict[str, dict[str, int]] = collections.defaultdict(
            lambda: collections.defaultdict(int)
        )
        for (stage, kind, _), n in self.events.items():
            out[stage][kind] += n
        return {s: dict(k) for s, k in out.items()}

    def where(self) -> list[tuple[str, str, str, int]]:
        """``(stage, kind, file:line, calls)``, most frequent first."""
        return sorted(((s, k, w, n) for (s, k, w), n in self.events.items()), key=lambda e: -e[3])
