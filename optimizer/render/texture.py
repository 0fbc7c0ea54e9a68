"""Attribute interpolation and texture sampling on rasterised fragments.

Texture convention: ``texture`` is ``(B, C, h, w)`` with row 0 at the top; a UV ``(u, v)``
(OBJ convention, ``v`` up) lands at column ``u w - 0.5`` and row ``(1 - v) h - 0.5``, i.e.
texel ``(r, c)`` has its centre at ``u = (c + 0.5) / w``, ``v = 1 - (r + 0.5) / h``.
Sampling is bilinear (``grid_sample``, ``align_corners=False``, border padding) and
differentiable with respect to the texture and the UVs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..device import upload
from .rasterize import Fragments

__all__ = ["interpolate", "sample_texture", "downsample"]


def interpolate(values: Tensor, index_faces: Tensor, fragments: Fragments) -> Tensor:
    """Interpolate per-vertex (or per-corner) values over the image.

    Args:
        values: ``(N, C)`` or ``(B, N, C)`` values, indexed by ``index_faces``.
        index_faces: ``(F, 3)`` indices into ``values`` for the corners of each face
            (``faces`` for per-vertex values, ``uv_faces`` for UVs).
        fragments: from :func:`~optimizer.render.rasterize.rasterize`.

    Returns:
        ``(B, H, W, C)``, zero on background pixels.
    """
    B, H, W = fragments.face_id.shape
    if values.dim() == 2:
        values = values[None]
    values = values.expand(B, -1, -1)
    face = fragments.face_id.clamp(min=0)
    corner_index = upload(index_faces, face.device)[face]  # (B, H, W, 3)
    batch = torch.arange(B, device=face.device)[:, None, None, None]
    corners = values[batch, corner_index]  # (B, H, W, 3, C)
    out = (fragments.barycentric[..., None] * corners).sum(-2)
    return out * fragments.mask[..., None].to(out.dtype)


def sample_texture(texture: Tensor, uv: Tensor) -> Tensor:
    """Bilinear lookup: ``texture (B or 1, C, h, w)``, ``uv (B, H, W, 2)`` -> ``(B, C, H, W)``."""
    B = uv.shape[0]
    grid = torch.stack([2 * uv[..., 0] - 1, 1 - 2 * uv[..., 1]], -1).to(texture.dtype)
    return F.grid_sample(
        texture.expand(B, -1, -1, -1),
        grid,
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
    )


def downsample(image: Tensor, size: int | tuple[int, int]) -> Tensor:
    """Anti-aliased bilinear downsampling ``(B, C, H, W) -> (B, C, h, w)``.

    With ``antialias=True`` the bilinear (triangle) filter is widened to the scale factor,
    so every input pixel contributes: the point of rendering at 512 and downsampling to 64
    (the paper) is that gradients then reach every texel a pixel saw.
    """
    size = (size, size) if isinstance(size, int) else size
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    return F.interpolate(image, size=size, mode="bilinear", align_corners=False, antialias=True)
