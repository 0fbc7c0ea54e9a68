"""Baking the latent texture into an RGB UV texture that looks like the decoded renders.

Blender cannot run the VAE decoder, so the bundle carries an RGB texture: the avatar is
rendered from many views (neutral expression and pose), each latent render decoded to RGB by
the VAE exactly as in training (512 px features -> 64 px latents -> 512 px RGB), and every
covered pixel back-projected into the UV map at its interpolated UV, weighted by how
squarely the surface faces the camera (and away from silhouette edges). Texels no pixel
reached, including the gutter around UV charts, are filled by pull-push (averages from
coarser mip levels), which pads the seams. ``bake_agreement`` measures how well a render of
the baked texture matches the decoded images (PSNR on covered pixels).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..render import Renderer, interpolate, sample_texture
from ..render.shading import vertex_normals

__all__ = ["bake_texture", "pull_push", "bake_agreement"]


def pull_push(values: Tensor, weights: Tensor) -> Tensor:
    """Fill texels of zero weight: ``values (C, H, W)``, ``weights (H, W)`` -> ``(C, H, W)``."""
    levels = [(values * weights, weights)]
    while min(levels[-1][1].shape) > 1:
        v, w = levels[-1]
        levels.append(
            (
                F.avg_pool2d(v[None], 2, ceil_mode=True)[0],
                F.avg_pool2d(w[None, None], 2, ceil_mode=True)[0, 0],
            )
        )
    filled = levels[-1][0] / levels[-1][1].clamp(min=1e-12)
    for v, w in reversed(levels[:-1]):
        up = F.interpolate(filled[None], size=w.shape, mode="bilinear", align_corners=False)[0]
        own = v / w.clamp(min=1e-12)
        filled = torch.where(w[None] > 0, own, up)
    return filled


def _views(azimuths, elevations):
    return [(a, e) for e in elevations for a in azimuths]


@torch.no_grad()
def decoded_views(
    avatar,
    renderer: Renderer,
    decode: Callable[[Tensor], Tensor],
    azimuths,
    elevations,
    batch: int = 4,
):
    """Yield ``(camera, decoded RGB (B, 3, H, W), fragments)`` for the bake views."""
    device = avatar.texture.device
    vertices = avatar.vertices()
    head = avatar.head
    views = _views(azimuths, elevations)
    for s in range(0, len(views), batch):
        az, el = zip(*views[s : s + batch])
        cam = renderer.camera(list(az), list(el), device=device)
        out = renderer.features(
            vertices.expand(len(az), -1, -1),
            head.faces,
            head.uv_coords,
            head.uv_faces,
            avatar.texture,
            cam,
        )
        yield cam, decode(out.image), out.fragments, vertices


@torch.no_grad()
def bake_texture(
    avatar,
    renderer: Renderer,
    decode: Callable[[Tensor], Tensor],
    size: int,
    azimuths=(-90, -60, -30, 0, 30, 60, 90, 180),
    elevations=(-20, 0, 25),
) -> np.ndarray:
    """``(size, size, 3)`` uint8 RGB texture (row 0 = top = v 1) from decoded renders."""
    head = avatar.head
    device = avatar.texture.device
    total = torch.zeros(3, size * size, device=device)
    weight = torch.zeros(size * size, device=device)
    for cam, rgb, frags, vertices in decoded_views(avatar, renderer, decode, azimuths, elevations):
        H, W = frags.face_id.shape[1:]
        if rgb.shape[-2:] != (H, W):
            rgb = F.interpolate(rgb, size=(H, W), mode="bilinear", align_corners=False)
        uv = interpolate(head.uv_coords, head.uv_faces, frags)  # (B, H, W, 2)
        normals = F.normalize(
            interpolate(vertex_normals(vertices, head.faces)[0], head.faces, frags), dim=-1
        )
        world = interpolate(vertices[0], head.faces, frags)
        to_camera = F.normalize(cam.position[:, None, None, :] - world, dim=-1)
        facing = (normals * to_camera).sum(-1).clamp(min=0)
        # stay off silhouette edges, where the decoder mixes in the background
        inner = -F.max_pool2d(-frags.mask[:, None].float(), 5, 1, 2)[:, 0] > 0
        w = facing**2 * inner
        keep = w > 0
        col = (uv[..., 0] * size).floor().clamp(0, size - 1).long()
        row = ((1 - uv[..., 1]) * size).floor().clamp(0, size - 1).long()
        texel = (row * size + col)[keep]
        total.index_add_(1, texel, (rgb.permute(1, 0, 2, 3)[:, keep] * w[keep]))
        weight.index_add_(0, texel, w[keep])
    filled = pull_push(
        total.reshape(3, size, size) / weight.clamp(min=1e-12).reshape(size, size),
        weight.reshape(size, size),
    )
    return (filled.clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)


@torch.no_grad()
def bake_agreement(
    avatar,
    renderer: Renderer,
    decode: Callable[[Tensor], Tensor],
    texture_rgb: np.ndarray,
    azimuths,
    elevations,
) -> float:
    """PSNR (dB) between renders of the baked RGB texture and the decoded latent renders,
    over covered pixels away from the silhouette edge."""
    head = avatar.head
    tex = (
        torch.as_tensor(texture_rgb, device=avatar.texture.device).permute(2, 0, 1)[None].float()
        / 255
    )
    se, n = 0.0, 0
    for _, rgb, frags, _ in decoded_views(avatar, renderer, decode, azimuths, elevations):
        H, W = frags.face_id.shape[1:]
        if rgb.shape[-2:] != (H, W):
            rgb = F.interpolate(rgb, size=(H, W), mode="bilinear", align_corners=False)
        baked = sample_texture(tex, interpolate(head.uv_coords, head.uv_faces, frags))
        inner = (-F.max_pool2d(-frags.mask[:, None].float(), 5, 1, 2)[:, 0] > 0)[:, None].expand_as(
            rgb
        )
        se += float(((baked - rgb) ** 2)[inner].sum())
        n += int(inner.sum())
    mse = se / max(n, 1)
    return 10 * math.log10(1.0 / max(mse, 1e-12))
