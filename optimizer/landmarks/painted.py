"""A face painted from its own landmark embedding, for the detector to read what bare geometry
does not show.

MediaPipe's face mesh finds a face on a textureless render of a head, but it places the lips,
the eyelids and the irises by the shading alone: on the stand-in's textureless renders it saw no
mouth opening and no gaze. A face painted where the embedding says its features are gives it
something to read: skin; the lips (inside the outer lip line) red and the mouth's inside (inside
the inner lip line) dark; the brows dark; the eyeballs white with a dark iris and pupil facing
+Z. The paint is per vertex, on the neutral mesh, so that it moves with the mesh when the head is
posed: a render of a smile shows painted lips where the smile put them.
"""

from __future__ import annotations

import numpy as np
import torch

from diffhead_formats.face_mesh import CONNECTIONS

from ..render.renderer import RenderConfig, Renderer
from ..render.texture import interpolate

__all__ = ["paint_face", "painted_views", "SKIN", "LIPS", "MOUTH", "BROW", "SCLERA", "IRIS"]

SKIN = (0.80, 0.62, 0.52)
LIPS = (0.62, 0.22, 0.24)
MOUTH = (0.12, 0.04, 0.05)
BROW = (0.22, 0.15, 0.10)
SCLERA = (0.92, 0.92, 0.90)
IRIS = (0.25, 0.16, 0.09)
PUPIL = (0.03, 0.03, 0.03)


def _loop(part: str, first: int, last: int) -> list[int]:
    """A closed outline of ``part``'s contour: its two chains from ``first`` to ``last``, the
    second reversed (MediaPipe's lip and brow contours are each two such chains)."""
    edges = CONNECTIONS[part]
    chains, chain = [], [edges[0][0]]
    for a, b in edges:
        if a != chain[-1]:
            chains.append(chain)
            chain = [a]
        chain.append(b)
    chains.append(chain)
    found = [c for c in chains if c[0] == first and c[-1] == last]
    return found[0] + found[1][::-1][1:-1]


def _inside(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test of ``points (N, 2)`` against ``polygon (K, 2)``."""
    x, y = points[:, 0:1], points[:, 1:2]
    ax, ay = polygon[:, 0], polygon[:, 1]
    bx, by = np.roll(ax, -1), np.roll(ay, -1)
    crosses = (ay > y) != (by > y)
    at = ax + (y - ay) * (bx - ax) / np.where(by == ay, 1e-12, by - ay)
    return (crosses & (x < at)).sum(1) % 2 == 1


def paint_face(vertices: np.ndarray, embedding, regions: dict | None = None) -> np.ndarray:
    """``(V, 3)`` per-vertex albedo of the neutral mesh ``vertices (V, 3)`` (module docstring).
    ``embedding``: a :class:`~optimizer.landmarks.LandmarkEmbedding` on these vertices;
    ``regions``: ``left_eyeball`` / ``right_eyeball`` vertex masks (``head.regions``), or None."""
    v = np.asarray(vertices, np.float64)
    points = np.einsum("lkc,lk->lc", v[embedding.vertices], embedding.barycentric)
    where = {int(m): points[i] for i, m in enumerate(embedding.mediapipe)}
    colour = np.tile(np.asarray(SKIN), (len(v), 1))
    front = v[:, 2] > np.median(v[:, 2])  # the face's side of the head (outlines in x, y)

    def paint(outline: list[int], rgb, depth: float) -> None:
        known = [where[m] for m in outline if m in where]
        if len(known) < 3:
            return
        polygon = np.asarray(known)
        near = front & (v[:, 2] > polygon[:, 2].min() - depth)
        inside = near & _inside(v[:, :2], polygon[:, :2])
        colour[inside] = rgb

    paint(_loop("lips", 61, 291), LIPS, 0.012)
    paint(_loop("lips", 78, 308), MOUTH, 0.012)
    paint(_brow("right_eyebrow"), BROW, 0.012)
    paint(_brow("left_eyebrow"), BROW, 0.012)
    for side in ("left_eyeball", "right_eyeball"):
        mask = None if regions is None else regions.get(side)
        if mask is None or not np.any(mask):
            continue
        eye = v[mask]
        centre = eye.mean(0)
        radius = np.linalg.norm(eye - centre, axis=1)
        facing = (eye[:, 2] - centre[2]) / np.maximum(radius, 1e-9)
        colour[mask] = np.where(
            facing[:, None] > 0.97, PUPIL, np.where(facing[:, None] > 0.85, IRIS, SCLERA)
        )
    return colour


def _brow(part: str) -> list[int]:
    """A brow's outline: MediaPipe draws each as an upper and a lower chain of five points."""
    edges = CONNECTIONS[part]
    upper = [edges[0][0]] + [b for _, b in edges[:4]]
    lower = [edges[4][0]] + [b for _, b in edges[4:]]
    return upper + lower[::-1]


@torch.no_grad()
def painted_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    albedo: np.ndarray,
    views,
    size: int = 512,
    background: float = 1.0,
) -> np.ndarray:
    """``(N, size, size, 3)`` uint8 renders of posed ``vertices (V, 3)`` with per-vertex
    ``albedo (V, 3)``, Lambert-lit from the camera, over grey ``background``, from ``views``
    ``[(azimuth, elevation), ...]`` degrees on the optimiser's orbit (0.7 m, 30 degrees)."""
    renderer = Renderer(RenderConfig(render_size=size, latent_size=size))
    n = len(views)
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)[None].expand(n, -1, -1)
    f = torch.as_tensor(np.asarray(faces, np.int64))
    camera = renderer.camera([float(a) for a, _ in views], [float(e) for _, e in views])
    fragments = renderer.rasterize(v, f, camera, size=size)
    shaded = renderer.shading(
        v, f, camera, fragments=fragments, size=size, light_follows_camera=True
    )
    colour = interpolate(torch.as_tensor(albedo, dtype=torch.float32), f, fragments)
    # the shading's grey albedo divided out, the painted one in (shading = albedo * light)
    grey = shaded.image / max(float(renderer.config.shading.albedo), 1e-6)
    image = grey * colour.permute(0, 3, 1, 2) + background * (1 - shaded.alpha)
    return (image.permute(0, 2, 3, 1).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
