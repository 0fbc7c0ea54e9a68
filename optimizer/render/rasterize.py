"""Hard rasterisation in pure PyTorch (CPU and CUDA), vectorised over (face, pixel) pairs.

Every face is projected, its screen bounding box enumerated as candidate pixels, and each
candidate tested with edge functions; a z-buffer keeps the nearest face per pixel with one
``scatter_reduce(amin)`` over a packed ``(depth bits, face id)`` key, so ties break towards
the lower face id and the result does not depend on the order of work. Candidates are
processed in chunks of at most ``max_candidates`` pairs so that memory stays bounded
(a 512 x 512 render of a 32k-face head needs a few hundred MB).

The number of candidates depends on the geometry. Without a budget the chunks are sized to
it exactly, which means reading counts on the host (a sync on a GPU); with a
:class:`CandidateBudget` every tensor has a fixed size, sized once, and the loop never waits.

Only the winners' barycentrics are recomputed with autograd: they are differentiable with
respect to the vertices (as PyTorch3D's), while face ids and the z-test are not.
Faces with a vertex closer than ``znear`` are culled (no clipping); there is no back-face
culling.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import torch
from torch import Tensor

from ..device import upload
from .camera import Camera

__all__ = [
    "Fragments",
    "rasterize",
    "project",
    "face_candidates",
    "budget_candidates",
    "CandidateBudget",
]

#: default bound on (face, pixel) pairs processed at once
MAX_CANDIDATES = 1 << 22


@dataclasses.dataclass
class Fragments:
    """Per-pixel rasterisation results for ``B`` images of ``H x W`` pixels."""

    face_id: Tensor  # (B, H, W) long, -1 where no face covers the pixel centre
    barycentric: Tensor  # (B, H, W, 3) perspective-correct, zero on background
    depth: Tensor  # (B, H, W) eye-space depth (distance along the view axis), -1 on background

    @property
    def mask(self) -> Tensor:
        """``(B, H, W)`` bool: covered pixels."""
        return self.face_id >= 0


def project(vertices: Tensor, camera: Camera, height: int, width: int) -> tuple[Tensor, Tensor]:
    """Screen positions and depths of vertices.

    Args:
        vertices: ``(B, V, 3)`` world positions (``(V, 3)`` or ``B = 1`` broadcast to the cameras).

    Returns:
        ``screen (B, V, 2)`` as continuous (column, row) pixel coordinates, pixel centres at
        integers, and ``w (B, V)`` the eye-space depth (clip w).
    """
    if vertices.dim() == 2:
        vertices = vertices[None]
    B = max(vertices.shape[0], camera.batch_size)
    vertices = vertices.expand(B, -1, -1)
    M = camera.full_matrix.to(vertices.dtype).expand(B, 4, 4)
    clip = vertices @ M[:, :3, :3].transpose(1, 2) + M[:, None, :3, 3]
    w = vertices @ M[:, 3, :3, None] + M[:, None, 3, 3:]
    w = w[..., 0]
    ndc = clip[..., :2] / w[..., None]
    col = (ndc[..., 0] + 1) * (width / 2) - 0.5
    row = (1 - ndc[..., 1]) * (height / 2) - 0.5
    return torch.stack([col, row], -1), w


def _boxes(corners: Tensor, valid: Tensor, height: int, width: int, pad: float):
    """First column and row, box width and pixel count ``(N,)`` of each face's clipped,
    ``pad``-grown screen bounding box (count 0: invalid or off screen)."""
    lo = corners.amin(1) - pad
    hi = corners.amax(1) + pad
    c0 = torch.ceil(lo[:, 0]).clamp(0, width - 1).long()
    c1 = torch.floor(hi[:, 0]).clamp(-1, width - 1).long()
    r0 = torch.ceil(lo[:, 1]).clamp(0, height - 1).long()
    r1 = torch.floor(hi[:, 1]).clamp(-1, height - 1).long()
    inside = (
        valid
        & (hi[:, 0] >= 0)
        & (lo[:, 0] <= width - 1)
        & (hi[:, 1] >= 0)
        & (lo[:, 1] <= height - 1)
    )
    box_w = (c1 - c0 + 1).clamp(min=0)
    box_h = (r1 - r0 + 1).clamp(min=0)
    counts = torch.where(inside, box_w * box_h, torch.zeros_like(box_w))
    return c0, r0, box_w, counts


def face_candidates(
    corners: Tensor,
    valid: Tensor,
    height: int,
    width: int,
    pad: float = 0.0,
    max_candidates: int = MAX_CANDIDATES,
) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
    """Enumerate the pixels in each face's (padded) screen bounding box, in chunks.

    Args:
        corners: ``(N, 3, 2)`` screen (column, row) corners of ``N`` faces.
        valid: ``(N,)`` bool, faces to consider.
        pad: pixels added on every side of the bounding box.

    Yields:
        ``(face, row, col)`` long tensors of equal length: candidate pairs. Their number
        depends on the data, so the host reads it (a sync on a GPU); see
        :func:`budget_candidates` for fixed sizes.
    """
    c0, r0, box_w, counts = _boxes(corners, valid, height, width, pad)
    faces = torch.nonzero(counts > 0)[:, 0]
    if len(faces) == 0:
        return
    counts = counts[faces]
    ends = torch.cumsum(counts, 0)
    start = 0
    while start < len(faces):
        # the longest run of faces whose candidates fit the budget (at least one face)
        done = int(ends[start - 1]) if start else 0
        stop = max(start + 1, int(torch.searchsorted(ends, done + max_candidates, right=True)))
        f = faces[start:stop]
        n = counts[start:stop]
        face = torch.repeat_interleave(f, n)
        offsets = torch.cumsum(n, 0) - n
        local = torch.arange(int(n.sum()), device=corners.device) - torch.repeat_interleave(
            offsets, n
        )
        w = box_w[face]
        yield face, r0[face] + local // w, c0[face] + local % w
        start = stop


class CandidateBudget:
    """A fixed number of (face, pixel) candidate pairs per rasterisation, so that no tensor
    size depends on the data and the host never waits for the GPU (the training loop).

    The first call counts its pairs exactly (one sync) and sizes the budget at ``headroom``
    times that; later calls only record, on the device, the largest count they needed. A
    call with more pairs than the budget drops the excess (its image misses faces): whoever
    reads :attr:`needed` (the training loop, with its losses) compares it with
    :attr:`pairs`, discards what was rendered since, and calls :meth:`grow`.
    """

    def __init__(self, headroom: float = 1.5, granule: int = 1 << 14) -> None:
        self.headroom = headroom
        self.granule = granule
        self.pairs: int | None = None
        self.needed: Tensor | None = None  # device int64: the most pairs a call needed since reset

    def _round(self, n: float) -> int:
        return max(self.granule, math.ceil(n / self.granule) * self.granule)

    def size_for(self, total: Tensor) -> int:
        """The budget for a call that needs ``total`` (a device scalar) pairs."""
        if self.pairs is None:
            self.pairs = self._round(int(total) * self.headroom)  # the one sync, at the first call
        self.needed = total if self.needed is None else torch.maximum(self.needed, total)
        return self.pairs

    def grow(self, needed: int) -> None:
        """Resize for ``needed`` pairs (read by the caller) and forget the recorded maximum."""
        self.pairs = max(self.pairs or 0, self._round(needed * self.headroom))
        self.needed = None


def budget_candidates(
    corners: Tensor,
    valid: Tensor,
    height: int,
    width: int,
    budget: CandidateBudget,
    pad: float = 0.0,
    max_candidates: int = MAX_CANDIDATES,
) -> Iterator[tuple[Tensor, Tensor, Tensor, Tensor]]:
    """:func:`face_candidates` with sizes fixed by ``budget``: chunks of at most
    ``max_candidates`` pairs covering ``budget.pairs`` in all; the pair with index ``j`` goes
    to the face whose running count passes ``j`` (a sorted search, no data-dependent shape).

    Yields:
        ``(face, row, col, used)``: ``used`` is False for pairs past the real count, whose
        face, row and column are valid indices of no meaning.
    """
    c0, r0, box_w, counts = _boxes(corners, valid, height, width, pad)
    ends = torch.cumsum(counts, 0)
    pairs = budget.size_for(ends[-1])
    last = len(counts) - 1
    for start in range(0, pairs, max_candidates):
        j = torch.arange(start, min(start + max_candidates, pairs), device=corners.device)
        face = torch.searchsorted(ends, j, right=True).clamp(max=last)
        used = j < ends[-1]
        local = j - (ends[face] - counts[face])
        w = box_w[face].clamp(min=1)
        row = (r0[face] + local // w).clamp(0, height - 1)
        col = (c0[face] + local % w).clamp(0, width - 1)
        yield face, row, col, used


def _edge(a: Tensor, b: Tensor, p: Tensor) -> Tensor:
    # twice the signed area of (a, b, p); positive when p is left of a->b in (col, row) space
    return (b[..., 0] - a[..., 0]) * (p[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        p[..., 0] - a[..., 0]
    )


def screen_barycentric(corners: Tensor, point: Tensor) -> tuple[Tensor, Tensor]:
    """Screen-space barycentrics ``(N, 3)`` of points ``(N, 2)`` in triangles ``(N, 3, 2)``,
    and the doubled signed areas ``(N,)``."""
    a, b, c = corners.unbind(1)
    area = _edge(a, b, c)
    safe = torch.where(area == 0, torch.ones_like(area), area)
    bary = (
        torch.stack([_edge(b, c, point), _edge(c, a, point), _edge(a, b, point)], -1)
        / safe[:, None]
    )
    return bary, area


def perspective_correct(bary: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Perspective-correct barycentrics ``(N, 3)`` and depth ``(N,)`` from screen ones and the
    corners' eye depths ``w (N, 3)``: ``b_i' = (b_i / w_i) / sum_j (b_j / w_j)``."""
    q = bary / w
    s = q.sum(-1, keepdim=True)
    return q / s, 1.0 / s[..., 0]


def rasterize(
    vertices: Tensor,
    faces: Tensor,
    camera: Camera,
    image_size: tuple[int, int] | int,
    max_candidates: int = MAX_CANDIDATES,
    budget: CandidateBudget | None = None,
) -> Fragments:
    """Rasterise ``(B, V, 3)`` vertices with ``(F, 3)`` faces for ``B`` cameras.

    Pixel centres are tested (see ``camera.py`` for their NDC positions); a pixel exactly on
    a shared edge goes to the nearer face, then the lower face id. With a ``budget`` every
    size is fixed (no host-device sync); the result is the same as without, bit for bit,
    unless the budget overflows.
    """
    H, W = (image_size, image_size) if isinstance(image_size, int) else image_size
    screen, w = project(vertices, camera, H, W)
    B, F = screen.shape[0], faces.shape[0]
    faces = upload(faces, screen.device)
    empty = torch.iinfo(torch.int64).max
    with torch.no_grad():
        corners = screen.detach()[:, faces].reshape(B * F, 3, 2)
        corner_w = w.detach()[:, faces].reshape(B * F, 3)
        valid = (corner_w > camera.znear).all(1)
        zbuf = torch.full((B * H * W,), empty, dtype=torch.int64, device=screen.device)
        if budget is None:
            chunks = (
                (f, r, c, None)
                for f, r, c in face_candidates(corners, valid, H, W, max_candidates=max_candidates)
            )
        else:
            chunks = budget_candidates(corners, valid, H, W, budget, max_candidates=max_candidates)
        for face, row, col, used in chunks:
            point = torch.stack([col, row], -1).to(corners.dtype)
            bary, area = screen_barycentric(corners[face], point)
            hit = (bary >= 0).all(-1) & (area != 0)
            if used is None:
                face, row, col, bary = face[hit], row[hit], col[hit], bary[hit]
            else:
                hit = hit & used
            _, depth = perspective_correct(bary, corner_w[face])
            pixel = (face // F) * (H * W) + row * W + col
            # positive float32 bit patterns sort like the floats: pack (depth, face) in one int64
            key = (depth.float().view(torch.int32).long() << 32) | (face % F)
            if used is not None:
                key = torch.where(hit, key, torch.full_like(key, empty))
            zbuf.scatter_reduce_(0, pixel, key, reduce="amin")
        covered = zbuf != empty
        face_id = torch.where(covered, zbuf & 0xFFFFFFFF, torch.full_like(zbuf, -1))
    if budget is None:
        return _winners_sparse(screen, w, faces, face_id, covered, B, H, W)
    return _winners_dense(screen, w, faces, face_id, covered, B, H, W)


def _winners_sparse(screen, w, faces, face_id, covered, B, H, W) -> Fragments:
    """Barycentrics and depth of the covered pixels only, differentiable in the vertices."""
    pix = torch.nonzero(covered)[:, 0]
    b = pix // (H * W)
    row = (pix % (H * W)) // W
    col = pix % W
    f = face_id[pix]
    win_corners = screen[b[:, None], faces[f]]  # (N, 3, 2)
    win_w = w[b[:, None], faces[f]]  # (N, 3)
    point = torch.stack([col, row], -1).to(screen.dtype)
    bary, _ = screen_barycentric(win_corners, point)
    bary, depth = perspective_correct(bary, win_w)
    bary_img = screen.new_zeros(B * H * W, 3).index_put((pix,), bary)
    depth_img = screen.new_full((B * H * W,), -1.0).index_put((pix,), depth)
    return Fragments(
        face_id.reshape(B, H, W), bary_img.reshape(B, H, W, 3), depth_img.reshape(B, H, W)
    )


def _winners_dense(screen, w, faces, face_id, covered, B, H, W) -> Fragments:
    """:func:`_winners_sparse` computed for every pixel (fixed sizes). Background pixels see
    a unit triangle with unit depths instead of a face, so that nothing non-finite reaches
    the gradient through the discarded branch."""
    pix = torch.arange(B * H * W, device=screen.device)
    b = pix // (H * W)
    row = (pix % (H * W)) // W
    col = pix % W
    corner_index = faces[face_id.clamp(min=0)]  # (BHW, 3)
    point = torch.stack([col, row], -1).to(screen.dtype)
    unit = screen.new_zeros(3, 2)
    unit[1, 0] = unit[2, 1] = 1.0
    hit = covered[:, None]
    win_corners = torch.where(hit[..., None], screen[b[:, None], corner_index], unit)
    win_w = torch.where(hit, w[b[:, None], corner_index], torch.ones_like(point[:, :1]))
    point = torch.where(hit, point, torch.full_like(point, 0.25))
    bary, _ = screen_barycentric(win_corners, point)
    bary, depth = perspective_correct(bary, win_w)
    bary_img = torch.where(hit, bary, torch.zeros_like(bary))
    depth_img = torch.where(covered, depth, torch.full_like(depth, -1.0))
    return Fragments(
        face_id.reshape(B, H, W), bary_img.reshape(B, H, W, 3), depth_img.reshape(B, H, W)
    )
