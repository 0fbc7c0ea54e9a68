"""Soft silhouettes with PyTorch3D's semantics (SoftRasterizer), differentiable in the vertices.

For each pixel, the faces considered are those whose NDC bounding box grown by
``sqrt(blur_radius)`` contains the pixel centre and whose signed squared NDC distance ``d``
to the pixel is below ``blur_radius`` (``d < 0`` inside the triangle, ``d`` = squared
distance to the nearest edge outside); of those, the ``faces_per_pixel`` nearest in depth
are kept (depth taken at the triangle point nearest the pixel). Each contributes ``p = sigmoid(-d / sigma)`` and the silhouette is
``alpha = 1 - prod_k (1 - p_k)``. With ``blur_radius = ln(1 / 1e-4 - 1) sigma`` (the
default, the blur radius PyTorch3D's silhouette tutorials pair with ``SoftSilhouetteShader``),
a face's influence ends where ``p`` falls to 1e-4. The paper's settings (supplement,
Rasterization): sigma = 1e-4, 75 faces per pixel (its gamma = 1e-4 does not enter a
silhouette).
Distances are measured in NDC units as PyTorch3D does (square images: one unit is half the
image width).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from ..device import upload
from .camera import Camera
from .rasterize import (
    MAX_CANDIDATES,
    CandidateBudget,
    budget_candidates,
    face_candidates,
    perspective_correct,
    project,
    screen_barycentric,
)

__all__ = ["soft_silhouette", "blur_radius_for"]


#: above this many (face, pixel) pairs the soft silhouette checkpoints its chunks (~160 B of
#: autograd intermediates per pair: 1M pairs keep ~160 MB alive)
CHECKPOINT_PAIRS = 1 << 20


def blur_radius_for(sigma: float, epsilon: float = 1e-4) -> float:
    """Squared NDC distance at which ``sigmoid(-d / sigma)`` falls to ``epsilon``."""
    return math.log(1.0 / epsilon - 1.0) * sigma


def _squared_distance_to_segment(p: Tensor, a: Tensor, b: Tensor) -> Tensor:
    ab = b - a
    t = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp(min=1e-30)
    closest = a + t.clamp(0, 1)[..., None] * ab
    return ((p - closest) ** 2).sum(-1)


def _signed_squared_distance(corners_ndc: Tensor, point_ndc: Tensor, inside: Tensor) -> Tensor:
    a, b, c = corners_ndc.unbind(1)
    d = torch.minimum(
        torch.minimum(
            _squared_distance_to_segment(point_ndc, a, b),
            _squared_distance_to_segment(point_ndc, b, c),
        ),
        _squared_distance_to_segment(point_ndc, c, a),
    )
    return torch.where(inside, -d, d)


def soft_silhouette(
    vertices: Tensor,
    faces: Tensor,
    camera: Camera,
    image_size: tuple[int, int] | int,
    sigma: float = 1e-4,
    faces_per_pixel: int = 75,
    blur_radius: float | None = None,
    max_candidates: int = MAX_CANDIDATES // 2,
    budget: CandidateBudget | None = None,
) -> Tensor:
    """Soft silhouettes ``(B, H, W)`` in ``[0, 1]`` of ``(B, V, 3)`` vertices. ``blur_radius``
    defaults to :func:`blur_radius_for` ``(sigma)``. With a ``budget`` every size is fixed (no
    host-device sync): candidates that do not count go to a spare pixel instead of being removed.
    """
    H, W = (image_size, image_size) if isinstance(image_size, int) else image_size
    if blur_radius is None:
        blur_radius = blur_radius_for(sigma)
    screen, w = project(vertices, camera, H, W)
    B, F_ = screen.shape[0], faces.shape[0]
    faces = upload(faces, screen.device)
    # pixel -> NDC: x = 2 (col + 0.5) / W - 1, y = 1 - 2 (row + 0.5) / H (filled on the
    # device: a small host tensor copied there would make the host wait)
    scale, shift = screen.new_empty(2), screen.new_empty(2)
    scale[0], scale[1] = 2.0 / W, -2.0 / H
    shift[0], shift[1] = 1.0 / W - 1.0, 1.0 - 1.0 / H
    ndc = screen * scale + shift
    pad_px = math.sqrt(blur_radius) * max(W, H) / 2

    corners_px = screen.detach()[:, faces].reshape(B * F_, 3, 2)
    corner_w = w.detach()[:, faces].reshape(B * F_, 3)
    valid = (corner_w > camera.znear).all(1)

    def evaluate(face, row, col, corners_ndc, w3):
        point_px = torch.stack([col, row], -1).to(screen.dtype)
        point = point_px * scale + shift
        bary, area = screen_barycentric(corners_px[face].to(screen.dtype), point_px)
        inside = (bary > 0).all(-1)
        dist = _signed_squared_distance(corners_ndc, point, inside)
        # depth at the nearest point of the triangle (barycentrics clipped to it): extrapolating
        # the plane of a grazing triangle beyond its edges gives meaningless depths
        clipped = bary.clamp(min=0)
        _, depth = perspective_correct(clipped / clipped.sum(-1, keepdim=True).clamp(min=1e-12), w3)
        keep = (area != 0) & (inside | (dist < blur_radius)) & (depth > 0)
        return dist, depth, keep

    # pass 1 (no grad): which candidates survive, and the K nearest in depth per pixel
    chunks = []
    spare = B * H * W  # with a budget, pairs that do not count land on this extra pixel
    with torch.no_grad():
        ndc_flat = ndc.detach()[:, faces].reshape(B * F_, 3, 2)
        if budget is None:
            candidates = (
                (f, r, c, None)
                for f, r, c in face_candidates(
                    corners_px, valid, H, W, pad=pad_px, max_candidates=max_candidates
                )
            )
        else:
            candidates = budget_candidates(
                corners_px, valid, H, W, budget, pad=pad_px, max_candidates=max_candidates
            )
        for face, row, col, used in candidates:
            _, depth, keep = evaluate(face, row, col, ndc_flat[face], corner_w[face])
            pixel = (face // F_) * (H * W) + row * W + col
            if used is not None:
                keep = keep & used
                chunks.append(
                    (
                        face,
                        row,
                        col,
                        torch.where(keep, depth, torch.full_like(depth, math.inf)),
                        torch.where(keep, pixel, torch.full_like(pixel, spare)),
                    )
                )
            else:
                chunks.append((face[keep], row[keep], col[keep], depth[keep], pixel[keep]))
    if not chunks:
        return screen.new_zeros(B, H, W)
    face, row, col, depth, pixel = (torch.cat(x) for x in zip(*chunks))
    if faces_per_pixel > 0:
        nearest = nearest_in_depth(depth, pixel, faces_per_pixel)
        if budget is None:
            face, row, col, pixel = face[nearest], row[nearest], col[nearest], pixel[nearest]
        else:
            pixel = torch.where(nearest, pixel, torch.full_like(pixel, spare))

    # pass 2 (with grad): distances of the kept candidates, accumulated as log(1 - p)
    log_transparency = _accumulated_log_transparency(
        ndc,
        faces,
        F_,
        (face, row, col, pixel),
        scale,
        shift,
        corners_px,
        sigma,
        spare + 1,
        max_candidates,
    )
    return (1.0 - torch.exp(log_transparency[:spare])).reshape(B, H, W)


def nearest_in_depth(depth: Tensor, pixel: Tensor, k: int) -> Tensor:
    """``(N,)`` bool: which of N (pixel, depth) candidates are among the ``k`` nearest in depth at
    their pixel (sorted by depth, then stably by pixel: each candidate's rank within its pixel)."""
    order = torch.argsort(depth, stable=True)
    order = order[torch.argsort(pixel[order], stable=True)]
    sorted_pixel = pixel[order]
    first = torch.searchsorted(sorted_pixel, sorted_pixel, right=False)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(order), device=order.device) - first
    return rank < k


def _accumulated_log_transparency(
    ndc: Tensor,
    faces: Tensor,
    num_faces: int,
    pairs,
    scale: Tensor,
    shift: Tensor,
    corners_px: Tensor,
    sigma: float,
    pixels: int,
    step: int,
) -> Tensor:
    """``(pixels,)``: sum of ``log(1 - p)`` over the (face, row, col, pixel) ``pairs``, in chunks of
    ``step``. With many pairs each chunk is checkpointed: backward recomputes its distances
    instead of keeping every intermediate of millions of pairs alive (a 512 px silhouette stays
    within ~2 GB); below CHECKPOINT_PAIRS (the training loop's 64 px case) keeping them is cheaper."""
    face, row, col, pixel = pairs
    log_transparency = ndc.new_zeros(pixels)
    recompute = len(face) > CHECKPOINT_PAIRS
    for s in range(0, len(face), step):
        f, r, c, px = face[s : s + step], row[s : s + step], col[s : s + step], pixel[s : s + step]
        if ndc.requires_grad and recompute:
            log_p = checkpoint(
                _log_transparency,
                ndc,
                faces,
                num_faces,
                f,
                r,
                c,
                scale,
                shift,
                corners_px,
                sigma,
                use_reentrant=False,
            )
        else:
            log_p = _log_transparency(
                ndc, faces, num_faces, f, r, c, scale, shift, corners_px, sigma
            )
        log_transparency = log_transparency.index_add(0, px, log_p)
    return log_transparency


def _log_transparency(
    ndc: Tensor,
    faces: Tensor,
    num_faces: int,
    face: Tensor,
    row: Tensor,
    col: Tensor,
    scale: Tensor,
    shift: Tensor,
    corners_px: Tensor,
    sigma: float,
) -> Tensor:
    """``log(1 - p)`` of candidate pairs; ``face`` indexes the flattened ``(B * F)`` faces."""
    corners_ndc = ndc[(face // num_faces)[:, None], faces[face % num_faces]]  # (N, 3, 2)
    point_px = torch.stack([col, row], -1).to(ndc.dtype)
    bary, _ = screen_barycentric(corners_px[face].to(ndc.dtype), point_px)
    dist = _signed_squared_distance(corners_ndc, point_px * scale + shift, (bary > 0).all(-1))
    # log(1 - sigmoid(-d / sigma)) = logsigmoid(d / sigma), stable for large |d|
    return F.logsigmoid(dist / sigma)
