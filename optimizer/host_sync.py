"""Which calls in a block of device work would make the host wait for the GPU.

A CUDA kernel launch returns at once; the host only waits when it needs a value or a shape
that the GPU has not produced yet, or when it copies pageable host memory to the device
(PyTorch then synchronises the stream). Each wait empties the launch queue: the GPU idles
while the host catches up. The training loop is meant to have none between its log points.

:class:`HostSyncAudit` is a ``TorchFunctionMode`` that records such calls by kind, with the
source line that made them, and works on any device (so the CPU tests check the loop):

- ``read``: a value brought to the host: ``item``, ``float()``, ``int()``, ``bool()``,
  ``tolist``, ``numpy``, ``cpu``;
- ``shape``: an output whose size depends on the data: ``nonzero``, boolean-mask indexing,
  ``masked_select``, ``unique``, ``repeat_interleave`` of tensor counts without
  ``output_size``, one-argument ``where``;
- ``upload``: host data copied to the compute device without ``non_blocking=True``
  (``torch.tensor(..., device=)``, ``as_tensor``, ``new_tensor``, ``.to(device)``).

On a CPU machine host and device are the same memory; the audit then treats every tensor
as a device tensor and a ``device=`` argument naming the compute device as an upload, which
is what the same code does on a GPU. Host-side work (random draws from the run's CPU
generator) is kept out of audited blocks by the caller: the training loop does it in its
``draw`` stage, which :class:`~optimizer.timing.StageTimer` leaves out of the audit.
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

__all__ = ["HostSyncAudit", "upload"]

_READS = {Tensor.item, Tensor.__float__, Tensor.__int__, Tensor.__bool__, Tensor.__index__, Tensor.tolist,
          Tensor.numpy, Tensor.cpu}
_SHAPES = {torch.nonzero, Tensor.nonzero, torch.argwhere, Tensor.argwhere, torch.masked_select,
           Tensor.masked_select, torch.unique, Tensor.unique, torch.unique_consecutive, Tensor.unique_consecutive}
_INDEXING = {Tensor.__getitem__, Tensor.__setitem__, Tensor.index_put, Tensor.index_put_, torch.index_put}
_TRANSFERS = {Tensor.to, Tensor.cuda, Tensor.copy_}
_FACTORIES = {torch.tensor, torch.as_tensor, Tensor.new_tensor}
_HERE = os.path.dirname(os.path.abspath(__file__))


def upload(tensor: Tensor, device: torch.device) -> Tensor:
    """A host tensor on ``device`` without waiting: pinned, then copied asynchronously on CUDA
    (the caching host allocator keeps the pinned buffer until the copy has run)."""
    if device.type == "cuda" and tensor.device.type == "cpu":
        tensor = tensor.pin_memory()
    return tensor.to(device, non_blocking=True)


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
            return "shape" if isinstance(repeats, Tensor) and kwargs.get("output_size") is None else None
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
            return "upload" if device is not None and torch.device(device).type == self.device.type else None
        if func in _TRANSFERS:
            if func is Tensor.copy_:
                src = args[1] if len(args) > 1 else kwargs.get("src")
                moves = isinstance(src, Tensor) and src.device != first.device and self._on_device(first)
            else:
                target = torch.device("cuda") if func is Tensor.cuda else _target_device(args, kwargs)
                moves = target is not None and target.type == self.device.type and (
                    first.device != target or self.device.type == "cpu")
            non_blocking = kwargs.get("non_blocking", False) or (func is Tensor.copy_ and len(args) > 2 and args[2])
            return "upload" if moves and not non_blocking else None
        return None

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if self.enabled:
            kind = self._kind(func, args, kwargs)
            if kind is not None:
                self.events[(self.stage, kind, _caller())] += 1
        return func(*args, **kwargs)

    def count(self, stage: str | None = None, kind: str | None = None) -> int:
        return sum(n for (s, k, _), n in self.events.items()
                   if (stage is None or s == stage) and (kind is None or k == kind))

    def by_stage(self) -> dict[str, dict[str, int]]:
        """``{stage: {kind: calls}}``."""
        out: dict[str, dict[str, int]] = collections.defaultdict(lambda: collections.defaultdict(int))
        for (stage, kind, _), n in self.events.items():
            out[stage][kind] += n
        return {s: dict(k) for s, k in out.items()}

    def where(self) -> list[tuple[str, str, str, int]]:
        """``(stage, kind, file:line, calls)``, most frequent first."""
        return sorted(((s, k, w, n) for (s, k, w), n in self.events.items()), key=lambda e: -e[3])
