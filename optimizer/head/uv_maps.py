"""Flattening triangle meshes (numpy and scipy): each triangle in its own plane, least-squares
conformal maps (LSCM, Lévy et al. 2002), as-rigid-as-possible maps (ARAP, Liu et al. 2008) and a
local Tutte step that unfolds a few folded faces. Generic: the FLAME head layout
(:mod:`.uv_layout`) is built from them.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .mesh import unique_edges

__all__ = ["ARAP_ITERATIONS", "areas3", "uv_areas", "triangle_frames", "lscm", "arap", "untangle"]

#: ARAP's alternations (local rotations, one global solve each)
ARAP_ITERATIONS = 40


def areas3(t: np.ndarray) -> np.ndarray:
    """Areas ``(M,)`` of ``(M, 3, 3)`` triangles."""
    return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)


def uv_areas(t: np.ndarray) -> np.ndarray:
    """Signed UV areas ``(M,)`` of ``(M, 3, 2)`` triangles (positive counter-clockwise)."""
    a, b = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return 0.5 * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def triangle_frames(tri_points: np.ndarray) -> np.ndarray:
    """Each triangle ``(M, 3, 3)`` in its own plane: ``(M, 3, 2)``, first corner at the
    origin, first edge along ``+x``, counter-clockwise kept."""
    e1 = tri_points[:, 1] - tri_points[:, 0]
    e2 = tri_points[:, 2] - tri_points[:, 0]
    n = np.cross(e1, e2)
    len1 = np.linalg.norm(e1, axis=1)
    x = e1 / np.maximum(len1, 1e-30)[:, None]
    y = np.cross(n / np.maximum(np.linalg.norm(n, axis=1), 1e-30)[:, None], x)
    out = np.zeros(tri_points.shape[:1] + (3, 2))
    out[:, 1, 0] = len1
    out[:, 2, 0] = (e2 * x).sum(1)
    out[:, 2, 1] = (e2 * y).sum(1)
    return out


def lscm(points: np.ndarray, tri: np.ndarray, pins: np.ndarray, pin_uv: np.ndarray) -> np.ndarray:
    """Least-squares conformal map (Lévy et al. 2002) of a triangle mesh with pinned vertices.

    Args:
        points: ``(N, 3)`` vertex positions; ``tri``: ``(M, 3)`` indices into them.
        pins: ``(P,)`` vertex indices, ``P >= 2``; ``pin_uv``: ``(P, 2)`` their UVs.
    Returns ``(N, 2)`` UVs minimising ``sum_T |sum_j W_Tj U_j|^2 / (2 A_T)`` with
    ``W_T = (z3 - z2, z1 - z3, z2 - z1)`` the triangle's corners ``z`` as complex numbers in
    its own plane (the conformal energy: zero exactly for a similarity of each triangle).
    """
    n, m = len(points), len(tri)
    local = triangle_frames(points[tri])
    z = local[..., 0] + 1j * local[..., 1]  # (M, 3)
    double_area = local[:, 1, 0] * local[:, 2, 1]
    W = np.stack([z[:, 2] - z[:, 1], z[:, 0] - z[:, 2], z[:, 1] - z[:, 0]], 1)
    W = W / np.sqrt(np.maximum(double_area, 1e-30))[:, None]
    rows = np.repeat(np.arange(m), 3)
    M = sp.csr_matrix((W.ravel(), (rows, tri.ravel())), shape=(m, n))
    # complex residual (Mr + i Mi)(u + i v) as real rows [Mr -Mi; Mi Mr] [u; v]
    A = sp.bmat([[M.real, -M.imag], [M.imag, M.real]]).tocsc()
    pins = np.asarray(pins)
    fixed = np.concatenate([pins, pins + n])
    values = np.concatenate([pin_uv[:, 0], pin_uv[:, 1]])
    free = np.setdiff1d(np.arange(2 * n), fixed)
    A_free = A[:, free]
    rhs = -(A[:, fixed] @ values)
    x = splu((A_free.T @ A_free).tocsc()).solve(A_free.T @ rhs)
    out = np.empty(2 * n)
    out[free], out[fixed] = x, values
    return np.stack([out[:n], out[n:]], 1)


def _cotangents(local: np.ndarray) -> np.ndarray:
    """``(M, 3)``: cotangent of the angle at corner k (opposite edge k+1 -> k+2)."""
    cot = np.empty(local.shape[:2])
    for k in range(3):
        a = local[:, (k + 1) % 3] - local[:, k]
        b = local[:, (k + 2) % 3] - local[:, k]
        cross = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
        cot[:, k] = (a * b).sum(1) / np.maximum(cross, 1e-30)
    # FLAME has a few needle triangles: bound their weights so that one cannot dominate
    return np.clip(cot, -1e3, 1e3)


def arap(
    points: np.ndarray,
    tri: np.ndarray,
    init: np.ndarray,
    fixed: np.ndarray,
    *,
    scale: np.ndarray | None = None,
    iterations: int = ARAP_ITERATIONS,
    targets: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """As-rigid-as-possible map (Liu et al. 2008) with some vertices fixed.

    Args:
        points: ``(N, 3)``; ``tri``: ``(M, 3)``; ``init``: ``(N, 2)`` starting UVs, whose
            ``fixed`` rows (``(K,)`` indices, ``K >= 1``) are kept.
        scale: ``(M,)`` target linear size of each triangle (1 = its 3D size).
    Minimises ``sum_T sum_edges cot / 2 |(u_i - u_j) - R_T s_T (x_i - x_j)|^2`` over the UVs
    and per-triangle rotations ``R_T``, alternating a closed-form rotation per triangle
    (SVD, reflections excluded) and one sparse solve with the factorised cotangent Laplacian.
    """
    n, m = len(points), len(tri)
    local = triangle_frames(points[tri])
    if scale is not None:
        local = local * scale[:, None, None]
    if targets is not None:  # rows with finite targets replace the triangle's own shape
        given = np.isfinite(targets).all(axis=(1, 2))
        local[given] = targets[given]
    cot = _cotangents(local)
    if weights is not None:
        cot = cot * weights[:, None]
    # edge k of a triangle joins corners i = k+1 and j = k+2 (opposite corner k)
    ei = tri[:, [1, 2, 0]]  # (M, 3)
    ej = tri[:, [2, 0, 1]]
    dx = local[:, [1, 2, 0]] - local[:, [2, 0, 1]]  # (M, 3, 2): x_i - x_j
    w = 0.5 * cot
    L = sp.coo_matrix(
        (
            np.concatenate([w, w, -w, -w], axis=None),
            (
                np.concatenate([ei, ej, ei, ej], axis=None),
                np.concatenate([ei, ej, ej, ei], axis=None),
            ),
        ),
        shape=(n, n),
    ).tocsr()
    # rhs b = D r, r the rotated edge vectors (3M, 2): +w to vertex i, -w to vertex j
    D = sp.coo_matrix(
        (
            np.concatenate([w.ravel(), -w.ravel()]),
            (np.concatenate([ei.ravel(), ej.ravel()]), np.tile(np.arange(3 * m), 2)),
        ),
        shape=(n, 3 * m),
    ).tocsr()
    fixed = np.asarray(fixed)
    free = np.setdiff1d(np.arange(n), fixed)
    solver = splu(L[free][:, free].tocsc())
    L_fixed = L[free][:, fixed]
    U = np.array(init, dtype=np.float64)
    for _ in range(iterations):
        du = U[ei] - U[ej]  # (M, 3, 2)
        S = np.einsum("mk,mka,mkb->mab", cot, du, dx)  # (M, 2, 2) covariance
        u_, _, vt = np.linalg.svd(S)
        flip = np.linalg.det(u_ @ vt) < 0
        u_[flip, :, 1] *= -1
        R = u_ @ vt
        r = np.einsum("mab,mkb->mka", R, dx).reshape(3 * m, 2)
        U[free] = solver.solve(D[free] @ r - L_fixed @ U[fixed])
    return U


def untangle(uv: np.ndarray, tri: np.ndarray, fixed: np.ndarray, rounds: int = 200) -> np.ndarray:
    """Unfold flipped triangles: move the free vertices within two rings of a flipped
    triangle to the mean of their neighbours (Tutte's barycentric step, which cannot fold
    a neighbourhood whose rim is convex), until none is flipped or ``rounds`` pass.

    Args: uv ``(N, 2)``; tri ``(M, 3)``; fixed ``(N,)`` bool, vertices not to move.
    ARAP keeps almost every triangle's orientation but not all: on FLAME 3 small faces
    behind the ears flip (one of them a needle), and this step unfolds them locally.
    """
    uv = uv.copy()
    n = len(uv)
    edges, _, _ = unique_edges(tri)
    A = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    A = (A + A.T).tocsr()
    degree = np.asarray(A.sum(axis=1)).ravel()
    for _ in range(rounds):
        flipped = uv_areas(uv[tri]) <= 0
        if not flipped.any():
            break
        move = np.zeros(n, bool)
        move[tri[flipped].ravel()] = True
        for _ in range(2):
            move[tri[move[tri].any(axis=1)].ravel()] = True
        move &= ~fixed
        mean = (A @ uv) / np.maximum(degree, 1)[:, None]
        uv[move] = mean[move]
    return uv
