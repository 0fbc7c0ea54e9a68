"""The linear map between Stable Diffusion 1.x latents and RGB, both ways.

``rgb ~= latent @ LATENT_TO_RGB`` for *scaled* latents (the UNet's input, ``z * 0.18215``),
with RGB in about ``[-1, 1]``: the approximate linear transform that the paper's supplement
(section 1.1, Texture) cites from Latent-NeRF (Metzger et al., 2022), whose code takes it
from discuss.huggingface.co/t/decoding-latents-to-rgb-without-upscaling/23204. It stands in
for the VAE where a decoder pass is too slow or unavailable: cheap previews, the shading cue
brought into latent space without an encoder pass, and Blender (which has numpy but no
torch). The inverse is the
ridge-regularised least-squares solution with the same matrix.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from diffhead_formats.constants import SD1_LATENT_TO_RGB

from ..device import upload

__all__ = [
    "LATENT_TO_RGB",
    "rgb_to_latent_matrix",
    "latents_to_rgb_linear",
    "rgb_to_latents_linear",
]

#: (4, 3): rows are the latent channels (defined in the shared, torch-free layer)
LATENT_TO_RGB = np.asarray(SD1_LATENT_TO_RGB, dtype=np.float64)


def rgb_to_latent_matrix(ridge: float = 1e-3) -> np.ndarray:
    """(3, 4) least-squares inverse: ``latent = rgb @ M`` minimises ``|latent @ A - rgb|^2 + ridge |latent|^2``."""
    A = LATENT_TO_RGB
    return np.linalg.solve(A @ A.T + ridge * np.eye(4), A).T


def latents_to_rgb_linear(latents: Tensor) -> Tensor:
    """``(B, 4, h, w)`` scaled latents -> ``(B, 3, h, w)`` RGB in ``[0, 1]`` (clamped)."""
    A = upload(torch.as_tensor(LATENT_TO_RGB, dtype=latents.dtype), latents.device)
    rgb = torch.einsum("bchw,cd->bdhw", latents, A)
    return ((rgb + 1) / 2).clamp(0, 1)


def rgb_to_latents_linear(rgb: Tensor, ridge: float = 1e-3) -> Tensor:
    """``(B, 3, h, w)`` RGB in ``[0, 1]`` -> ``(B, 4, h, w)`` scaled latents (same resolution)."""
    M = upload(torch.as_tensor(rgb_to_latent_matrix(ridge), dtype=rgb.dtype), rgb.device)
    return torch.einsum("bdhw,dc->bchw", 2 * rgb - 1, M)
