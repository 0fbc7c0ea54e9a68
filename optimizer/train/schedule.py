"""The texture / geometry schedule of the supplement, and the shading-cue blend weight.

With the paper's numbers: 6,000 texture-only iterations; then blocks of 4,000 dual
(geometry + texture) and 2,000 texture-only iterations, alternating, 20,000 in all; the
reference masks refreshed every 2,000 geometry iterations (at the start of each dual block
here, and every ``mask_every`` dual iterations within one); the shading blend
``alpha = i / 4000`` for the first 4,000 iterations, then uniform in ``[0.6, 1]``.
"""

from __future__ import annotations

import dataclasses

__all__ = ["ScheduleConfig", "Schedule"]


@dataclasses.dataclass
class ScheduleConfig:
    iterations: int = 20_000
    texture_warmup: int = 6_000
    dual_block: int = 4_000
    texture_block: int = 2_000
    mask_every: int = 2_000
    alpha_ramp: int = 4_000
    alpha_min: float = 0.6
    alpha_max: float = 1.0
    #: ablations: False = dual optimisation from the first iteration (``--ablate schedule``)
    scheduled: bool = True
    #: False = no geometry optimisation at all (``--ablate seg``)
    geometry: bool = True
    #: False = no shading cue, alpha = 1 (``--ablate shading``)
    shading_cue: bool = True

    def __post_init__(self) -> None:
        for name in ("iterations", "dual_block", "mask_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"schedule.{name} must be positive, got {getattr(self, name)}")
        for name in ("texture_warmup", "texture_block", "alpha_ramp"):
            if getattr(self, name) < 0:
                raise ValueError(f"schedule.{name} must not be negative, got {getattr(self, name)}")


class Schedule:
    def __init__(self, config: ScheduleConfig) -> None:
        self.config = config

    def geometry_step(self, iteration: int) -> int | None:
        """Index of ``iteration`` among geometry (dual) iterations, or None in a texture-only one."""
        c = self.config
        if not c.geometry:
            return None
        if not c.scheduled:
            return iteration
        if iteration < c.texture_warmup:
            return None
        k = iteration - c.texture_warmup
        cycle = c.dual_block + c.texture_block
        block, offset = divmod(k, cycle)
        if offset >= c.dual_block:
            return None
        return block * c.dual_block + offset

    def phase(self, iteration: int) -> str:
        return "texture" if self.geometry_step(iteration) is None else "dual"

    def refresh_masks(self, iteration: int) -> bool:
        """Recompute the reference masks before this iteration?"""
        g = self.geometry_step(iteration)
        if g is None:
            return False
        starts_block = self.geometry_step(iteration - 1) is None if iteration > 0 else True
        return starts_block or g % self.config.mask_every == 0

    def alpha(self, iteration: int, uniform: float) -> float:
        """Weight of the feature image in ``alpha F + (1 - alpha) I_shaded``; ``uniform`` is a
        draw from U(0, 1) (the caller's generator, so runs replay exactly)."""
        c = self.config
        if not c.shading_cue:
            return 1.0
        if iteration < c.alpha_ramp:
            return iteration / c.alpha_ramp
        return c.alpha_min + (c.alpha_max - c.alpha_min) * uniform
