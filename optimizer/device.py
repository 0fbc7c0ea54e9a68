"""Where tensors live: the compute device and dtype a run asks for, and copies to it that do
not make the host wait (``optimizer/profiling/host_sync.py`` audits that none do)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["resolve_device", "resolve_dtype", "same_device", "upload"]


def resolve_device(name: str) -> torch.device:
    """``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``; ``ValueError`` for CUDA
    without a CUDA device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "--device cuda: no CUDA device is available (torch.cuda.is_available() is False)"
        )
    return torch.device(name)


def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """A dtype name (``float32``, ``float16``, ``bfloat16``), or ``auto``: float16 on CUDA (the
    guidance's measured choice, docs/method.md), float32 elsewhere."""
    if name != "auto":
        return getattr(torch, name)
    return torch.float16 if device.type == "cuda" else torch.float32


def same_device(a: torch.device, b: torch.device) -> bool:
    """Whether a tensor on ``a`` is already on ``b`` (a device named without an index, such as
    ``"cuda"``, stands for any of its kind)."""
    return a.type == b.type and (a.index is None or b.index is None or a.index == b.index)


def upload(tensor: Tensor, device: torch.device | str) -> Tensor:
    """A host tensor on ``device`` without waiting: pinned, then copied asynchronously on CUDA
    (the caching host allocator keeps the pinned buffer until the copy has run). A tensor
    already there is returned as is; any other copy (towards the host, which must wait) is an
    ordinary ``to``."""
    device = torch.device(device)
    if same_device(tensor.device, device):
        return tensor
    if tensor.device.type == "cpu" and device.type != "cpu":
        return (
            tensor.pin_memory().to(device, non_blocking=True)
            if device.type == "cuda"
            else tensor.to(device)
        )
    return tensor.to(device)
