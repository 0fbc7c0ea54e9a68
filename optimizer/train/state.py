"""The run state: everything of a run that changes as it goes, in one place.

One list of keys serves the three places that need them: a checkpoint holds all of it (with
the config), a snapshot for the stability guard's rollback holds :data:`SNAPSHOT_KEYS`, and a
resume loads it back. The avatar and the two optimisers are the run's parts (built by the
Trainer); their ``state_dict`` s are part of the run state under :data:`MODULE_KEYS`.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import torch
from torch import Tensor

from ..render import BackgroundDraw
from ..render.rasterize import CandidateBudget

__all__ = ["RunState", "MODULE_KEYS", "SNAPSHOT_KEYS"]

#: the parts whose ``state_dict()`` is run state
MODULE_KEYS = ("avatar", "texture_optim", "geometry_optim")
#: what a rollback restores: the parts, the reference masks, and (to redo iterations with the
#: same draws after a rasteriser budget overflowed) the iteration and the generator
SNAPSHOT_KEYS = MODULE_KEYS + ("reference_masks", "iteration", "generator")


@dataclasses.dataclass
class RunState:
    generator: torch.Generator  # every random draw of the run, on the host
    iteration: int = 0  # iterations done
    lr_scale: float = 1.0  # both learning rates' factor, lowered after each non-finite rollback
    rollbacks: int = 0  # non-finite steps rolled back
    guidance_nonfinite: int = 0  # iterations whose SDS gradient (the UNet's output) was not finite
    mask_fallbacks: int = 0  # reference views whose segmentation was missing or implausible
    mask_background_rejections: int = (
        0  # candidate masks the segmenter rejected as mostly background
    )
    history: list[dict[str, float]] = dataclasses.field(default_factory=list)  # checked losses
    reference_masks: Tensor | None = (
        None  # (N, H, W) bool on the host; replaced, never changed in place
    )
    pool_draw: BackgroundDraw | None = None  # run.background_pool's backgrounds (host)
    budgets: dict[str, CandidateBudget] = dataclasses.field(
        default_factory=dict
    )  # rasteriser sizes
    notes: list[str] = dataclasses.field(default_factory=list)  # what the bundle's metadata reports

    def stability(self) -> dict[str, int]:
        """The counts of what went wrong and was handled (progress events, bundle metadata)."""
        return {
            "rollbacks": self.rollbacks,
            "guidance_nonfinite": self.guidance_nonfinite,
            "mask_fallbacks": self.mask_fallbacks,
            "mask_background_rejections": self.mask_background_rejections,
        }

    def to_dict(
        self, modules: dict[str, Any], keys: tuple[str, ...] | None = None
    ) -> dict[str, Any]:
        """Plain data (tensors, numbers, strings, containers: what ``torch.load(weights_only=True)``
        reads) of ``keys`` (default: all), ``modules`` the parts by :data:`MODULE_KEYS` name.
        Module states are deep copies; the reference masks are the same tensor (never changed
        in place)."""
        keys = keys or MODULE_KEYS + tuple(f.name for f in dataclasses.fields(self))
        out: dict[str, Any] = {}
        for key in keys:
            if key in MODULE_KEYS:
                out[key] = copy.deepcopy(modules[key].state_dict())
            elif key == "generator":
                out[key] = self.generator.get_state()
            elif key == "pool_draw":
                out[key] = (
                    dataclasses.asdict(self.pool_draw) if self.pool_draw is not None else None
                )
            elif key == "budgets":
                out[key] = {
                    name: b.pairs for name, b in self.budgets.items() if b.pairs is not None
                }
            elif key in ("history", "notes"):
                out[key] = list(getattr(self, key))
            else:
                out[key] = getattr(self, key)
        return out

    def load_dict(
        self, state: dict[str, Any], modules: dict[str, Any], keys: tuple[str, ...] | None = None
    ) -> None:
        """The inverse of :meth:`to_dict` for ``keys`` (default: all that ``state`` holds)."""
        for key in keys or tuple(state):
            value = state[key]
            if key in MODULE_KEYS:
                modules[key].load_state_dict(value)
            elif key == "generator":
                self.generator.set_state(
                    value.cpu()
                )  # a checkpoint's map_location moved it with the rest
            elif key == "pool_draw":
                self.pool_draw = (
                    BackgroundDraw(**{k: v.cpu() for k, v in value.items()})
                    if value is not None
                    else None
                )
            elif key == "budgets":
                for name, pairs in value.items():
                    if name in self.budgets:
                        self.budgets[name].pairs = pairs  # as sized (and grown) before
            elif key in ("history", "notes"):
                setattr(self, key, list(value))
            elif key in {f.name for f in dataclasses.fields(self)}:
                setattr(self, key, value)
