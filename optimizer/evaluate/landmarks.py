"""Landmark alignment: do the painted eyes and mouth sit on the rig's eyes and mouth?

Each Color render is compared with the rig itself: the embedding's points on the posed mesh,
projected with the render's camera and kept where the depth buffer shows them, against the same
MediaPipe landmarks *detected* on the render. The figure is their mean distance in pixels of the
render, over the landmarks both have, with the detection rate (``detected`` of ``renders``: a
render where no face is found counts as such, not as a distance).

The embedding is the bundle's own (``avatar.json`` ``landmarks``: written when the run had
``inputs.landmarks``), else one built on the bundle's neutral *geometry* by the same detector
(:func:`geometry_embedding`: textureless renders, ``diffhead landmarks embed``'s method). With the
latter the figure says how far the features the texture paints lie from the features the shape
has: the paper's "misaligned facial features" (Fig. 6, without the shading cue), in pixels.

The detector is MediaPipe's trained face mesh in its own environment
(:class:`~optimizer.landmarks.detector.FaceMeshDetector`); where it is not installed the figure is
reported as not measured, with the command that installs it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "face_mesh_detector",
    "alignment_px",
    "landmark_alignment",
    "embedding_of",
    "geometry_embedding",
]


def face_mesh_detector() -> tuple[Callable[[np.ndarray], np.ndarray | None] | None, str]:
    """``(detect, note)``: ``detect(rgb uint8 (H, W, 3)) -> (478, 2) pixel positions or None``
    (a :class:`~optimizer.landmarks.detector.FaceMeshDetector`: close it), or ``(None, why not)``."""
    from ..landmarks.detector import PINNED_MEDIAPIPE, DetectorError, FaceMeshDetector

    try:
        return FaceMeshDetector(), f"MediaPipe {PINNED_MEDIAPIPE} face mesh"
    except DetectorError as exc:
        return None, f"not measured: {exc}"


def geometry_embedding(rig: dict, detect, size: int = 512):
    """``(embedding, None)``: the MediaPipe landmarks found on the bundle's neutral textureless
    head (``rig``: ``avatar.npz``'s arrays), as a :class:`~optimizer.landmarks.LandmarkEmbedding`
    on its vertices; or ``(None, why not)`` where the detector finds too few views with a face."""
    from ..landmarks.embed import EmbedConfig, build_embedding

    faces = np.asarray(rig["f"], np.int64)
    try:
        built, _ = build_embedding(
            np.asarray(rig["v_template"], np.float64), faces, detect, EmbedConfig(size=size)
        )
    except ValueError as exc:
        return None, f"not measured: no embedding on the bundle's geometry ({exc})"
    return built.on_vertices(faces), None


def alignment_px(
    projected: np.ndarray, visible: np.ndarray, mediapipe: np.ndarray, detected: np.ndarray
) -> float:
    """Mean distance (pixels) between the rig's ``projected (L, 2)`` landmarks that are
    ``visible (L,)`` and the ``detected`` MediaPipe landmarks at the same indices."""
    keep = visible & (mediapipe < len(detected))
    if not keep.any():
        return float("nan")
    return float(np.linalg.norm(projected[keep] - detected[mediapipe[keep]], axis=1).mean())


def embedding_of(meta: dict):
    """The bundle's landmark embedding (:class:`~optimizer.landmarks.LandmarkEmbedding`) or None."""
    from ..landmarks import LandmarkEmbedding

    landmarks = meta.get("landmarks")
    if not landmarks:
        return None
    return LandmarkEmbedding(
        np.asarray(landmarks["vertices"], np.int64),
        np.asarray(landmarks["barycentric"]),
        np.asarray(landmarks["mediapipe"], np.int64),
    )


@torch.no_grad()
def landmark_alignment(views_of, views, images: Tensor, embedding, detect) -> dict:
    """``{"px": mean over renders with a detection, "detected": n, "renders": N}`` for one bundle's
    Color ``images (N, 3, S, S)`` of ``views`` (``BundleViews``)."""
    from ..landmarks import project_landmarks
    from ..landmarks.embedding import landmark_points

    size = images.shape[-1]
    distances = []
    for s in range(0, len(views), 8):
        chunk = views[s : s + 8]
        vertices = views_of.vertices(chunk)
        camera = views_of.renderer.camera(
            [v.azimuth for v in chunk], [v.elevation for v in chunk], device=vertices.device
        )
        fragments = views_of.renderer.rasterize(vertices, views_of.faces, camera, size=size)
        screen, visible = project_landmarks(
            landmark_points(vertices, embedding), camera, size, fragments
        )
        for k in range(len(chunk)):
            image = (images[s + k].permute(1, 2, 0).clamp(0, 1) * 255).round().byte().cpu().numpy()
            found = detect(image)
            if found is not None:
                distances.append(
                    alignment_px(
                        screen[k].cpu().numpy(),
                        visible[k].cpu().numpy(),
                        embedding.mediapipe,
                        found,
                    )
                )
    good = [d for d in distances if np.isfinite(d)]
    return {
        "px": float(np.mean(good)) if good else None,
        "detected": len(distances),
        "renders": len(views),
    }
