"""What the training loop asks of a guidance (threestudio's swappable guidance part).

:class:`~optimizer.guidance.sds.StableDiffusionGuidance` is the one the product uses; tests
use analytic ones (a point-mass denoiser, no guidance at all) through the same methods.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Protocol

import torch
from torch import Tensor

__all__ = ["Guidance", "RenderContext"]


@dataclasses.dataclass
class RenderContext:
    """What an iteration rendered, for guidance that needs more than the latents: the tests'
    analytic guidance reads the renders, Stable Diffusion only Perp-Neg's negatives and the
    ControlNet's annotations. The training loop makes one per iteration."""

    camera: Any
    expression: Tensor
    pose: Tensor
    background_latent: Tensor
    shaded_latent: Tensor
    alpha: float
    azimuth: Tensor | None = None  # (B,) degrees, on the host
    #: Perp-Neg (``guidance.perp_neg``): each view's negative prompt and weights (B,), or None
    perp_negative: tuple[list[str], Tensor] | None = None
    #: ``guidance.controlnet``: the landmark annotation of each view ``(B, 3, S, S)``, or None
    control: Tensor | None = None


class Guidance(Protocol):
    def prepare(self, prompt: str | list[str]) -> list[str] | None:
        """Called once before the loop with the prompt, or all the prompts the loop will ask for
        (its view-dependent variants, ``run.view_prompts``): whatever can be computed from them
        alone (Stable Diffusion encodes each and frees its text encoder). Returns notes for the
        user (a prompt cut short, say), or None."""
        ...

    def loss(
        self,
        latents: Tensor,
        prompt: str | list[str],
        progress: float,
        generator: torch.Generator,
        context: Any = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(surrogate loss, gradient, timesteps)`` for latents ``(B, 4, h, w)`` and the prompt
        (one for every view, or one per view with ``run.view_prompts``): the loss's
        gradient with respect to the latents is ``gradient``; ``progress`` in ``[0, 1]`` is the
        run's (for timestep annealing); random draws come from ``generator``; ``context`` is the
        iteration's :class:`RenderContext` (what was rendered, for
        guidance that needs more than the latents)."""
        ...

    def decode(self, latents: Tensor) -> Tensor:
        """Scaled latents ``(B, 4, h, w)`` -> RGB ``(B, 3, 8h, 8w)`` in ``[0, 1]``."""
        ...

    def encode(self, images: Tensor) -> Tensor:
        """RGB ``(B, 3, H, W)`` in ``[0, 1]`` -> scaled latents; used with
        ``run.shading_encoder = "vae"``."""
        ...

    def encode_tiny(self, images: Tensor) -> Tensor:
        """As :meth:`encode` through the tiny autoencoder (TAESD), in the VAE's latent space;
        used with ``run.shading_encoder = "tiny_vae"``."""
        ...
