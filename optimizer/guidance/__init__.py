"""The models the optimiser uses: Stable Diffusion for score distillation, Segment Anything
for the reference masks, CLIP for evaluation; tiny offline stand-ins of each."""

from .clip import ClipEmbedder
from .latent import latents_to_rgb_linear, rgb_to_latents_linear
from .loading import ModelLoadError
from .sds import GuidanceConfig, StableDiffusionGuidance, sds_gradient, sds_surrogate_loss
from .segment import (
    BackgroundSegmenter,
    SamSegmenter,
    SegmenterConfig,
    SelfieSegmenter,
    UNetSegmenter,
    build_segmenter,
    choose_mask,
    select_mask,
)

__all__ = [
    "BackgroundSegmenter",
    "ClipEmbedder",
    "GuidanceConfig",
    "ModelLoadError",
    "SamSegmenter",
    "SegmenterConfig",
    "SelfieSegmenter",
    "StableDiffusionGuidance",
    "UNetSegmenter",
    "build_segmenter",
    "choose_mask",
    "latents_to_rgb_linear",
    "rgb_to_latents_linear",
    "sds_gradient",
    "sds_surrogate_loss",
    "select_mask",
]
