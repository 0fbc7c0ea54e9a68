"""Foreground masks of the avatar's decoded renders, for the segmentation loss.

The paper's rule: segment each of the 61 reference views with Segment Anything and keep, of
the candidate masks, the **largest that contains the pixel of the template centre** (so hats
and hair count as head). The paper is silent on failures; we reject a mask that covers most of
the frame or far more than the render's own coverage (:func:`plausible_masks`), and that view
falls back to the coverage (counted as ``mask_fallbacks``). Two segmenters share one interface:

- :class:`SamSegmenter`: ``SamModel`` / ``SamProcessor`` from ``transformers`` (hub id or
  folder; default ViT-H), prompted with the centre pixel and the avatar's bounding box,
  three candidate masks per view, batched.
- :class:`BackgroundSegmenter`: needs no weights. The render's background is known (we
  chose it), so a pixel is foreground where the decoded image differs from the decoded
  background by more than ``threshold``; the region connected to the centre pixel, holes
  filled, is the mask. It is the offline fallback: it sees what the texture shows against a
  background it was never trained on, but not the boundary between a painted background
  and the real one when they happen to match.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .loading import check_model_folder, load_component

__all__ = ["SegmenterConfig", "Segmenter", "SamSegmenter", "BackgroundSegmenter", "select_mask", "plausible_masks",
           "build_segmenter"]


@dataclasses.dataclass
class SegmenterConfig:
    #: "sam" or "background"
    kind: str = "sam"
    model: str = "facebook/sam-vit-huge"
    #: images per SAM pass. One ViT-H image at 1024 px is already ~3 TFLOP of work, and its
    #: activations peak at 2.4 GB in float32 (measured on the CPU; about half in bf16): larger
    #: batches cost memory, not speed
    batch_size: int = 1
    #: "auto": float16 on CUDA (half the memory of float32; closer to it than bfloat16: with
    #: the tiny model's logits, 97.7 % of mask pixels agree with float32, bfloat16 87.0 %),
    #: float32 on the CPU
    dtype: str = "auto"
    #: BackgroundSegmenter: largest per-channel difference (RGB in [0, 1]) that is background
    threshold: float = 0.08
    #: a mask is implausible (that view falls back to the render's coverage) when it covers
    #: more than this share of the frame (SAM took the background) ...
    max_frame_fraction: float = 0.9
    #: ... or more than this many times the render's own coverage: the texture is painted on
    #: the mesh only, so the head cannot reach far beyond it (the VAE decoder blurs edges by a
    #: few pixels; a hat painted on the enlarged scalp stays inside the render)
    max_coverage_ratio: float = 1.5

    def __post_init__(self) -> None:
        if self.kind not in ("sam", "background"):
            raise ValueError(f"segment.kind must be 'sam' or 'background', got {self.kind!r}")
        if self.batch_size <= 0:
            raise ValueError(f"segment.batch_size must be positive, got {self.batch_size}")
        if self.dtype not in ("auto", "float32", "float16", "bfloat16"):
            raise ValueError(f"segment.dtype must be auto, float32, float16 or bfloat16, got {self.dtype!r}")
        if not 0.0 < self.max_frame_fraction <= 1.0:
            raise ValueError(f"segment.max_frame_fraction must be in (0, 1], got {self.max_frame_fraction}")
        if self.max_coverage_ratio <= 0.0:
            raise ValueError(f"segment.max_coverage_ratio must be positive, got {self.max_coverage_ratio}")


def select_mask(candidates: Tensor, centre: Tensor) -> tuple[Tensor, Tensor]:
    """The paper's rule: per image, the largest candidate mask that contains the centre pixel.

    Args:
        candidates: ``(N, M, H, W)`` bool, ``M`` candidate masks per image.
        centre: ``(N, 2)`` long ``(column, row)`` of the template centre in each image.

    Returns:
        ``masks (N, H, W)`` bool (empty where no candidate contains the centre) and
        ``found (N,)`` bool.
    """
    N = candidates.shape[0]
    idx = torch.arange(N, device=candidates.device)
    col = centre[:, 0].clamp(0, candidates.shape[3] - 1)
    row = centre[:, 1].clamp(0, candidates.shape[2] - 1)
    contains = candidates[idx, :, row, col]  # (N, M)
    area = candidates.flatten(2).sum(-1).where(contains, torch.full_like(contains, -1, dtype=torch.long))
    best = area.argmax(1)
    found = contains.any(1)
    return candidates[idx, best] & found[:, None, None], found


def plausible_masks(masks: Tensor, coverage: Tensor, config: SegmenterConfig) -> Tensor:
    """``(N,)`` bool: which masks ``(N, H, W)`` are plausible heads given the render's own
    coverage ``(N, H, W)`` bool: at most ``max_frame_fraction`` of the frame and at most
    ``max_coverage_ratio`` times the coverage's area (an empty render has no plausible mask)."""
    area = masks.flatten(1).float().sum(1)
    covered = coverage.flatten(1).float().sum(1)
    frame = masks[0].numel()
    return (area <= config.max_frame_fraction * frame) & (area <= config.max_coverage_ratio * covered) & (covered > 0)


class Segmenter(Protocol):
    #: whether the trainer must decode the backgrounds too (only a segmenter that compares the
    #: render with its background needs them; SAM does not)
    needs_backgrounds: bool

    def __call__(self, images: Tensor, centre: Tensor, boxes: Tensor,
                 backgrounds: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``images (N, 3, H, W)`` in ``[0, 1]``, ``centre (N, 2)`` pixel ``(col, row)``,
        ``boxes (N, 4)`` pixel ``(x0, y0, x1, y1)``, the ``backgrounds`` they were rendered
        over -> ``(masks (N, H, W) bool, found (N,) bool)``."""
        ...


class SamSegmenter:
    """Segment Anything via ``transformers`` (hub id or folder saved with ``save_pretrained``)."""

    needs_backgrounds = False

    def __init__(self, config: SegmenterConfig | None = None, device: torch.device | str = "cpu") -> None:
        from transformers import SamModel, SamProcessor

        self.config = config or SegmenterConfig()
        self.device = torch.device(device)
        source = self.config.model
        check_model_folder(source, ("config.json",), "Segment Anything")
        self.processor = load_component(source, "Segment Anything", lambda: SamProcessor.from_pretrained(source))
        name = self.config.dtype
        dtype = getattr(torch, name) if name != "auto" else (
            torch.float16 if self.device.type == "cuda" else torch.float32)
        model = load_component(source, "Segment Anything", lambda: SamModel.from_pretrained(source, torch_dtype=dtype))
        self.model = model.to(self.device).eval().requires_grad_(False)

    def _pixel_values(self, images: Tensor) -> tuple[Tensor, float, tuple[int, int]]:
        """SAM's preprocessing as tensor work on the images' device (no PIL round trip):
        longest edge resized to the processor's size, normalised, padded bottom-right."""
        ip = self.processor.image_processor
        H, W = images.shape[-2:]
        scale = ip.size["longest_edge"] / max(H, W)
        h, w = int(H * scale + 0.5), int(W * scale + 0.5)
        x = F.interpolate(images.float().clamp(0, 1), size=(h, w), mode="bilinear", antialias=True, align_corners=False)
        mean = torch.tensor(ip.image_mean, device=x.device)[:, None, None]
        std = torch.tensor(ip.image_std, device=x.device)[:, None, None]
        x = F.pad((x - mean) / std, (0, ip.pad_size["width"] - w, 0, ip.pad_size["height"] - h))
        return x, scale, (h, w)

    @torch.no_grad()
    def candidates(self, images: Tensor, centre: Tensor, boxes: Tensor) -> Tensor:
        """SAM's three multimask candidates ``(N, 3, H, W)`` (bool) for images ``(N, 3, H, W)``
        in [0, 1], each prompted with its centre point ``(N, 2)`` and box ``(N, 4)`` (pixels)."""
        H, W = images.shape[-2:]
        out = []
        for s in range(0, len(images), self.config.batch_size):
            pixels, scale, (h, w) = self._pixel_values(images[s:s + self.config.batch_size].to(self.device))
            points = centre[s:s + len(pixels)].to(self.device).float()[:, None, None, :] * scale  # (n, 1, 1, 2)
            box = boxes[s:s + len(pixels)].to(self.device).float()[:, None, :] * scale  # (n, 1, 4)
            pred = self.model(pixel_values=pixels.to(self.model.dtype), input_points=points, input_boxes=box,
                              multimask_output=True).pred_masks[:, 0].float()  # (n, 3, 256, 256)
            ip = self.processor.image_processor
            full = F.interpolate(pred, size=(ip.pad_size["height"], ip.pad_size["width"]), mode="bilinear",
                                 align_corners=False)[..., :h, :w]
            out.append(F.interpolate(full, size=(H, W), mode="bilinear", align_corners=False) > 0)
        return torch.cat(out)

    @torch.no_grad()
    def __call__(self, images: Tensor, centre: Tensor, boxes: Tensor,
                 backgrounds: Tensor | None = None) -> tuple[Tensor, Tensor]:
        masks, found = select_mask(self.candidates(images, centre, boxes), centre.to(self.device))
        return masks.to(images.device), found.to(images.device)


class BackgroundSegmenter:
    """Foreground = differs from the known background; the component holding the centre."""

    needs_backgrounds = True  # the trainer decodes the backgrounds only for segmenters that say so

    def __init__(self, config: SegmenterConfig | None = None) -> None:
        self.config = config or SegmenterConfig(kind="background")

    @torch.no_grad()
    def __call__(self, images: Tensor, centre: Tensor, boxes: Tensor,
                 backgrounds: Tensor | None = None) -> tuple[Tensor, Tensor]:
        from scipy import ndimage

        if backgrounds is None:
            raise ValueError("BackgroundSegmenter needs the backgrounds the images were rendered over")
        differs = (images - backgrounds).abs().amax(1) > self.config.threshold  # (N, H, W)
        candidates = []
        for mask in differs.cpu().numpy():
            labels, n = ndimage.label(mask)
            # each connected region, holes filled, is a candidate mask
            regions = [ndimage.binary_fill_holes(labels == k) for k in range(1, n + 1)]
            candidates.append(np.stack(regions) if regions else np.zeros((1, *mask.shape), bool))
        M = max(len(c) for c in candidates)
        padded = np.zeros((len(candidates), M, *differs.shape[1:]), bool)
        for i, c in enumerate(candidates):
            padded[i, : len(c)] = c
        masks, found = select_mask(torch.from_numpy(padded), centre.cpu())
        return masks.to(images.device), found.to(images.device)


def build_segmenter(config: SegmenterConfig, device: torch.device | str = "cpu") -> Segmenter:
    """The segmenter named by ``config.kind``."""
    if config.kind == "sam":
        return SamSegmenter(config, device)
    return BackgroundSegmenter(config)
