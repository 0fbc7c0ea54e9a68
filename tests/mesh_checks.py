"""Independent geometric checks for the tests."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from optimizer.head.mesh import unique_edges


def edge_face_crossings(vertices: np.ndarray, faces: np.ndarray) -> set[tuple[int, int]]:
    """``(edge, face)`` pairs where a mesh edge passes through a face it does not touch.

    Two triangles intersect (in general position) exactly when an edge of one crosses the
    other, so an empty set means no self-intersection. Candidates are the faces whose bounding
    sphere meets the edge's; each is then tested exactly (Moller-Trumbore on the segment).
    """
    edges, _, _ = unique_edges(faces)
    tri = vertices[faces]
    centre = tri.mean(1)
    face_radius = np.linalg.norm(tri - centre[:, None], axis=2).max()
    seg = vertices[edges]
    mid = seg.mean(1)
    edge_radius = 0.5 * np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    near = cKDTree(centre).query_ball_point(mid, edge_radius + face_radius)
    counts = np.array([len(n) for n in near])
    edge_of = np.repeat(np.arange(len(edges)), counts)
    face_of = np.concatenate([np.asarray(n, dtype=np.int64) for n in near])
    shared = (faces[face_of] == edges[edge_of, 0][:, None]).any(1) | (
        faces[face_of] == edges[edge_of, 1][:, None]
    ).any(1)
    edge_of, face_of = edge_of[~shared], face_of[~shared]
    origin = vertices[edges[edge_of, 0]]
    direction = vertices[edges[edge_of, 1]] - origin
    a, b, c = (tri[face_of, i] for i in range(3))
    e1, e2 = b - a, c - a
    p = np.cross(direction, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - a
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (direction * q).sum(1) * inv
    t = (e2 * q).sum(1) * inv
    eps = 1e-9
    hit = ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (t > eps) & (t < 1 - eps)
    return set(zip(edge_of[hit].tolist(), face_of[hit].tolist()))
