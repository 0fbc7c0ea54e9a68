"""Measures of a UV layout and its picture: per-face stretch, charts, texel coverage, the
layout's summary by region (``docs/uv_layout.md``'s table) and a drawing by region.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .mesh import connected_components, unique_edges
from .uv_maps import areas3, triangle_frames, uv_areas

__all__ = [
    "face_stretch",
    "chart_count",
    "coverage_count",
    "LayoutMeasures",
    "layout_measures",
    "draw_layout",
]


def face_stretch(
    points: np.ndarray, tri: np.ndarray, uv_tri: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-face stretch, normalised by the mean texel density of the faces given.

    Args:
        points: ``(N, 3)``; tri: ``(M, 3)``; uv_tri: ``(M, 3, 2)`` the UVs of each corner.
    Returns ``(anisotropy (M,), area_scale (M,), signed_det (M,))``: ``s1 / s2``, ``s1 s2``
    for the singular values of the Jacobian (3D triangle plane -> UV), and its determinant
    (negative: the triangle is flipped in UV).
    """
    local = triangle_frames(points[tri])
    P = np.stack([local[:, 1] - local[:, 0], local[:, 2] - local[:, 0]], 2)  # (M, 2, 2) columns
    Q = np.stack([uv_tri[:, 1] - uv_tri[:, 0], uv_tri[:, 2] - uv_tri[:, 0]], 2)
    ok = np.abs(np.linalg.det(P)) > 1e-30
    J = np.zeros_like(P)
    J[ok] = Q[ok] @ np.linalg.inv(P[ok])
    area = areas3(points[tri])
    det = np.linalg.det(J)
    density = (np.abs(det) * area).sum() / area.sum()
    sv = np.linalg.svd(J, compute_uv=False) / math.sqrt(density)
    aniso = sv[:, 0] / np.maximum(sv[:, 1], 1e-30)
    return aniso, sv[:, 0] * sv[:, 1], det / density


def chart_count(ft: np.ndarray, num_uvs: int) -> int:
    """Number of UV charts: groups of UV vertices connected by UV faces ``ft (F, 3)``."""
    labels = connected_components(ft, num_uvs)
    return len(np.unique(labels[np.unique(ft)]))


def _weighted_percentile(x: np.ndarray, w: np.ndarray, q: float) -> float:
    order = np.argsort(x, kind="stable")
    cum = np.cumsum(w[order]) / w.sum()
    return float(x[order][min(np.searchsorted(cum, q), len(x) - 1)])


def coverage_count(vt: np.ndarray, ft: np.ndarray, size: int = 1024) -> np.ndarray:
    """``(size, size)`` int: how many UV triangles cover each texel centre (strictly inside,
    so shared edges do not count twice). Overlapping charts show as counts above 1."""
    count = np.zeros((size, size), np.int32)
    tris = vt[ft] * size - 0.5  # texel centres at integer coordinates
    for t in tris:
        lo = np.maximum(np.floor(t.min(0)).astype(int), 0)
        hi = np.minimum(np.ceil(t.max(0)).astype(int), size - 1)
        if (hi < lo).any():
            continue
        xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        p = np.stack([xs, ys], -1).astype(np.float64)
        a, b, c = t
        d = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if abs(d) < 1e-12:
            continue
        l1 = ((b[0] - p[..., 0]) * (c[1] - p[..., 1]) - (b[1] - p[..., 1]) * (c[0] - p[..., 0])) / d
        l2 = ((c[0] - p[..., 0]) * (a[1] - p[..., 1]) - (c[1] - p[..., 1]) * (a[0] - p[..., 0])) / d
        inside = (l1 > 1e-9) & (l2 > 1e-9) & (1 - l1 - l2 > 1e-9)
        count[ys[inside], xs[inside]] += 1
    return count


@dataclasses.dataclass
class LayoutMeasures:
    """What :func:`layout_measures` finds; definitions in the module docstring."""

    charts: int
    seam_edges: int
    seam_edges_in_face: int  # seam edges with both ends in the face | forehead regions
    flipped: int
    in_unit_square: bool
    max_coverage: int  # most UV triangles over one texel centre (1 = no overlap)
    face_share_of_uv: float  # UV area of the face | forehead faces / all UV area
    face_share_of_square: float  # the same / the unit square
    uv_fill: float  # all UV area / the unit square
    anisotropy: dict[str, tuple[float, float, float]]  # region -> p50, p90, p99
    area_scale: dict[str, tuple[float, float, float]]  # region -> p10, p50, p90


def layout_measures(
    vertices: np.ndarray,
    faces: np.ndarray,
    vt: np.ndarray,
    ft: np.ndarray,
    regions: dict[str, np.ndarray],
    coverage_size: int = 1024,
) -> LayoutMeasures:
    """Measure a UV layout ``(vt (T, 2), ft (F, 3))`` of ``faces (F, 3)`` against
    ``regions`` (``face``, ``forehead``, ``eyeballs`` vertex masks)."""
    edges, face_edges, counts = unique_edges(faces)
    # per edge, the (face, slot) uses; a seam: the two faces disagree at an end of the edge
    slot_edge = face_edges.ravel()
    order = np.argsort(slot_edge, kind="stable")
    se = slot_edge[order]
    pair = se[1:] == se[:-1]
    a, b = order[:-1][pair], order[1:][pair]
    fa, sa, fb, sb = a // 3, a % 3, b // 3, b % 3
    seam = np.zeros(len(edges), bool)
    for shift in (0, 1):
        vertex = faces[fa, (sa + shift) % 3]
        uv_a = ft[fa, (sa + shift) % 3]
        uv_b = np.where(faces[fb, sb] == vertex, ft[fb, sb], ft[fb, (sb + 1) % 3])
        seam[se[:-1][pair]] |= np.any(vt[uv_a] != vt[uv_b], axis=1)
    face_v = regions["face"] | regions["forehead"]
    uv_tri = vt[ft]
    uv_area = np.abs(uv_areas(uv_tri))
    in_face = face_v[faces].all(axis=1)
    used = np.unique(ft)
    measured = ~regions["eyeballs"][faces].all(axis=1)
    aniso, area_scale, det = face_stretch(vertices, faces[measured], uv_tri[measured])
    w = areas3(vertices[faces[measured]])
    groups = {"head": np.ones(measured.sum(), bool), "face": in_face[measured]}
    return LayoutMeasures(
        charts=chart_count(ft, len(vt)),
        seam_edges=int(seam.sum()),
        seam_edges_in_face=int((seam & face_v[edges].all(axis=1)).sum()),
        flipped=int((uv_areas(uv_tri) <= 0).sum()),
        in_unit_square=bool(vt[used].min() >= 0 and vt[used].max() <= 1),
        max_coverage=int(coverage_count(vt, ft, coverage_size).max()),
        face_share_of_uv=float(uv_area[in_face].sum() / uv_area.sum()),
        face_share_of_square=float(uv_area[in_face].sum()),
        uv_fill=float(uv_area.sum()),
        anisotropy={
            k: tuple(_weighted_percentile(aniso[m], w[m], q) for q in (0.5, 0.9, 0.99))
            for k, m in groups.items()
        },
        area_scale={
            k: tuple(_weighted_percentile(area_scale[m], w[m], q) for q in (0.1, 0.5, 0.9))
            for k, m in groups.items()
        },
    )


def draw_layout(
    vt: np.ndarray,
    ft: np.ndarray,
    faces: np.ndarray,
    regions: dict[str, np.ndarray],
    path,
    size: int = 1024,
):
    """Draw the layout with PIL: triangles coloured by region, edges grey; ``v`` up."""
    from PIL import Image, ImageDraw

    colours = [
        ("eyeballs", (250, 250, 250)),
        ("face", (240, 170, 140)),
        ("forehead", (245, 205, 120)),
        ("neck", (170, 200, 160)),
        ("scalp", (150, 170, 220)),
    ]
    label = np.full((len(faces), 3), 205)
    for name, colour in colours[::-1]:
        if name in regions:
            label[regions[name][faces].all(axis=1)] = colour
    image = Image.new("RGB", (size, size), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    corners = np.stack([vt[ft][..., 0] * size, (1 - vt[ft][..., 1]) * size], -1)
    for tri, colour in zip(corners, label):
        draw.polygon(
            [tuple(p) for p in tri], fill=tuple(int(c) for c in colour), outline=(90, 90, 90)
        )
    draw.rectangle([0, 0, size - 1, size - 1], outline=(0, 0, 0))
    image.save(path)
    return path
