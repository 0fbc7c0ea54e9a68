"""The FLAME -> MediaPipe landmark embedding, on whatever mesh the optimiser renders.

A FLAME-site embedding file (``mediapipe_landmark_embedding.npz``: ``lmk_face_idx (L,)``,
``lmk_b_coords (L, 3)``, ``landmark_indices (L,)``, the MediaPipe face-mesh index of each
landmark) places landmark ``l`` at ``sum_k b_lk * v[f_l,k]`` on FLAME's own faces. The
optimiser's template has removed the lower neck (vertices renumbered) and subdivided the
rest (new vertices after the old), so the embedding is kept as **vertex triplets** and
carried onto the template by the vertices' rest positions (:func:`LandmarkEmbedding.retarget`).
The original vertices keep their positions through subdivision, so a landmark stays on the
coarse triangle it was defined on, which is within the offsets' scale of the fine surface.

MediaPipe's iris centres (468 right, 473 left) are not in the public embedding; FLAME's
eyeballs are separate components, so :meth:`LandmarkEmbedding.with_pupils` adds each
eyeball's front-most vertex at rest, which turns with the eye joints.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["LandmarkEmbedding", "load_landmark_embedding", "template_embedding", "landmark_points"]

#: MediaPipe's refined-landmark iris centres (the subject's right eye is at -X in FLAME's frame)
RIGHT_PUPIL, LEFT_PUPIL = 468, 473


@dataclasses.dataclass(frozen=True)
class LandmarkEmbedding:
    vertices: np.ndarray  # (L, 3) int64 vertex indices of each landmark's triangle
    barycentric: np.ndarray  # (L, 3) float, rows sum to 1
    mediapipe: np.ndarray  # (L,) int64 MediaPipe face-mesh index of each landmark

    def __post_init__(self) -> None:
        L = len(self.mediapipe)
        if self.vertices.shape != (L, 3) or self.barycentric.shape != (L, 3):
            raise ValueError(
                f"landmark embedding: vertices {self.vertices.shape}, barycentric "
                f"{self.barycentric.shape}, indices {self.mediapipe.shape} do not agree"
            )

    def __len__(self) -> int:
        return len(self.mediapipe)

    def retarget(
        self, source_rest: np.ndarray, target_rest: np.ndarray, tolerance: float = 1e-7
    ) -> LandmarkEmbedding:
        """The same landmarks on another mesh that holds the source's triangle corners at the same
        rest positions (``(V_source, 3)``, ``(V_target, 3)``, metres); ``ValueError`` when one is missing."""
        from scipy.spatial import cKDTree

        used = np.unique(self.vertices)
        distance, found = cKDTree(np.asarray(target_rest, np.float64)).query(
            np.asarray(source_rest, np.float64)[used]
        )
        if (distance > tolerance).any():
            missing = used[distance > tolerance]
            raise ValueError(
                f"landmark embedding: {len(missing)} of its vertices (e.g. {missing[0]}) are not on the "
                "template (removed with the lower neck, or another FLAME topology)"
            )
        mapping = dict(zip(used.tolist(), found.tolist()))
        vertices = np.vectorize(mapping.__getitem__, otypes=[np.int64])(self.vertices)
        return dataclasses.replace(self, vertices=vertices)

    def with_pupils(
        self, rest: np.ndarray, eyeballs: np.ndarray, labels: np.ndarray
    ) -> LandmarkEmbedding:
        """Add MediaPipe's iris centres: per eyeball component (``labels`` of the ``eyeballs``
        vertices), the front-most (+Z) vertex at rest; right = the one at -X."""
        points = []
        for label in np.unique(labels[eyeballs]):
            eye = np.flatnonzero(eyeballs & (labels == label))
            points.append((rest[eye, 0].mean(), eye[np.argmax(rest[eye, 2])]))
        if len(points) != 2:
            raise ValueError(f"expected two eyeballs for the pupils, found {len(points)}")
        (_, right), (_, left) = sorted(points)
        extra_vertices = np.array([[right] * 3, [left] * 3], np.int64)
        extra_bary = np.array([[1.0, 0.0, 0.0]] * 2)
        return LandmarkEmbedding(
            np.concatenate([self.vertices, extra_vertices]),
            np.concatenate([self.barycentric, extra_bary]),
            np.concatenate([self.mediapipe, [RIGHT_PUPIL, LEFT_PUPIL]]).astype(np.int64),
        )


#: the most landmarks an embedding file may hold (MediaPipe's face mesh has 468, FLAME's embedding
#: 105): each array's declared size is checked against this from its ``.npy`` header before it is read
MAX_LANDMARKS = 10_000
#: ``member -> the most elements it may declare``: the members read; any others are not opened
EMBEDDING_ELEMENTS = {
    "lmk_face_idx": MAX_LANDMARKS,
    "lmk_b_coords": 3 * MAX_LANDMARKS,
    "landmark_indices": MAX_LANDMARKS,
}


def _numeric(name: str, header) -> str | None:
    """Refuse a member whose header declares other than numbers (text, bytes, records)."""
    if header.dtype.kind not in "iuf":
        return f"'{name}' holds {header.dtype}, expected numbers"
    return None


def _indices(path: Path, data: dict[str, np.ndarray], key: str) -> np.ndarray:
    """``data[key]`` as ``(L,)`` int64: integers only (a float would be truncated to some other face)."""
    value = data[key]
    if value.dtype.kind not in "iu":
        raise ValueError(f"{path}: '{key}' holds {value.dtype}, expected integer indices")
    return value.astype(np.int64).ravel()


def load_landmark_embedding(path: str | os.PathLike, faces: np.ndarray) -> LandmarkEmbedding:
    """Read an embedding ``.npz`` for a FLAME mesh with ``faces (F, 3)``; errors name the file and key.
    Only the three members it names are read, each bounded from its header
    (:data:`EMBEDDING_ELEMENTS`); other members are ignored, never opened."""
    from diffhead_formats.npz import read_npz

    path = Path(path)
    try:
        data = read_npz(path, EMBEDDING_ELEMENTS, what="landmark embedding .npz", check=_numeric)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such landmark embedding file") from None
    for key in EMBEDDING_ELEMENTS:
        if key not in data:
            raise ValueError(
                f"{path}: no '{key}' array (found: {', '.join(sorted(data)) or 'none of the three'})"
            )
    face_idx = _indices(path, data, "lmk_face_idx")
    bary = np.asarray(data["lmk_b_coords"], np.float64)
    index = _indices(path, data, "landmark_indices")
    L = len(face_idx)
    if bary.shape != (L, 3) or index.shape != (L,):
        raise ValueError(
            f"{path}: lmk_b_coords {bary.shape} and landmark_indices {index.shape} do not match "
            f"lmk_face_idx ({L},)"
        )
    if L == 0 or face_idx.min() < 0 or face_idx.max() >= len(faces):
        raise ValueError(
            f"{path}: lmk_face_idx must index the model's {len(faces)} faces, found "
            f"[{face_idx.min() if L else '-'}, {face_idx.max() if L else '-'}]"
        )
    if not np.isfinite(bary).all() or (bary < -1e-6).any() or np.abs(bary.sum(1) - 1).max() > 1e-4:
        raise ValueError(
            f"{path}: lmk_b_coords must be barycentric coordinates (non-negative, rows summing to 1)"
        )
    return LandmarkEmbedding(np.asarray(faces, np.int64)[face_idx], bary, index)


def interpolate_points(vertices: Tensor, index: Tensor, barycentric: Tensor) -> Tensor:
    """``(B, V, 3)`` vertices, ``(L, 3)`` triangle vertex indices and weights -> ``(B, L, 3)``
    points (differentiable)."""
    return (vertices[:, index] * barycentric.to(vertices.dtype)[None, :, :, None]).sum(2)


def landmark_points(vertices: Tensor, embedding: LandmarkEmbedding) -> Tensor:
    """``(B, V, 3)`` vertices -> ``(B, L, 3)`` landmark positions (differentiable)."""
    return interpolate_points(
        vertices,
        torch.as_tensor(embedding.vertices, device=vertices.device),
        torch.as_tensor(embedding.barycentric, device=vertices.device),
    )


def template_embedding(path: str | os.PathLike, arrays, template) -> LandmarkEmbedding:
    """The embedding file at ``path`` for the head model's ``arrays`` (``HeadArrays``), carried
    onto the optimiser's ``template`` (:class:`~optimizer.head.template.Template`), with pupils."""
    from ..head.mesh import connected_components

    head = template.head
    eyeballs = head.regions.get("eyeballs")
    if eyeballs is None or not eyeballs.any():
        raise ValueError(f"{path}: the head model has no eyeball components for the pupils")
    embedding = load_landmark_embedding(path, arrays.faces).retarget(
        arrays.v_template, head.v_template
    )
    return embedding.with_pupils(
        head.v_template, eyeballs, connected_components(head.faces, head.num_vertices)
    )
