"""Landmarks as the picture a MediaPipe-face ControlNet was trained on.

The annotator of the LAION-Face ControlNet (``CrucibleAI/ControlNetMediaPipeFace``) draws,
on black, MediaPipe face-mesh contours (face oval, eyes, eyebrows, lips) as 2-pixel lines at
512 x 512 and the two iris centres as 4 x 4 squares, each part in its own colour. Those colours
are written for OpenCV's BGR order and the image is flipped to RGB at the end, so the RGB
colours below are its tuples reversed. The contour tables are MediaPipe's
(``face_mesh_connections.py``); a segment is drawn when the embedding covers both of its end
points and both are visible. The public FLAME embedding has no face-oval points, so the oval
is not drawn (the eyes, brows, lips and pupils are).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from diffhead_formats.face_mesh import CONNECTIONS

from ..render.camera import Camera
from ..render.rasterize import Fragments, project
from .embedding import LEFT_PUPIL, RIGHT_PUPIL, interpolate_points

__all__ = [
    "CONNECTIONS",
    "COLOURS",
    "PUPIL_COLOURS",
    "project_landmarks",
    "segments",
    "Drawing",
    "draw_annotation",
    "LandmarkAnnotator",
]


#: RGB colour of each part (the annotator's BGR tuples reversed)
COLOURS: dict[str, tuple[int, int, int]] = {
    "face_oval": (10, 200, 10),
    "left_eye": (10, 200, 180),
    "left_eyebrow": (10, 220, 180),
    "right_eye": (180, 200, 10),
    "right_eyebrow": (180, 220, 10),
    "lips": (10, 180, 10),
}
PUPIL_COLOURS: dict[int, tuple[int, int, int]] = {
    RIGHT_PUPIL: (250, 200, 10),
    LEFT_PUPIL: (10, 200, 250),
}
#: the annotator's line width and pupil half-width, in pixels at 512 x 512
LINE_WIDTH, PUPIL_HALF_WIDTH, REFERENCE_SIZE = 2.0, 2.0, 512


def project_landmarks(
    points: Tensor,
    camera: Camera,
    size: int,
    fragments: Fragments | None = None,
    tolerance: float = 0.004,
) -> tuple[Tensor, Tensor]:
    """Screen positions of ``(B, L, 3)`` landmarks and which are seen.

    Returns ``screen (B, L, 2)`` (column, row; pixel centres at integers, as the rasteriser)
    and ``visible (B, L)`` bool: inside the image, in front of the camera, and, given the
    mesh's ``fragments`` rendered at ``size``, not behind the surface at their pixel by more
    than ``tolerance`` metres of eye-space depth (a landmark on the coarse triangle lies
    within the subdivided surface's offsets of it, a few millimetres at most)."""
    screen, w = project(points, camera, size, size)
    col, row = screen[..., 0].round().long(), screen[..., 1].round().long()
    inside = (col >= 0) & (col < size) & (row >= 0) & (row < size) & (w > camera.znear)
    visible = inside
    if fragments is not None:
        B = screen.shape[0]
        flat = row.clamp(0, size - 1) * size + col.clamp(0, size - 1)
        depth = fragments.depth.reshape(B, -1).gather(1, flat)
        visible = inside & (depth > 0) & (w <= depth + tolerance)
    return screen, visible


def segments(mediapipe: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The drawable contour segments for an embedding's MediaPipe indices: ``pairs (S, 2)``
    (landmark positions in the embedding) and ``colours (S, 3)``, in drawing order."""
    where = {int(m): k for k, m in enumerate(mediapipe)}
    pairs, colours = [], []
    for part, edges in CONNECTIONS.items():
        for a, b in edges:
            if a in where and b in where:
                pairs.append((where[a], where[b]))
                colours.append(COLOURS[part])
    return np.array(pairs, np.int64).reshape(-1, 2), np.array(colours, np.float32).reshape(
        -1, 3
    ) / 255.0


def _stencil(radius: float, device) -> Tensor:
    """``(O, 2)`` integer pixel offsets within ``radius`` of a point (the point itself included)."""
    r = int(np.floor(radius))
    d = np.arange(-r, r + 1)
    grid = np.stack(np.meshgrid(d, d, indexing="xy"), -1).reshape(-1, 2)
    return torch.as_tensor(grid[(grid**2).sum(1) <= radius**2 + 1e-9], device=device)


class Drawing:
    """The annotation of a set of MediaPipe landmarks at one size on one device. What does
    not change from one picture to the next (the drawable segments and their colours, the
    samples along a segment, the stamp, the pixel grid, the pupils) is made once here, so that
    drawing inside the training loop is tensor work only.

    Each segment is sampled every half pixel or closer (``size // 4`` samples: segments up to a
    quarter of the image long) and each sample stamps the pixels within half the line width of
    it, a later segment over an earlier one (the annotator's drawing order); line width and
    pupil size are scaled from the annotator's 512 x 512."""

    def __init__(
        self, mediapipe: np.ndarray, size: int, device: torch.device | str = "cpu"
    ) -> None:
        self.size = size
        scale = size / REFERENCE_SIZE
        pairs, colours = segments(mediapipe)
        self.pairs = torch.as_tensor(pairs, device=device)
        self.colours = torch.as_tensor(colours, device=device)
        S, K = len(pairs), max(8, size // 4)
        self.samples = torch.linspace(0.0, 1.0, K, device=device)
        self.stencil = _stencil(LINE_WIDTH * scale / 2, device)  # (O, 2)
        self.order = torch.arange(S, device=device)[:, None, None].expand(S, K, len(self.stencil))
        ys, xs = torch.meshgrid(
            torch.arange(size, device=device, dtype=torch.float32),
            torch.arange(size, device=device, dtype=torch.float32),
            indexing="ij",
        )
        self.pixels = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)
        self.pupil_half_width = PUPIL_HALF_WIDTH * scale
        where = {int(m): k for k, m in enumerate(mediapipe)}
        self.pupils = [
            (where[index], torch.tensor(colour, device=device, dtype=torch.float32) / 255.0)
            for index, colour in PUPIL_COLOURS.items()
            if index in where
        ]

    @torch.no_grad()
    def __call__(self, screen: Tensor, visible: Tensor) -> Tensor:
        """``(B, 3, size, size)`` RGB in [0, 1] for landmarks at ``screen (B, L, 2)`` (pixels of
        this size) seen where ``visible (B, L)``: black, the contours and pupils on top. Not
        differentiable (a conditioning image), and nothing in it waits for the device (no
        boolean indexing, fixed sizes)."""
        size, pairs = self.size, self.pairs
        images = []
        for i in range(screen.shape[0]):
            s = screen[i].detach().float()
            image = torch.zeros(size * size, 3, device=screen.device)
            if len(pairs):
                a, b = s[pairs[:, 0]], s[pairs[:, 1]]  # (S, 2)
                samples = a[:, None] + self.samples[None, :, None] * (b - a)[:, None]  # (S, K, 2)
                cells = (
                    samples.round().long()[:, :, None, :] + self.stencil[None, None]
                )  # (S, K, O, 2)
                col, row = cells[..., 0], cells[..., 1]
                ok = (
                    (col >= 0)
                    & (col < size)
                    & (row >= 0)
                    & (row < size)
                    & visible[i][pairs].all(1)[:, None, None]
                )
                index = torch.where(ok, row * size + col, torch.zeros_like(col)).reshape(-1)
                value = torch.where(ok, self.order, torch.full_like(self.order, -1)).reshape(-1)
                last = torch.full((size * size,), -1, dtype=torch.long, device=screen.device)
                last = last.scatter_reduce(0, index, value, reduce="amax")
                image = torch.where((last >= 0)[:, None], self.colours[last.clamp_min(0)], image)
            for k, colour in self.pupils:
                inside = ((self.pixels - s[k]).abs() <= self.pupil_half_width).all(-1) & visible[
                    i, k
                ]
                image = torch.where(inside[:, None], colour, image)
            images.append(image)
        return torch.stack(images).reshape(-1, size, size, 3).permute(0, 3, 1, 2)


def draw_annotation(screen: Tensor, visible: Tensor, mediapipe: np.ndarray, size: int) -> Tensor:
    """One picture's :class:`Drawing`: ``(B, 3, size, size)`` RGB in [0, 1]."""
    return Drawing(mediapipe, size, screen.device)(screen, visible)


class LandmarkAnnotator:
    """The conditioning image of each training view: the embedding's landmarks on the rendered
    mesh, seen by the view's camera, visibility from the render's fragments (at their own
    resolution), drawn at ``size`` (the diffusion model's image size: 8 x the latent size).
    The embedding's index tensors and the :class:`Drawing` are made once, on ``device``."""

    def __init__(self, embedding, size: int, device: torch.device | str = "cpu") -> None:
        self.index = torch.as_tensor(embedding.vertices, device=device)
        self.barycentric = torch.as_tensor(
            embedding.barycentric, dtype=torch.float32, device=device
        )
        self.drawing = Drawing(embedding.mediapipe, size, device)

    @torch.no_grad()
    def __call__(self, vertices: Tensor, camera: Camera, fragments: Fragments) -> Tensor:
        """``(B, 3, size, size)`` for posed ``vertices (B, V, 3)`` rendered as ``fragments``."""
        points = interpolate_points(vertices, self.index, self.barycentric)
        render_size = fragments.depth.shape[-1]
        screen, visible = project_landmarks(points, camera, render_size, fragments)
        # the same view at the drawing's resolution: pixel centres at integers in both
        size = self.drawing.size
        return self.drawing((screen + 0.5) * (size / render_size) - 0.5, visible)
