"""Random backgrounds: a uniform colour or a two-colour checkerboard (the paper's augmentation).

Squares of the checkerboard are 15-25 px (uniform integer) at the image resolution given,
with a random phase. Composite with :func:`composite` outside the mask.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from ..device import upload

__all__ = [
    "BackgroundDraw",
    "draw_backgrounds",
    "render_backgrounds",
    "random_backgrounds",
    "checkerboard",
    "composite",
]


def checkerboard(
    colour_a: Tensor, colour_b: Tensor, square: Tensor, phase: Tensor, height: int, width: int
) -> Tensor:
    """``(B, 3, H, W)`` checkerboards: colours ``(B, 3)``, square sizes ``(B,)`` px, phases ``(B, 2)`` px."""
    rows = torch.arange(height, device=colour_a.device)
    cols = torch.arange(width, device=colour_a.device)
    r = (rows[None, :, None] + phase[:, 0, None, None]) // square[:, None, None]
    c = (cols[None, None, :] + phase[:, 1, None, None]) // square[:, None, None]
    odd = ((r + c) % 2).to(colour_a.dtype)[:, None]  # (B, 1, H, W)
    return colour_a[..., None, None] * (1 - odd) + colour_b[..., None, None] * odd


@dataclasses.dataclass
class BackgroundDraw:
    """The random choices behind ``B`` backgrounds (host tensors, drawn by :func:`draw_backgrounds`)."""

    colour_a: Tensor  # (B, 3)
    colour_b: Tensor  # (B, 3)
    square: Tensor  # (B,) long: checker square size in px
    phase: Tensor  # (B, 2) long
    checker: Tensor  # (B,) bool: checkerboard (else uniform colour_a)

    def __getitem__(self, index) -> BackgroundDraw:
        """The backgrounds at ``index`` (a slice or an index tensor)."""
        return BackgroundDraw(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))

    def to(self, device) -> BackgroundDraw:
        """On ``device`` without waiting for it (pinned, asynchronous copies on CUDA)."""
        return BackgroundDraw(
            *(upload(getattr(self, f.name), torch.device(device)) for f in dataclasses.fields(self))
        )


def draw_backgrounds(
    batch: int,
    generator: torch.Generator | None = None,
    checker_probability: float = 0.5,
    square_range: tuple[int, int] = (15, 25),
    dtype=torch.float32,
    device=None,
) -> BackgroundDraw:
    """Draw ``batch`` backgrounds' colours, square sizes, phases and kinds: on the generator's
    device (the training loop's: the host), or without one from ``device``'s default generator."""
    where = generator.device if generator is not None else device

    def rand(*shape):
        return torch.rand(*shape, generator=generator, dtype=dtype, device=where)

    colour_a, colour_b = rand(batch, 3), rand(batch, 3)
    lo, hi = square_range
    square = (lo + torch.floor(rand(batch) * (hi - lo + 1))).long()
    phase = torch.floor(rand(batch, 2) * square[:, None].to(dtype)).long()
    return BackgroundDraw(colour_a, colour_b, square, phase, rand(batch) < checker_probability)


def render_backgrounds(draw: BackgroundDraw, height: int, width: int) -> Tensor:
    """``(B, 3, H, W)`` RGB backgrounds in ``[0, 1]`` on the draw's device."""
    checker = checkerboard(draw.colour_a, draw.colour_b, draw.square, draw.phase, height, width)
    uniform = draw.colour_a[..., None, None].expand(-1, -1, height, width)
    return torch.where(draw.checker[:, None, None, None], checker, uniform)


def random_backgrounds(
    batch: int,
    height: int,
    width: int,
    generator: torch.Generator | None = None,
    checker_probability: float = 0.5,
    square_range: tuple[int, int] = (15, 25),
    device=None,
    dtype=torch.float32,
) -> Tensor:
    """``(B, 3, H, W)`` RGB backgrounds in ``[0, 1]``: uniform or checkerboard, chosen per image."""
    draw = draw_backgrounds(batch, generator, checker_probability, square_range, dtype, device)
    return render_backgrounds(draw.to(device) if device is not None else draw, height, width)


def composite(image: Tensor, alpha: Tensor, background: Tensor) -> Tensor:
    """``image * alpha + background * (1 - alpha)``; ``alpha`` ``(B, 1, H, W)`` or ``(B, H, W)``."""
    if alpha.dim() == 3:
        alpha = alpha[:, None]
    return image * alpha + background * (1 - alpha)
