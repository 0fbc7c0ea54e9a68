"""Vertex regions of the head: from ``FLAME_masks.pkl`` or derived from the geometry.

The optimiser needs six regions: ``scalp``, ``face``, ``forehead`` (weights of the prior
Laplacian term), ``neck``, ``eyeballs`` and ``lower_neck`` (left out of subdivision, the
lower neck also removed). ``FLAME_masks.pkl`` is a separate non-commercial download, so
without it the regions are derived from the mesh alone:

- ``left_eyeball`` / ``right_eyeball`` / ``eyeballs``: the connected components other than
  the largest (FLAME's eyeballs are separate closed meshes); left = +x, the subject's left.
- ``lower_neck``: the head's neck loop (the lowest of its two open boundary loops, the cut
  at the bottom of the neck; the other is the mouth opening between the inner lips, which
  stays: see ``mouth.py``) and ``LOWER_NECK_RINGS = 4`` rings of neighbours; the faces
  touching them are the lower-neck faces. On the real FLAME topology the neck loop has 30
  vertices and the mouth loop 32; the lower neck is 140 vertices and 276 of the 7,800 head
  faces, exactly Neural Head Avatars' ``lower_neck_face_idcs.npy`` (their template's
  16,227 vertices, the paper's: ``template.py``), all well below the lips; one ring would
  be 60 vertices / 116 faces. Taking both loops, as an earlier
  version did, also removed the 128 inner-lip faces around the mouth loop (244 faces in
  all) and labelled the mouth loop and its ring (64 vertices) neck.
- the others from positions in an eye-anchored frame: origin between the eyeball centres,
  unit = their distance ``d`` (63 mm on FLAME). With ``(x, y, z)`` in units of ``d``:
  ``face``: ``-1.75 < y < 0.45``, ``|x| < 1.05``, ``z > -0.45``, and, away from the
  middle (``|x| > 0.6``, where the inner lips are), a normal facing forwards (``n_z > 0.2``);
  ``forehead``: ``0.45 <= y < 1.5``, ``|x| < 1.0``, ``z > -0.7``, ``n_z > 0.2``;
  ``scalp``: above ``y = 0.45`` or behind ``z = -1.3`` (above ``y = -0.6``), and not forehead;
  ``neck``: below ``y = -1.6`` and not face (the lower neck included).
  The thresholds were set on the real FLAME 2023 mesh and are checked there by the tests
  against the RingNet facial landmarks.
When a mesh has no eyeball components, the frame is estimated from the bounding box with
FLAME's proportions.
"""

from __future__ import annotations

import os

import numpy as np

from .mesh import connected_components, grow_rings, vertex_normals
from .mouth import neck_and_mouth_loops
from .safe_pickle import dense_array, safe_load

__all__ = ["REGION_NAMES", "MAX_REGIONS", "derive_regions", "read_masks_file", "eye_frame"]

REGION_NAMES = ("scalp", "face", "forehead", "neck", "eyeballs", "lower_neck")

#: rings of neighbours around the neck loop in the lower neck: 4 reproduces Neural Head
#: Avatars' face list on FLAME exactly (276 faces), so the template is the paper's 16,227
#: vertices / 32,392 faces
LOWER_NECK_RINGS = 4


def _eyeball_components(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    labels = connected_components(faces, len(vertices))
    if labels.max() < 2:
        return None
    # the two largest components after the head
    a, b = labels == 1, labels == 2
    if vertices[a, 0].mean() < vertices[b, 0].mean():
        a, b = b, a
    return a, b  # left (+x), right


def eye_frame(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, float]:
    """Origin (between the eyeball centres) and unit (their distance) of the region frame."""
    eyes = _eyeball_components(vertices, faces)
    if eyes is not None:
        left, right = (vertices[m].mean(0) for m in eyes)
        return 0.5 * (left + right), float(np.linalg.norm(left - right))
    lo, hi = vertices.min(0), vertices.max(0)
    width = hi[0] - lo[0]
    # FLAME proportions: eyes at 66 % of the height, 0.29 widths apart, 0.23 widths behind the front
    origin = np.array([0.5 * (lo[0] + hi[0]), lo[1] + 0.66 * (hi[1] - lo[1]), hi[2] - 0.23 * width])
    return origin, float(0.29 * width)


def derive_regions(
    vertices: np.ndarray, faces: np.ndarray, neck_rings: int = LOWER_NECK_RINGS
) -> dict[str, np.ndarray]:
    """``name -> (V,) bool`` masks for the regions described in the module docstring.

    ``neck_rings``: rings of neighbours around the neck loop that form the lower neck.
    """
    V = len(vertices)
    regions: dict[str, np.ndarray] = {}
    eyes = _eyeball_components(vertices, faces)
    if eyes is not None:
        regions["left_eyeball"], regions["right_eyeball"] = eyes
        regions["eyeballs"] = eyes[0] | eyes[1]
    else:
        regions["eyeballs"] = np.zeros(V, dtype=bool)
    head = ~regions["eyeballs"]
    head_faces = faces[head[faces].all(axis=1)]
    # the neck loop and its rings; faces touching these vertices form the lower neck. Not
    # the mouth loop: the inner lips stay (the template closes the mouth instead).
    neck_loop, _ = neck_and_mouth_loops(vertices, head_faces)
    cut = np.zeros(V, dtype=bool)
    if neck_loop is not None:
        cut[neck_loop] = True
    regions["lower_neck"] = grow_rings(cut, head_faces, neck_rings) & head

    origin, unit = eye_frame(vertices, faces)
    x, y, z = ((vertices - origin) / unit).T
    nz = vertex_normals(vertices, faces)[:, 2]
    # the normal test keeps ears and the sides of the head out; not in the middle, where the
    # inner lips face up and down
    face = (
        head
        & (y > -1.75)
        & (y < 0.45)
        & (np.abs(x) < 1.05)
        & (z > -0.45)
        & ((nz > 0.2) | (np.abs(x) < 0.6))
    )
    forehead = head & (y >= 0.45) & (y < 1.5) & (np.abs(x) < 1.0) & (z > -0.7) & (nz > 0.2)
    scalp = head & ((y >= 0.45) | ((z < -1.3) & (y > -0.6))) & ~forehead & ~face
    neck = head & (y < -1.6) & ~face
    regions.update(face=face, forehead=forehead, scalp=scalp, neck=neck | regions["lower_neck"])
    return regions


#: the most regions a masks file may hold (FLAME_masks.pkl has 14: face, scalp, the eye regions, ...);
#: each becomes a (V,) mask, so a pickle of a million empty regions would otherwise cost gigabytes
MAX_REGIONS = 256


def _region_mask(
    path: str | os.PathLike, name: str, value: object, num_vertices: int
) -> np.ndarray:
    """Region ``name`` of a masks file as a ``(V,)`` bool mask: from vertex indices ``(N,)``
    (integers, each in ``0..V-1``) or a ``(V,)`` bool mask. ``HeadFileError`` naming the file
    and the region otherwise."""
    from .flame_file import HeadFileError

    def fail(msg: str) -> None:
        raise HeadFileError(f"{path}: region '{name}' {msg}")

    try:
        idx = dense_array(value)
    except (TypeError, ValueError, MemoryError) as exc:
        fail(f"is not an array of vertex indices ({type(exc).__name__}: {str(exc)[:200]})")
    if idx.dtype == bool:
        if idx.shape != (num_vertices,):
            fail(
                f"is a boolean mask of shape {idx.shape}, expected ({num_vertices},) (one per vertex)"
            )
        return idx
    if idx.size == 0:  # an empty list is float64 to numpy: an empty region all the same
        return np.zeros(num_vertices, dtype=bool)
    if idx.dtype.kind not in "iu" or idx.ndim != 1:
        fail(
            f"holds {idx.dtype} of shape {idx.shape}, expected vertex indices (N,) as integers "
            f"or a ({num_vertices},) boolean mask"
        )
    # min and max in the array's own dtype: a uint64 beyond int64 must not wrap round to a negative index
    low, high = int(idx.min()), int(idx.max())
    if low < 0 or high >= num_vertices:
        fail(
            f"indexes vertex {low if low < 0 else high}, but the model has {num_vertices} vertices"
        )
    mask = np.zeros(num_vertices, dtype=bool)
    mask[idx.astype(np.int64)] = True
    return mask


def read_masks_file(path: str | os.PathLike, num_vertices: int) -> dict[str, np.ndarray]:
    """Read ``FLAME_masks.pkl`` (region name -> vertex indices ``(N,)`` or a ``(V,)`` bool
    mask; at most :data:`MAX_REGIONS` regions) as ``name -> (V,) bool``.

    Adds ``eyeballs`` as the union of ``left_eyeball`` and ``right_eyeball`` when present.
    Anything else is a ``HeadFileError`` naming the file and the region.
    """
    from .flame_file import HeadFileError

    try:
        data = safe_load(path, what="FLAME masks")
    except ValueError as exc:  # UnsafePickleError is not a ValueError: it propagates as is
        raise HeadFileError(str(exc)) from None
    if not isinstance(data, dict) or not data:
        raise HeadFileError(f"{path}: expected a dict of region name -> vertex indices")
    if len(data) > MAX_REGIONS:
        raise HeadFileError(
            f"{path}: {len(data)} regions, more than the {MAX_REGIONS} a masks file may have "
            "(FLAME_masks.pkl has 14)"
        )
    regions = {}
    for name in data:
        if not isinstance(name, str):
            raise HeadFileError(
                f"{path}: region names must be strings, found {name!r:.60} ({type(name).__name__})"
            )
        regions[name] = _region_mask(path, name, data[name], num_vertices)
    if "left_eyeball" in regions and "right_eyeball" in regions:
        regions["eyeballs"] = regions["left_eyeball"] | regions["right_eyeball"]
    return regions
