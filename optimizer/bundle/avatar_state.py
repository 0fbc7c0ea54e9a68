"""An avatar's trainable state inside its bundle (``avatar_state.pt``): what ``diffhead edit``
continues from.

The rest of a bundle is numpy and JSON for every reader (Blender included); this one file is
the optimiser's own: the ``state_dict`` of the avatar's parameters and buffers (the offset
network ``G_theta``, beta, the per-vertex features ``C``, the latent texture ``T``), written with
``torch.save`` and read back with ``torch.load(weights_only=True)`` (tensors and containers
only, never code). Readers that do not edit ignore it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from diffhead_formats import layout

from ..torch_files import load_failure, load_plain

__all__ = [
    "STATE_FILE",
    "avatar_state",
    "write_avatar_state",
    "read_avatar_state",
    "load_avatar_state",
]

STATE_FILE = layout.STATE_FILE
STATE_FORMAT, STATE_VERSION = "diffhead-avatar-state", 1


def avatar_state(avatar: torch.nn.Module) -> dict[str, Any]:
    """The avatar's state as plain data on the host."""
    parameters = {k: v.detach().to("cpu").clone() for k, v in avatar.state_dict().items()}
    return {"format": STATE_FORMAT, "version": STATE_VERSION, "parameters": parameters}


def write_avatar_state(path: str | os.PathLike, state: dict[str, Any]) -> None:
    torch.save(state, Path(path))


def read_avatar_state(path: str | os.PathLike) -> dict[str, Any]:
    """Read and check ``avatar_state.pt``; ``ValueError`` naming the file for anything else."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(
            f"{path}: no avatar state: this bundle was written before diffhead kept it (or it was "
            "removed); `diffhead edit` needs it: generate the avatar again to edit it"
        )
    try:
        state = load_plain(path)
    except Exception as exc:  # a truncated or foreign file: the reader's own error, in one line
        raise ValueError(f"{path}: not a readable avatar state ({load_failure(exc)})") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise ValueError(
            f"{path}: not a diffhead avatar state (format {state.get('format') if isinstance(state, dict) else type(state).__name__!r})"
        )
    if not isinstance(state.get("version"), int) or state["version"] > STATE_VERSION:
        raise ValueError(
            f"{path}: avatar state version {state.get('version')!r}; this diffhead reads up to {STATE_VERSION}"
        )
    parameters = state.get("parameters")
    if not isinstance(parameters, dict) or not all(
        isinstance(v, torch.Tensor) for v in parameters.values()
    ):
        raise ValueError(f"{path}: 'parameters' must map names to tensors")
    return state


def load_avatar_state(
    avatar: torch.nn.Module, state: dict[str, Any], source: str | os.PathLike
) -> None:
    """Put ``state`` into ``avatar``: every name and shape must match (the same head model and
    template settings as the run that wrote it), else ``ValueError`` saying which."""
    own = avatar.state_dict()
    given = state["parameters"]
    missing, unexpected = sorted(set(own) - set(given)), sorted(set(given) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{source}: the avatar state does not fit this avatar (missing {missing[:3]}, "
            f"unexpected {unexpected[:3]})"
        )
    for name, value in own.items():
        if tuple(given[name].shape) != tuple(value.shape):
            raise ValueError(
                f"{source}: '{name}' has shape {tuple(given[name].shape)}, this avatar's is "
                f"{tuple(value.shape)}: edit with the head model and template settings the avatar "
                "was generated with"
            )
        if given[name].is_floating_point() and not torch.isfinite(given[name]).all():
            raise ValueError(f"{source}: '{name}' holds NaN or Inf values")
    avatar.load_state_dict({k: v.to(own[k].device, own[k].dtype) for k, v in given.items()})
