"""Random backgrounds: a uniform colour or a two-colour checkerboard (the paper's augmentation).

Squares of the checkerboard are 15-25 px (uniform integer) at the image resolution given,
with a random phase. Composite with :func:`composite` outside the mask.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["random_backgrounds", "checkerboard", "composite"]


def checkerboard(colour_a: Tensor, colour_b: Tensor, square: Tensor, phase: Tensor, height: int, width: int) -> Tensor:
    """``(B, 3, H, W)`` checkerboards: colours ``(B, 3)``, square sizes ``(B,)`` px, phases ``(B, 2)`` px."""
    rows = torch.arange(height, device=colour_a.device)
    cols = torch.arange(width, device=colour_a.device)
    r = (rows[None, :, None] + phase[:, 0, None, None]) // square[:, None, None]
    c = (cols[None, None, :] + phase[:, 1, None, None]) // square[:, None, None]
    odd = ((r + c) % 2).to(colour_a.dtype)[:, None]  # (B, 1, H, W)
    return colour_a[..., None, None] * (1 - odd) + colour_b[..., None, None] * odd


def random_backgrounds(
    batch: int, height: int, width: int, generator: torch.Generator | None = None,
    checker_probability: float = 0.5, square_range: tuple[int, int] = (15, 25),
    device=None, dtype=torch.float32,
) -> Tensor:
    """``(B, 3, H, W)`` RGB backgrounds in ``[0, 1]``: uniform or checkerboard, chosen per image."""
    def rand(*shape):
        return torch.rand(*shape, generator=generator, device=generator.device if generator else device, dtype=dtype).to(device)

    colour_a, colour_b = rand(batch, 3), rand(batch, 3)
    lo, hi = square_range
    square = (lo + torch.floor(rand(batch) * (hi - lo + 1))).long()
    phase = torch.floor(rand(batch, 2) * square[:, None].to(dtype)).long()
    checker = checkerboard(colour_a, colour_b, square, phase, height, width)
    uniform = colour_a[..., None, None].expand(-1, -1, height, width)
    use_checker = (rand(batch) < checker_probability)[:, None, None, None]
    return torch.where(use_checker, checker, uniform)


def composite(image: Tensor, alpha: Tensor, background: Tensor) -> Tensor:
    """``image * alpha + background * (1 - alpha)``; ``alpha`` ``(B, 1, H, W)`` or ``(B, H, W)``."""
    if alpha.dim() == 3:
        alpha = alpha[:, None]
    return image * alpha + background * (1 - alpha)
