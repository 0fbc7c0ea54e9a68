"""Expressions, poses and cameras for each iteration.

Expression and pose come from a FLAME parameter sequence file, or from the built-in sampler.

**Sequence files** (``.npz``, read with ``allow_pickle=False``): ``expression`` ``(T, E)``
and ``pose`` ``(T, 15)``, the axis-angle of FLAME's joints root, neck, jaw, left eye, right
eye. Tracker layouts are accepted where cheap: ``exp`` / ``expr`` for ``expression``, and
instead of ``pose`` the parts ``global_pose`` / ``root_pose`` / ``rotation`` ``(T, 3)``,
``neck_pose`` ``(T, 3)``, ``jaw_pose`` ``(T, 3)``, ``eyes_pose`` ``(T, 6)`` (or
``left_eye_pose`` / ``right_eye_pose``); missing parts are zero.

**Built-in sampler** (the paper drew 1,496 tracked frames of a talking person; their
tracking is not public): with probability 0.2 the neutral face; otherwise expression
coefficients ``N(0, 0.8^2)`` on the first 10 components and ``N(0, 0.3^2)`` on the rest, a
jaw opening of ``U(0, 0.35)`` rad about x with ``N(0, 0.03^2)`` about y and z, a neck
rotation ``N(0, 0.12^2)`` per axis, both eyes looking the same way (``N(0, 0.15^2)`` about
x and y), and no root rotation (the camera orbits instead).
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["FlameSequence", "load_sequence", "ExpressionSampler"]


class FlameSequence:
    """A loaded sequence: ``expression (T, E)`` and ``pose (T, 15)`` float32 arrays."""

    def __init__(self, expression: np.ndarray, pose: np.ndarray, source: str = "") -> None:
        self.expression = expression
        self.pose = pose
        self.source = source

    def __len__(self) -> int:
        return len(self.pose)


def _first(d: dict, *names: str):
    for n in names:
        if n in d:
            return n
    return None


def load_sequence(path: str | os.PathLike) -> FlameSequence:
    """Read a FLAME parameter sequence (module docstring); errors name the file and key."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such sequence file") from None
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz sequence ({exc})") from None
    key = _first(d, "expression", "exp", "expr")
    if key is None:
        raise ValueError(f"{path}: no 'expression' array (found: {sorted(d)})")
    expression = np.asarray(d[key], dtype=np.float32)
    if expression.ndim != 2:
        raise ValueError(f"{path}: '{key}' has shape {expression.shape}, expected (T, E)")
    T = len(expression)
    if "pose" in d:
        pose = np.asarray(d["pose"], dtype=np.float32).reshape(T, -1) if d["pose"].size == T * 15 else None
        if pose is None:
            raise ValueError(f"{path}: 'pose' has shape {d['pose'].shape}, expected ({T}, 15)")
    else:
        pose = np.zeros((T, 15), np.float32)
        parts = {0: ("global_pose", "root_pose", "rotation"), 1: ("neck_pose",), 2: ("jaw_pose",)}
        for joint, names in parts.items():
            k = _first(d, *names)
            if k is not None:
                pose[:, 3 * joint:3 * joint + 3] = np.asarray(d[k], np.float32).reshape(T, 3)
        k = _first(d, "eyes_pose")
        if k is not None:
            pose[:, 9:15] = np.asarray(d[k], np.float32).reshape(T, 6)
        for joint, name in ((3, "left_eye_pose"), (4, "right_eye_pose")):
            if name in d:
                pose[:, 3 * joint:3 * joint + 3] = np.asarray(d[name], np.float32).reshape(T, 3)
    if not (np.isfinite(expression).all() and np.isfinite(pose).all()):
        raise ValueError(f"{path}: contains NaN or Inf values")
    return FlameSequence(expression, pose, str(path))


class ExpressionSampler:
    """Draws ``(expression (B, E), pose (B, 5, 3))`` from a sequence or the built-in sampler."""

    def __init__(self, num_expression: int, sequence: FlameSequence | None = None) -> None:
        self.num_expression = num_expression
        self.sequence = sequence

    def sample(self, batch: int, generator: torch.Generator, device=None) -> tuple[Tensor, Tensor]:
        E = self.num_expression
        if self.sequence is not None:
            idx = torch.randint(len(self.sequence), (batch,), generator=generator)
            expr = torch.as_tensor(self.sequence.expression)[idx]
            expr = expr[:, :E] if expr.shape[1] >= E else torch.cat([expr, expr.new_zeros(batch, E - expr.shape[1])], 1)
            pose = torch.as_tensor(self.sequence.pose)[idx].reshape(batch, 5, 3)
            return expr.to(device), pose.to(device)

        def randn(*shape):
            return torch.randn(*shape, generator=generator)

        def rand(*shape):
            return torch.rand(*shape, generator=generator)

        scale = torch.full((E,), 0.3)
        scale[: min(10, E)] = 0.8
        expr = randn(batch, E) * scale
        pose = torch.zeros(batch, 5, 3)
        pose[:, 1] = randn(batch, 3) * 0.12
        pose[:, 2, 0] = rand(batch) * 0.35
        pose[:, 2, 1:] = randn(batch, 2) * 0.03
        gaze = randn(batch, 2) * 0.15
        pose[:, 3, :2] = gaze
        pose[:, 4, :2] = gaze
        neutral = rand(batch) < 0.2
        expr[neutral] = 0
        pose[neutral] = 0
        return expr.to(device), pose.to(device)
