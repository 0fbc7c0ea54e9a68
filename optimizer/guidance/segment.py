"""Foreground masks of the avatar's decoded renders, for the segmentation loss.

The paper's rule (supplement, Geometry optimization): segment each of the 61 reference views
with Segment Anything, which "returns various segmentation masks at different levels of
specificity", and keep the candidate "which has the largest amount of pixels, and includes
pixels known to intersect with the center of the FLAME template" (:func:`select_mask`), so
that hats and hair count as head. The candidates are SAM's three multimask outputs for the
template centre's pixel as the only prompt (``segment.prompt = "point"``, the default;
``docs/method.md``, "Masks as the paper chooses them", says why this reading). The paper is
silent on failures; two guards of ours:

- a candidate whose pixels are mostly the render's known background (:func:`background_candidates`,
  ``segment.max_background_fraction``) is no candidate: the rule takes the largest of the
  others (counted as ``mask_background_rejections``);
- a chosen mask that covers most of the frame or far more than the render's own coverage
  (:func:`plausible_masks`) is not used: that view falls back to the coverage (counted as
  ``mask_fallbacks``).

Three segmenters share one interface:

- :class:`SamSegmenter`: ``SamModel`` / ``SamProcessor`` from ``transformers`` (hub id or
  folder; default ViT-H), prompted with the centre pixel (and, with ``segment.prompt =
  "point_box"``, the avatar's padded bounding box, the former default), three candidate masks
  per view, batched.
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

__all__ = [
    "SegmenterConfig",
    "Segmenter",
    "SamSegmenter",
    "BackgroundSegmenter",
    "UNetSegmenter",
    "SelfieSegmenter",
    "select_mask",
    "background_candidates",
    "choose_mask",
    "plausible_masks",
    "build_segmenter",
]

PROMPTS = ("point", "point_box")
KINDS = ("sam", "background", "unet", "selfie")


@dataclasses.dataclass
class SegmenterConfig:
    #: "sam", "background", "unet" or "selfie"
    kind: str = "sam"
    #: SAM's hub id or folder, or the "unet" segmenter's folder
    model: str = "facebook/sam-vit-huge"
    #: SAM's prompt: "point", the template centre's pixel alone (the paper's rule: its three
    #: multimask candidates are the "levels of specificity" the rule chooses from), or
    #: "point_box", that pixel and the avatar's bounding box padded 5 % (the former default,
    #: which a checkpoint made before the change resumes with). The box confines SAM to the
    #: box, so its largest candidate is often the box itself: head plus the background inside it
    prompt: str = "point"
    #: images per SAM pass. One ViT-H image at 1024 px is already ~3 TFLOP of work, and its
    #: activations peak at 2.4 GB in float32 (measured on the CPU; about half in bf16): larger
    #: batches cost memory, not speed
    batch_size: int = 1
    #: "auto": float16 on CUDA (half the memory of float32; closer to it than bfloat16: with
    #: the tiny model's logits, 97.7 % of mask pixels agree with float32, bfloat16 87.0 %),
    #: float32 on the CPU
    dtype: str = "auto"
    #: BackgroundSegmenter and the background guard: largest per-channel difference (RGB in
    #: [0, 1]) from the decoded background that is background
    threshold: float = 0.08
    #: the background guard (SAM): a candidate of which more than this share of pixels is the
    #: render's background (within ``threshold`` of the decoded background) is no candidate.
    #: A head's own mask holds only its blurred outline of background (a few %); a box-shaped
    #: candidate around the head holds 35 % (the padded box is 1.54 x the head's coverage at 0
    #: and +-30 degrees), the whole frame far more. 1 turns the guard off (as before the guard)
    max_background_fraction: float = 0.2
    #: a mask is implausible (that view falls back to the render's coverage) when it covers
    #: more than this share of the frame (SAM took the background) ...
    max_frame_fraction: float = 0.9
    #: ... or more than this many times the render's own coverage: the texture is painted on
    #: the mesh only, so the head cannot reach far beyond it (the VAE decoder blurs edges by a
    #: few pixels; a hat painted on the enlarged scalp stays inside the render)
    max_coverage_ratio: float = 1.5
    #: UNetSegmenter and SelfieSegmenter: the probability above which a pixel is head
    probability: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"segment.kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not 0.0 < self.probability < 1.0:
            raise ValueError(f"segment.probability must lie in (0, 1), got {self.probability}")
        if self.prompt not in PROMPTS:
            raise ValueError(f"segment.prompt must be 'point' or 'point_box', got {self.prompt!r}")
        if not 0.0 < self.max_background_fraction <= 1.0:
            raise ValueError(
                f"segment.max_background_fraction must be in (0, 1], got {self.max_background_fraction}"
            )
        if self.batch_size <= 0:
            raise ValueError(f"segment.batch_size must be positive, got {self.batch_size}")
        if self.dtype not in ("auto", "float32", "float16", "bfloat16"):
            raise ValueError(
                f"segment.dtype must be auto, float32, float16 or bfloat16, got {self.dtype!r}"
            )
        if not 0.0 < self.max_frame_fraction <= 1.0:
            raise ValueError(
                f"segment.max_frame_fraction must be in (0, 1], got {self.max_frame_fraction}"
            )
        if self.max_coverage_ratio <= 0.0:
            raise ValueError(
                f"segment.max_coverage_ratio must be positive, got {self.max_coverage_ratio}"
            )


def select_mask(
    candidates: Tensor, centre: Tensor, allowed: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """The paper's rule: per image, the largest candidate mask that contains the centre pixel.

    Args:
        candidates: ``(N, M, H, W)`` bool, ``M`` candidate masks per image.
        centre: ``(N, 2)`` long ``(column, row)`` of the template centre in each image.
        allowed: ``(N, M)`` bool, the candidates the rule may take (default: all).

    Returns:
        ``masks (N, H, W)`` bool (empty where no allowed candidate contains the centre) and
        ``found (N,)`` bool.
    """
    contains = _contains_centre(candidates, centre)
    if allowed is not None:
        contains = contains & allowed
    idx = torch.arange(candidates.shape[0], device=candidates.device)
    area = (
        candidates.flatten(2)
        .sum(-1)
        .where(contains, torch.full_like(contains, -1, dtype=torch.long))
    )
    best = area.argmax(1)
    found = contains.any(1)
    return candidates[idx, best] & found[:, None, None], found


def _contains_centre(candidates: Tensor, centre: Tensor) -> Tensor:
    """``(N, M)`` bool: whether each candidate ``(N, M, H, W)`` holds its image's centre pixel
    ``(N, 2)`` ``(column, row)`` (clamped into the frame)."""
    idx = torch.arange(candidates.shape[0], device=candidates.device)
    col = centre[:, 0].clamp(0, candidates.shape[3] - 1)
    row = centre[:, 1].clamp(0, candidates.shape[2] - 1)
    return candidates[idx, :, row, col]


def background_candidates(
    candidates: Tensor, images: Tensor, backgrounds: Tensor, config: SegmenterConfig
) -> Tensor:
    """``(N, M)`` bool: which candidates ``(N, M, H, W)`` are mostly background: more than
    ``max_background_fraction`` of their pixels lie within ``threshold`` (every channel) of the
    decoded background ``(N, 3, H, W)`` that the images ``(N, 3, H, W)`` were rendered over.
    An empty candidate is not background (it has no pixels to be)."""
    is_background = (images - backgrounds).abs().amax(1) <= config.threshold  # (N, H, W)
    pixels = candidates.flatten(2).sum(-1)
    on_background = (candidates & is_background[:, None]).flatten(2).sum(-1)
    return on_background.float() > config.max_background_fraction * pixels.float()


def choose_mask(
    candidates: Tensor,
    centre: Tensor,
    images: Tensor | None = None,
    backgrounds: Tensor | None = None,
    config: SegmenterConfig | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """The paper's rule (:func:`select_mask`) among the candidates the background guard keeps
    (:func:`background_candidates`; no guard without ``backgrounds`` or with
    ``max_background_fraction`` 1).

    Returns ``masks (N, H, W)`` bool, ``found (N,)`` bool and ``rejected (N,)`` long: per image,
    how many candidates the guard took away from the rule (mostly background, holding the
    centre pixel, larger than the mask kept: the rule would have chosen them first).
    """
    config = config or SegmenterConfig()
    N, M = candidates.shape[:2]
    if backgrounds is None or config.max_background_fraction >= 1.0:
        masks, found = select_mask(candidates, centre)
        return masks, found, torch.zeros(N, dtype=torch.long, device=candidates.device)
    background = background_candidates(candidates, images, backgrounds, config)
    masks, found = select_mask(candidates, centre, ~background)
    kept = torch.where(found, masks.flatten(1).sum(1), torch.full_like(found, -1, dtype=torch.long))
    larger = candidates.flatten(2).sum(-1) > kept[:, None]
    rejected = (background & _contains_centre(candidates, centre) & larger).sum(1)
    return masks, found, rejected


def plausible_masks(masks: Tensor, coverage: Tensor, config: SegmenterConfig) -> Tensor:
    """``(N,)`` bool: which masks ``(N, H, W)`` are plausible heads given the render's own
    coverage ``(N, H, W)`` bool: at most ``max_frame_fraction`` of the frame and at most
    ``max_coverage_ratio`` times the coverage's area (an empty render has no plausible mask)."""
    area = masks.flatten(1).float().sum(1)
    covered = coverage.flatten(1).float().sum(1)
    frame = masks[0].numel()
    return (
        (area <= config.max_frame_fraction * frame)
        & (area <= config.max_coverage_ratio * covered)
        & (covered > 0)
    )


class Segmenter(Protocol):
    #: whether the trainer must decode the backgrounds too (only a segmenter that compares the
    #: render with its background needs them: the background segmenter, SAM's background guard)
    needs_backgrounds: bool

    def __call__(
        self, images: Tensor, centre: Tensor, boxes: Tensor, backgrounds: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """``images (N, 3, H, W)`` in ``[0, 1]``, ``centre (N, 2)`` pixel ``(col, row)``,
        ``boxes (N, 4)`` pixel ``(x0, y0, x1, y1)``, the ``backgrounds`` they were rendered
        over -> ``(masks (N, H, W) bool, found (N,) bool)``. A segmenter with a background
        guard also sets ``background_rejections (N,)`` long, per image the candidates it
        rejected (:func:`choose_mask`), which the trainer counts."""
        ...


def _check_guard(segmenter, backgrounds: Tensor | None) -> None:
    """A segmenter with SAM's background guard on needs the backgrounds its images were
    rendered over."""
    if segmenter.needs_backgrounds and backgrounds is None:
        raise ValueError(
            f"{type(segmenter).__name__}'s background guard needs the backgrounds the images were "
            "rendered over (or segment.max_background_fraction = 1 to turn it off)"
        )


def _guarded_choice(
    segmenter, candidates: Tensor, images: Tensor, centre: Tensor, backgrounds: Tensor | None
) -> tuple[Tensor, Tensor]:
    """The paper's rule among ``candidates`` with the background guard (:func:`choose_mask`) on
    the candidates' device; sets the segmenter's ``background_rejections`` and returns the
    masks and ``found`` on the images' device."""
    device = candidates.device
    bg = backgrounds.to(device).float() if backgrounds is not None else None
    masks, found, rejected = choose_mask(
        candidates, centre.to(device), images.to(device).float(), bg, segmenter.config
    )
    segmenter.background_rejections = rejected.to(images.device)
    return masks.to(images.device), found.to(images.device)


class SamSegmenter:
    """Segment Anything via ``transformers`` (hub id or folder saved with ``save_pretrained``)."""

    def __init__(
        self, config: SegmenterConfig | None = None, device: torch.device | str = "cpu"
    ) -> None:
        from transformers import SamModel, SamProcessor

        self.config = config or SegmenterConfig()
        self.device = torch.device(device)
        #: the background guard's count for the last call (see :class:`Segmenter`)
        self.background_rejections: Tensor | None = None
        source = self.config.model
        check_model_folder(source, ("config.json",), "Segment Anything")
        self.processor = load_component(
            source, "Segment Anything", lambda: SamProcessor.from_pretrained(source)
        )
        name = self.config.dtype
        dtype = (
            getattr(torch, name)
            if name != "auto"
            else (torch.float16 if self.device.type == "cuda" else torch.float32)
        )
        model = load_component(
            source, "Segment Anything", lambda: SamModel.from_pretrained(source, torch_dtype=dtype)
        )
        self.model = model.to(self.device).eval().requires_grad_(False)

    @property
    def needs_backgrounds(self) -> bool:
        """The background guard compares each candidate with the decoded background (one more
        decode per reference view, every ``schedule.mask_every`` iterations)."""
        return self.config.max_background_fraction < 1.0

    def _pixel_values(self, images: Tensor) -> tuple[Tensor, float, tuple[int, int]]:
        """SAM's preprocessing as tensor work on the images' device (no PIL round trip):
        longest edge resized to the processor's size, normalised, padded bottom-right."""
        ip = self.processor.image_processor
        H, W = images.shape[-2:]
        scale = ip.size["longest_edge"] / max(H, W)
        h, w = int(H * scale + 0.5), int(W * scale + 0.5)
        x = F.interpolate(
            images.float().clamp(0, 1),
            size=(h, w),
            mode="bilinear",
            antialias=True,
            align_corners=False,
        )
        mean = torch.tensor(ip.image_mean, device=x.device)[:, None, None]
        std = torch.tensor(ip.image_std, device=x.device)[:, None, None]
        x = F.pad((x - mean) / std, (0, ip.pad_size["width"] - w, 0, ip.pad_size["height"] - h))
        return x, scale, (h, w)

    @torch.no_grad()
    def candidates(self, images: Tensor, centre: Tensor, boxes: Tensor) -> Tensor:
        """SAM's three multimask candidates ``(N, 3, H, W)`` (bool) for images ``(N, 3, H, W)``
        in [0, 1], each prompted with its centre point ``(N, 2)`` (pixels) and, with
        ``segment.prompt = "point_box"``, its box ``(N, 4)`` (pixels; unused otherwise)."""
        H, W = images.shape[-2:]
        with_box = self.config.prompt == "point_box"
        out = []
        for s in range(0, len(images), self.config.batch_size):
            pixels, scale, (h, w) = self._pixel_values(
                images[s : s + self.config.batch_size].to(self.device)
            )
            points = (
                centre[s : s + len(pixels)].to(self.device).float()[:, None, None, :] * scale
            )  # (n, 1, 1, 2)
            box = (
                boxes[s : s + len(pixels)].to(self.device).float()[:, None, :] * scale
                if with_box
                else None
            )  # (n, 1, 4)
            pred = (
                self.model(
                    pixel_values=pixels.to(self.model.dtype),
                    input_points=points,
                    input_boxes=box,
                    multimask_output=True,
                )
                .pred_masks[:, 0]
                .float()
            )  # (n, 3, 256, 256)
            ip = self.processor.image_processor
            full = F.interpolate(
                pred,
                size=(ip.pad_size["height"], ip.pad_size["width"]),
                mode="bilinear",
                align_corners=False,
            )[..., :h, :w]
            out.append(F.interpolate(full, size=(H, W), mode="bilinear", align_corners=False) > 0)
        return torch.cat(out)

    @torch.no_grad()
    def __call__(
        self, images: Tensor, centre: Tensor, boxes: Tensor, backgrounds: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        _check_guard(self, backgrounds)
        return _guarded_choice(
            self, self.candidates(images, centre, boxes), images, centre, backgrounds
        )


class BackgroundSegmenter:
    """Foreground = differs from the known background; the component holding the centre."""

    needs_backgrounds = True  # the trainer decodes the backgrounds only for segmenters that say so

    def __init__(self, config: SegmenterConfig | None = None) -> None:
        self.config = config or SegmenterConfig(kind="background")

    @torch.no_grad()
    def __call__(
        self, images: Tensor, centre: Tensor, boxes: Tensor, backgrounds: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        if backgrounds is None:
            raise ValueError(
                "BackgroundSegmenter needs the backgrounds the images were rendered over"
            )
        differs = (images - backgrounds).abs().amax(1) > self.config.threshold  # (N, H, W)
        masks, found = select_mask(region_candidates(differs), centre.cpu())
        return masks.to(images.device), found.to(images.device)


def region_candidates(foreground: Tensor) -> Tensor:
    """``(N, M, H, W)`` bool: each connected region of the foreground ``(N, H, W)`` bool, holes
    filled, as a candidate mask (``M`` the most regions of any image; padded with empty ones)."""
    from scipy import ndimage

    candidates = []
    for mask in foreground.cpu().numpy():
        labels, n = ndimage.label(mask)
        regions = [ndimage.binary_fill_holes(labels == k) for k in range(1, n + 1)]
        candidates.append(np.stack(regions) if regions else np.zeros((1, *mask.shape), bool))
    M = max(len(c) for c in candidates)
    padded = np.zeros((len(candidates), M, *foreground.shape[1:]), bool)
    for i, c in enumerate(candidates):
        padded[i, : len(c)] = c
    return torch.from_numpy(padded)


def unet_logits(model, images: Tensor) -> Tensor:
    """``(N, 1, H, W)`` a segmentation ``UNet2DModel``'s logits of ``(N, 3, H, W)`` images in
    [0, 1] (its inputs in [-1, 1], its time input fixed at 0): the one convention its training
    (``toy_world/segmenter.py``) and :class:`UNetSegmenter` share. A model whose
    ``sample_size`` is smaller than the images sees them downsampled (area) to it, and its logits
    are upsampled (bilinear) back, as SAM predicts masks at a quarter of its input and upsamples
    them."""
    t = torch.zeros(len(images), dtype=torch.long, device=images.device)
    size = int(getattr(model.config, "sample_size", 0) or 0)
    H, W = images.shape[-2:]
    if 0 < size < max(H, W):
        small = F.interpolate(images, size=(size, size), mode="area")
        logits = model(small * 2 - 1, t).sample
        return F.interpolate(logits, size=(H, W), mode="bilinear", align_corners=False)
    return model(images * 2 - 1, t).sample


class UNetSegmenter:
    """A binary segmentation U-Net (module docstring): the region of probable head holding the
    centre pixel. It needs no background: it judges what it sees."""

    needs_backgrounds = False

    def __init__(
        self, config: SegmenterConfig | None = None, device: torch.device | str = "cpu"
    ) -> None:
        from diffusers import UNet2DModel

        self.config = config or SegmenterConfig(kind="unet")
        self.device = torch.device(device)
        source = self.config.model
        check_model_folder(source, ("config.json",), "segmenter U-Net")
        model = load_component(
            source, "segmenter U-Net", lambda: UNet2DModel.from_pretrained(source)
        )
        if model.config.in_channels != 3 or model.config.out_channels != 1:
            raise ValueError(
                f"{source}: a segmenter U-Net maps RGB to one channel of logits; this one has "
                f"{model.config.in_channels} input and {model.config.out_channels} output channels"
            )
        self.model = model.to(self.device).eval().requires_grad_(False)
        #: the model's own image size: images of another size are resized to it and back
        self.size = int(model.config.sample_size)

    @torch.no_grad()
    def probabilities(self, images: Tensor) -> Tensor:
        """``(N, H, W)`` the head's probability per pixel of ``(N, 3, H, W)`` images in [0, 1]."""
        H, W = images.shape[-2:]
        x = images.to(self.device).float().clamp(0, 1)
        if (H, W) != (self.size, self.size):
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", antialias=True)
        logits = unet_logits(self.model, x)
        if (H, W) != (self.size, self.size):
            logits = F.interpolate(logits, size=(H, W), mode="bilinear", align_corners=False)
        return torch.sigmoid(logits[:, 0])

    @torch.no_grad()
    def __call__(
        self, images: Tensor, centre: Tensor, boxes: Tensor, backgrounds: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        head = self.probabilities(images) > self.config.probability
        masks, found = select_mask(region_candidates(head), centre.cpu())
        return masks.to(images.device), found.to(images.device)


class SelfieSegmenter:
    """MediaPipe's selfie segmentation in the detector's child process (module docstring): the
    region of probable person holding the centre pixel, SAM's background guard on the regions."""

    def __init__(self, config: SegmenterConfig | None = None, python=None) -> None:
        import weakref

        from ..landmarks.detector import FaceMeshDetector

        self.config = config or SegmenterConfig(kind="selfie")
        self.detector = FaceMeshDetector(python)
        weakref.finalize(self, self.detector.close)  # the child ends with the segmenter
        self.background_rejections: Tensor | None = None

    @property
    def needs_backgrounds(self) -> bool:
        return self.config.max_background_fraction < 1.0

    def probabilities(self, images: Tensor) -> Tensor:
        """``(N, H, W)`` the person's probability per pixel of ``(N, 3, H, W)`` images in [0, 1]."""
        pixels = (images.detach().float().clamp(0, 1).cpu() * 255 + 0.5).to(torch.uint8)
        return torch.stack(
            [torch.from_numpy(self.detector.person(p.permute(1, 2, 0).numpy())) for p in pixels]
        )

    @torch.no_grad()
    def __call__(
        self, images: Tensor, centre: Tensor, boxes: Tensor, backgrounds: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        _check_guard(self, backgrounds)
        candidates = region_candidates(self.probabilities(images) > self.config.probability)
        return _guarded_choice(self, candidates, images, centre, backgrounds)


def build_segmenter(config: SegmenterConfig, device: torch.device | str = "cpu") -> Segmenter:
    """The segmenter named by ``config.kind``."""
    if config.kind == "sam":
        return SamSegmenter(config, device)
    if config.kind == "unet":
        return UNetSegmenter(config, device)
    if config.kind == "selfie":
        return SelfieSegmenter(config)
    return BackgroundSegmenter(config)
