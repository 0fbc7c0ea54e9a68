"""Expressions and poses for each iteration.

Expression and pose come from a FLAME parameter sequence file (``optimizer/bundle/sequence.py``
documents the layout), or from the built-in sampler.

**Built-in sampler** (the paper drew 1,496 tracked frames of a talking person; their
tracking is not public): with probability 0.2 the neutral face; otherwise expression
coefficients ``N(0, 0.8^2)`` on the first 10 components and ``N(0, 0.3^2)`` on the rest, a
jaw opening of ``U(0, 0.35)`` rad about x with ``N(0, 0.03^2)`` about y and z, a neck
rotation ``N(0, 0.12^2)`` per axis, both eyes looking the same way (``N(0, 0.15^2)`` about
x and y), and no root rotation (the camera orbits instead).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..bundle.sequence import FlameSequence, load_sequence

__all__ = ["FlameSequence", "load_sequence", "ExpressionSampler"]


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
        expr = torch.where(neutral[:, None], 0.0, expr)
        pose = torch.where(neutral[:, None, None], 0.0, pose)
        return expr.to(device), pose.to(device)
