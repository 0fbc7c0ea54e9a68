"""Mesh connectivity helpers (numpy / scipy.sparse, no torch).

``boundary_loops`` orders the open edges into loops as the faces traverse them; on FLAME's
head surface there are two, the neck cut (30 vertices) and the mouth opening (32).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _components

__all__ = [
    "unique_edges",
    "boundary_vertices",
    "boundary_edges",
    "boundary_loops",
    "vertex_adjacency",
    "connected_components",
    "grow_rings",
    "vertex_normals",
    "uniform_laplacian",
]


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected edges of a triangle list.

    Returns ``edges (E, 2)`` sorted per row, ``face_edges (F, 3)`` the edge index of each
    face's edges (a->b, b->c, c->a), and ``counts (E,)`` how many faces share each edge.
    """
    corners = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    corners = np.sort(corners, axis=1)
    edges, inverse, counts = np.unique(corners, axis=0, return_inverse=True, return_counts=True)
    face_edges = inverse.reshape(3, -1).T
    return edges, face_edges, counts


def boundary_vertices(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """``(V,)`` bool: vertices on an open edge (an edge used by one face only)."""
    edges, _, counts = unique_edges(faces)
    mask = np.zeros(num_vertices, dtype=bool)
    mask[edges[counts == 1].ravel()] = True
    return mask


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """``(B, 2)`` the open edges of a triangle list, directed as their one face uses them."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], axis=0)
    _, inverse, counts = np.unique(
        np.sort(directed, axis=1), axis=0, return_inverse=True, return_counts=True
    )
    return directed[counts[inverse.ravel()] == 1]


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The open boundary as closed loops of vertex indices, each ``(L,)``.

    Each loop is ordered as its faces traverse it (``loop[i] -> loop[i + 1]`` is an edge of
    a face), starting at its smallest vertex index; loops are listed by that index, so the
    result is deterministic. Raises ``ValueError`` where the boundary is not a set of simple
    loops (a vertex with two outgoing open edges: a non-manifold boundary vertex).
    """
    edges = boundary_edges(faces)
    nxt: dict[int, int] = {}
    for a, b in edges.tolist():
        if a in nxt:
            raise ValueError(
                f"boundary vertex {a} starts two open edges; the boundary is not a set of simple loops"
            )
        nxt[a] = b
    loops = []
    unseen = set(nxt)
    while unseen:
        start = min(unseen)
        loop = [start]
        while True:
            unseen.discard(loop[-1])
            following = nxt.get(loop[-1])
            if following is None:
                raise ValueError(f"open boundary at vertex {loop[-1]} does not close into a loop")
            if following == start:
                break
            if following not in unseen:
                raise ValueError(f"boundary vertex {following} is on two open loops")
            loop.append(following)
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def vertex_adjacency(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """Symmetric ``(V, V)`` 0/1 adjacency of mesh edges."""
    edges, _, _ = unique_edges(faces)
    ones = np.ones(len(edges))
    A = sp.coo_matrix((ones, (edges[:, 0], edges[:, 1])), shape=(num_vertices, num_vertices))
    return (A + A.T).tocsr()


def connected_components(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """``(V,)`` component label of every vertex, labels ordered by decreasing size."""
    _, labels = _components(vertex_adjacency(faces, num_vertices), directed=False)
    order = np.argsort(-np.bincount(labels), kind="stable")
    relabel = np.empty_like(order)
    relabel[order] = np.arange(len(order))
    return relabel[labels]


def grow_rings(mask: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """Grow a ``(V,)`` vertex mask by ``rings`` rings of face neighbours."""
    mask = mask.copy()
    for _ in range(rings):
        touched = mask[faces].any(axis=1)
        mask[faces[touched].ravel()] = True
    return mask


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V, 3)`` area-weighted unit vertex normals (counter-clockwise faces point outwards)."""
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    face_n = np.cross(v1 - v0, v2 - v0)
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(length, 1e-20)


def uniform_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """``(V, V)`` uniform-weight Laplacian ``L = I - D^-1 A`` (PyTorch3D's ``laplacian``
    convention up to sign: ``(L x)_i = x_i - mean of neighbours``). Isolated vertices get 0 rows."""
    A = vertex_adjacency(faces, num_vertices)
    degree = np.asarray(A.sum(axis=1)).ravel()
    inv = np.where(degree > 0, 1.0 / np.maximum(degree, 1), 0.0)
    identity = sp.diags((degree > 0).astype(float))
    return (identity - sp.diags(inv) @ A).tocsr()
