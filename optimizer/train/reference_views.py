"""The neutral avatar seen from fixed azimuths: decoded views for the reference masks
(segmented every ``schedule.mask_every`` iterations) and for the previews."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..atomic import atomic_write
from ..guidance.segment import SegmenterConfig, plausible_masks
from ..render import composite
from ..render.rasterize import project

__all__ = ["DecodedViews", "decoded_views", "segment_views", "preview_grid", "write_png"]


@dataclasses.dataclass
class DecodedViews:
    images: Tensor  # (N, 3, H, W) decoded renders in [0, 1]
    backgrounds: Tensor | None  # (N, 3, H, W) the decoded backgrounds alone (when asked for)
    centre: Tensor  # (N, 2) long: the head's centre pixel
    boxes: Tensor  # (N, 4) the avatar's bounding boxes at decoded size, padded 5 %
    coverage: Tensor  # (N, 1, h, w) the render's alpha at latent size


@torch.no_grad()
def decoded_views(
    avatar,
    renderer,
    decode: Callable[[Tensor], Tensor],
    to_latent: Callable[[Tensor], Tensor],
    azimuths: list[float],
    background_rgb: Tensor,
    decode_batch: int,
    decode_backgrounds: bool = True,
) -> DecodedViews:
    """The neutral avatar at ``azimuths`` (elevation 0) over ``background_rgb (N, 3, R, R)``,
    composited in latent space as in training and decoded (``decode_batch`` views at a time:
    the VAE decoder is memory-hungry)."""
    head = avatar.head
    cam = renderer.camera(azimuths, 0.0, device=background_rgb.device)
    rest = avatar.vertices().expand(len(azimuths), -1, -1)
    images, backgrounds, alphas = [], [], []
    for s in range(0, len(azimuths), decode_batch):
        part = slice(s, s + decode_batch)
        feats = renderer.features(
            rest[part], head.faces, head.uv_coords, head.uv_faces, avatar.texture, cam[part]
        )
        bg_latent = to_latent(background_rgb[part])
        images.append(decode(feats.image + (1 - feats.alpha) * bg_latent))
        if decode_backgrounds:
            backgrounds.append(decode(bg_latent))
        alphas.append(feats.alpha)
    images = torch.cat(images)
    size = images.shape[-1]
    screen, _ = project(rest, cam, size, size)
    centre_world = head.v_template.mean(0, keepdim=True)[None].expand(len(azimuths), -1, -1)
    centre, _ = project(centre_world, cam, size, size)
    lo, hi = screen.amin(1), screen.amax(1)
    pad = 0.05 * (hi - lo)
    boxes = torch.cat([lo - pad, hi + pad], 1).clamp(0, size - 1)
    return DecodedViews(
        images,
        torch.cat(backgrounds) if decode_backgrounds else None,
        centre[:, 0].round().long(),
        boxes,
        torch.cat(alphas),
    )


def segment_views(
    segmenter,
    views: DecodedViews,
    config: SegmenterConfig,
    fallback: Callable[[], Tensor] | None = None,
) -> tuple[Tensor, int, int, int]:
    """Reference masks ``(N, H, W)`` of decoded views; how many views fell back because the
    segmenter found no mask containing the centre pixel, or an implausible one
    (``segment.max_frame_fraction`` / ``max_coverage_ratio``): no signal rather than a wrong
    one, so that ``L_seg`` neither grows nor trims the geometry there; and how many candidate
    masks the segmenter's background guard rejected (its ``background_rejections``, 0 for a
    segmenter without one). A view that falls back takes ``fallback()``'s mask (``(N, H, W)``,
    made only when one is needed): the trainer's is the avatar's own soft silhouette as the loss
    sees it, which holds the surface where it is; without one, the render's hard coverage (a
    soft silhouette is fatter than it, so against it L_seg pulls the outline in)."""
    masks, found = segmenter(views.images, views.centre, views.boxes, views.backgrounds)
    rejected = getattr(segmenter, "background_rejections", None)
    rejected = int(rejected.sum()) if rejected is not None else 0
    coverage = (
        torch.nn.functional.interpolate(views.coverage, size=masks.shape[-2:], mode="bilinear")[
            :, 0
        ]
        > 0.5
    )
    plausible = plausible_masks(masks, coverage, config)
    usable = found & plausible
    if bool(usable.all()):
        return masks, 0, 0, rejected
    fill = coverage if fallback is None else fallback()
    masks = torch.where(usable[:, None, None], masks.to(fill.dtype), fill)
    return masks, int((~found).sum()), int((found & ~plausible).sum()), rejected


@torch.no_grad()
def preview_grid(
    avatar, renderer, decode, to_latent, decode_batch: int, device: torch.device
) -> np.ndarray:
    """``(H, W, 3)`` uint8: decoded views at -30, 0 and 30 degrees (top) and the textureless
    views (bottom), over grey."""
    azimuths = [-30.0, 0.0, 30.0]
    grey = torch.full((3, 3, renderer.size, renderer.size), 0.5, device=device)
    images = decoded_views(
        avatar, renderer, decode, to_latent, azimuths, grey, decode_batch, decode_backgrounds=False
    ).images
    cam = renderer.camera(azimuths, 0.0, device=device)
    rest = avatar.vertices().expand(3, -1, -1)
    shade = renderer.shading(rest, avatar.head.faces, cam, size=images.shape[-1])
    shaded = composite(shade.image, shade.alpha, grey[:, :, : images.shape[-2], : images.shape[-1]])
    rows = [torch.cat(list(images), dim=2), torch.cat(list(shaded), dim=2)]
    grid = torch.cat(rows, dim=1).clamp(0, 1)
    return (grid.permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)


def write_png(path: Path, image: np.ndarray) -> Path:
    """``image (H, W, 3)`` uint8 as a PNG at ``path``, atomically."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as fh:
        Image.fromarray(image).save(fh, format="PNG")
    return path
