"""The head's two open boundary loops, and the faces that close the mouth.

FLAME's head surface (eyeballs aside) has two open boundary loops, found on the mesh by
:func:`neck_and_mouth_loops` (``docs/method.md``, Representation, the template rows): the
cut at the bottom of the neck (30 vertices on FLAME 2020 / 2023 Open) and the mouth opening
between the inner lips (32 vertices). Only the neck loop bounds the lower neck
(``regions.py``); the mouth loop is closed by a cavity, so that a view through an open mouth
meets a surface instead of the inside of the head.

Method:

- :func:`neck_and_mouth_loops`: the loops of the head faces (:func:`mesh.boundary_loops`);
  the neck loop is the lowest one (smallest mean ``y``), the mouth loop the frontmost of
  the others (largest mean ``z``). On FLAME these are the only two.
- :func:`mouth_cavity_faces`: the loop's two halves, split at the mouth corners (the
  loop's extreme-``x`` vertices), are the inner edges of the upper and the lower lip; the
  cavity is the triangle strip between them, zipped by arc length (each step advances the
  half whose next vertex is nearer in relative arc length, ties to the first half), so it
  is deterministic. An ``L``-vertex loop gives ``L - 2`` faces (30 on FLAME). Each face
  lists its corners against the loop's order, so every loop edge, which a lip face uses
  as ``a -> b``, is used ``b -> a`` by the cavity: the closed surface is consistently
  oriented and its normals point out of the head's volume (forwards, into the lip slit).
- :func:`cavity_uv_faces`: each loop vertex keeps the UV corner that the lip face leaving
  it along the loop gives it, so the cavity needs no new UV coordinates (a vertex with
  several UVs, on a seam, takes that one face's).

Neural Head Avatars ships its 30 cavity faces as data (``head_template_mesh_mouth.obj``).
They are not a triangulation of this loop: their 32 vertices lie three rings outside it,
on the line where the upper and lower lips meet, so NHA glues a membrane onto 32 edges
that already have two faces (non-manifold) and leaves the mouth loop open. Closing the
loop itself keeps the surface manifold, with the neck cut its only boundary.
"""

from __future__ import annotations

import numpy as np

from .flame_file import HeadArrays
from .mesh import boundary_loops

__all__ = ["neck_and_mouth_loops", "mouth_cavity_faces", "cavity_uv_faces", "close_mouth"]


def neck_and_mouth_loops(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The neck loop and the mouth loop of a head surface, each ``(L,)`` or ``None``.

    Args:
        vertices: ``(V, 3)``, Y up, face towards +Z.
        faces: ``(F, 3)`` of the head surface only (no eyeballs; closed parts have no loop).

    Loops are ordered as the faces traverse them (:func:`mesh.boundary_loops`).
    """
    loops = boundary_loops(faces)
    if not loops:
        return None, None
    heights = [vertices[loop, 1].mean() for loop in loops]
    neck = loops.pop(int(np.argmin(heights)))
    if not loops:
        return neck, None
    fronts = [vertices[loop, 2].mean() for loop in loops]
    return neck, loops[int(np.argmax(fronts))]


def _arc_length(points: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    total = np.concatenate([[0.0], np.cumsum(steps)])
    return total / max(total[-1], 1e-30)


def mouth_cavity_faces(vertices: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """``(L - 2, 3)`` faces closing ``loop`` ``(L,)`` with a strip between its two halves.

    ``loop`` is ordered as its faces traverse it; the faces returned use its edges in the
    opposite direction (module docstring).
    """
    loop = np.asarray(loop, dtype=np.int64)
    L = len(loop)
    if L < 3:
        raise ValueError(f"a boundary loop needs at least 3 vertices to be closed, got {L}")
    x = vertices[loop, 0]
    c0, c1 = int(np.argmin(x)), int(np.argmax(x))
    if c0 == c1:
        raise ValueError("the mouth loop has no extent in x; cannot find its corners")
    # positions along the loop from corner c0: the first half runs forwards to c1, the
    # second backwards; both include both corners
    span = (c1 - c0) % L
    first = [(c0 + k) % L for k in range(span + 1)]
    second = [(c0 - k) % L for k in range(L - span + 1)]
    t_first, t_second = _arc_length(vertices[loop[first]]), _arc_length(vertices[loop[second]])
    triangles = []
    i = j = 0
    while i < len(first) - 1 or j < len(second) - 1:
        advance_first = j == len(second) - 1 or (
            i < len(first) - 1 and t_first[i + 1] <= t_second[j + 1]
        )
        if advance_first:
            tri = (first[i], first[i + 1], second[j])
            i += 1
        else:
            tri = (first[i], second[j + 1], second[j])
            j += 1
        if len(set(tri)) == 3:  # the steps into and out of a corner are degenerate
            triangles.append(tri)
    # orient against the loop: sorted by position from c0 a triangle runs with the loop
    out = np.array([sorted(t, key=lambda p: (p - c0) % L)[::-1] for t in triangles], dtype=np.int64)
    return loop[out]


def cavity_uv_faces(
    faces: np.ndarray, uv_faces: np.ndarray, loop: np.ndarray, cavity: np.ndarray
) -> np.ndarray:
    """``(C, 3)`` UV indices of the ``cavity`` ``(C, 3)`` faces closing ``loop`` ``(L,)``.

    Each loop vertex takes the UV corner of the face ``(F, 3)`` that holds the loop edge
    leaving it (``loop[k] -> loop[k + 1]``); ``uv_faces`` ``(F, 3)`` are that face list's UVs.
    """
    corner_uv = {}
    for k in range(3):
        for (a, b), uv in zip(faces[:, [k, (k + 1) % 3]].tolist(), uv_faces[:, k].tolist()):
            corner_uv[(a, b)] = uv
    loop = [int(v) for v in loop]
    uv_of = {}
    for a, b in zip(loop, loop[1:] + loop[:1]):
        if (a, b) not in corner_uv:
            raise ValueError(f"loop edge {a} -> {b} is not an edge of the faces")
        uv_of[a] = corner_uv[(a, b)]
    return np.array([[uv_of[v] for v in face] for face in cavity.tolist()], dtype=np.int64)


def close_mouth(arrays: HeadArrays) -> tuple[HeadArrays, np.ndarray]:
    """Append the mouth cavity faces (and their UVs) to ``arrays``.

    Returns the new arrays and the ``(F',)`` bool mask of the cavity faces (the last ones).
    Without a mouth loop (e.g. a head whose lips are closed) nothing is added. Regions are
    unchanged: the cavity uses the loop's own vertices.
    """
    eyeballs = arrays.regions.get("eyeballs", np.zeros(arrays.num_vertices, bool))
    head_faces = arrays.faces[~eyeballs[arrays.faces].any(1)]
    _, mouth = neck_and_mouth_loops(arrays.v_template, head_faces)
    cavity_mask = np.zeros(len(arrays.faces), bool)
    if mouth is None:
        return arrays, cavity_mask
    cavity = mouth_cavity_faces(arrays.v_template, mouth)
    uv_faces = None
    if arrays.uv_faces is not None:
        uv_faces = np.concatenate(
            [arrays.uv_faces, cavity_uv_faces(arrays.faces, arrays.uv_faces, mouth, cavity)]
        )
    out = arrays.replace(faces=np.concatenate([arrays.faces, cavity]), uv_faces=uv_faces)
    return out.validate(), np.concatenate([cavity_mask, np.ones(len(cavity), bool)])
