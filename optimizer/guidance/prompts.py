"""The prompts a run asks its guidance for, in one place (threestudio's ``PromptProcessor``).

A :class:`PromptProcessor` is built once from the run's config. It says what the guidance
encodes before the loop (:meth:`~PromptProcessor.training_prompts`: the prompt, or its three
view-dependent variants with ``run.view_prompts``) and, per iteration, what each view is
guided by (:meth:`~PromptProcessor.for_views`): the prompt or its variant for the view's
azimuth, and with ``guidance.perp_neg`` the front view as each view's Perp-Neg negative with its
weight. :func:`full_prompt` is the one rule for the text the text encoder sees (the configured
prefix, "a photo of the face of ", before the user's prompt); the bundle's metadata records it.

View-dependent prompts are DreamFusion's suffixes chosen by azimuth (threestudio's limits):
front for |azimuth| < 45 degrees, back for |azimuth| > 135, side between.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

__all__ = [
    "VIEW_SUFFIXES",
    "FRONT_LIMIT",
    "BACK_LIMIT",
    "full_prompt",
    "view_suffix",
    "view_prompts",
    "perp_neg_weights",
    "ViewPrompts",
    "PromptProcessor",
]

#: DreamFusion's view-dependent prompt suffixes: front, side, back
VIEW_SUFFIXES = (", front view", ", side view", ", back view")
#: |azimuth| below which a view is the front, above which the back (threestudio's 45 degrees each)
FRONT_LIMIT, BACK_LIMIT = 45.0, 135.0


def full_prompt(prefix: str, prompt: str) -> str:
    """The text the text encoder sees: ``prefix`` (``guidance.prompt_prefix``) then ``prompt``."""
    return f"{prefix}{prompt}"


def view_suffix(azimuth: float) -> str:
    """The suffix of one view: front, side or back by its azimuth in degrees (any turn)."""
    a = abs((float(azimuth) + 180.0) % 360.0 - 180.0)
    return (
        VIEW_SUFFIXES[0]
        if a < FRONT_LIMIT
        else VIEW_SUFFIXES[2]
        if a > BACK_LIMIT
        else VIEW_SUFFIXES[1]
    )


def view_prompts(prompt: str, azimuths) -> list[str]:
    """``prompt`` with each view's suffix, one per azimuth."""
    return [prompt + view_suffix(a) for a in torch.as_tensor(azimuths).reshape(-1).tolist()]


def perp_neg_weights(azimuths, weight: float) -> Tensor:
    """``(B,)`` Perp-Neg weights of the front-view negative (``guidance.perp_neg``): 0 on the
    front (|azimuth| <= 45), rising linearly across the side to ``weight`` at the back
    (|azimuth| >= 135), so that no face is pushed onto the back and none taken off the front."""
    a = torch.as_tensor(azimuths, dtype=torch.float32).reshape(-1)
    a = ((a + 180.0) % 360.0 - 180.0).abs()
    return weight * ((a - FRONT_LIMIT) / (BACK_LIMIT - FRONT_LIMIT)).clamp(0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class ViewPrompts:
    """What one iteration's views are guided by."""

    #: the prompt for every view, or one per view
    prompts: str | list[str]
    #: Perp-Neg: each view's negative prompt and its weight ``(B,)``, or None
    perp_negative: tuple[list[str], Tensor] | None = None


@dataclasses.dataclass(frozen=True)
class PromptProcessor:
    """The run's prompts (module docstring): ``prompt`` as the user gave it, view-dependent
    variants or not, Perp-Neg's weight (0: off; it needs the variants)."""

    prompt: str
    view_dependent: bool = False
    perp_neg: float = 0.0

    @classmethod
    def from_config(cls, config) -> PromptProcessor:
        """From a :class:`~optimizer.train.config.TrainConfig`: its prompt, ``run.view_prompts``
        and ``guidance.perp_neg``."""
        return cls(config.prompt, bool(config.run.view_prompts), float(config.guidance.perp_neg))

    def training_prompts(self) -> str | list[str]:
        """Everything :meth:`for_views` may ask for: the prompt, or its three variants."""
        return (
            [self.prompt + suffix for suffix in VIEW_SUFFIXES]
            if self.view_dependent
            else self.prompt
        )

    def for_views(self, azimuths: Tensor | None) -> ViewPrompts:
        """The prompts of views at ``azimuths`` ``(B,)`` degrees (None: views without a known
        azimuth get the plain prompt)."""
        if not self.view_dependent or azimuths is None:
            return ViewPrompts(self.prompt)
        prompts = view_prompts(self.prompt, azimuths)
        if self.perp_neg <= 0:
            return ViewPrompts(prompts)
        # the front view as the negative of the side and back views, weighted by azimuth
        negatives = [self.prompt + VIEW_SUFFIXES[0]] * len(prompts)
        return ViewPrompts(prompts, (negatives, perp_neg_weights(azimuths, self.perp_neg)))
