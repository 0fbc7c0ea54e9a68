"""A face-continuous UV layout for the FLAME topology, built from the mesh itself.

FLAME 2023 Open ships no UVs, and xatlas (``uv.build_uv_atlas``) cuts FLAME into 132 charts
with seams across the face, where the latent texture and its decoder show them and score
distillation cannot paint across them. This module builds a head-specific layout instead,
deterministically (no randomness; fixed pins, seam and iteration count), so the same mesh
gives the same UVs on every run; ``uv.head_layout`` caches it beside the model like the atlas.

Charts and seams (the only UV-discontinuous edges):

1. **Head**: FLAME's head surface is open at the neck and at the mouth. One seam runs from
   the back of the neck cut up the back of the head along the midline to the crown (the
   head vertex nearest the midline point 1.6 eye distances above the eyes and 0.6 behind
   them; the forehead region ends at 1.5). The path is a Dijkstra shortest path whose edge
   lengths grow with the distance from the mid-sagittal plane, ``l (1 + (|x| / 0.1 d)^2)``,
   so it stays on the midline (a plain geodesic slips round behind an ear). The mouth
   opening stays a hole inside the face chart (the mouth cavity faces added later reuse the
   lip vertices' UVs), so no seam leaves it.
2. **Eyeballs**: each eyeball (a separate closed component) is cut at its equator into a
   front and a back cap (the front pole looks along ``+z``); four small charts.

Parametrisation of the head chart:

a. the **face** (the ``face | forehead`` regions of :func:`regions.derive_regions`, a disc
   once the mouth is closed, c) by **LSCM** (least-squares conformal maps, Lévy et al. 2002:
   per triangle ``|W_T U|^2`` with ``W_T`` the triangle's complex edge vectors in its own
   plane, two boundary vertices pinned), scaled to its 3D area times ``FACE_SCALE^2``;
b. the whole head by **ARAP** (as-rigid-as-possible, Liu et al. 2008: alternating
   per-triangle best rotations and one cotangent-Laplacian solve, factorised once), started
   from LSCM with the face pinned to (a); the face triangles' targets are their shapes in
   (a), ten times as stiff as the rest, whose targets are their 3D shapes. The face keeps
   its nearly conformal, nearly uniform map; the scalp, ears and neck take up the
   curvature. The lower neck, which the template removes (``template.py``), is given half
   the linear scale. ARAP leaves 3 small faces behind the ears folded; a local Tutte step
   (:func:`untangle`) unfolds them.
c. for the flattening only, the mouth is closed by a 30-face strip between the lips
   (without it the inner lips fold over the outer ones in UV); the mouth's rim is then a
   simple polygon in UV, which the mouth cavity faces added later can cover.

Why this and not one map of the whole head: a conformal map of a surface that is nearly a
sphere scales area by orders of magnitude (LSCM of the whole cut head gives the face 5.4 %
of the chart against 21.7 % of the surface, and the neck tens of times the face's texel
density); plain ARAP over the whole head evens area out but bends the face (face
anisotropy p50 about 1.3 in trials on this mesh). Keeping the face's own LSCM map (1.02 /
1.08 alone) as stiff ARAP targets and relaxing the rest around it gives 1.05 / 1.15.

Why scipy and not libigl: ``pip download libigl`` works (2.6.3, a 14 MB wheel) and it has
LSCM and ARAP, but each is about 40 lines over ``scipy.sparse`` here, the combination used
(LSCM with many pins, ARAP with per-triangle targets, weights and scales) is not one libigl
call, and scipy is already a dependency; so no new dependency. Both solvers are checked
against exact references in the tests (a plane: LSCM is a similarity; a developable
cylinder: ARAP is an isometry).

Packing: the head chart, face upright (eye-frame ``x`` to ``u``, ``y`` to ``v``), fills the
width of the unit square at the top; the four eyeball caps sit in a row below it, the
front caps (the irises) at twice the head's texel density, the back caps (hidden in the
sockets) at half.

Measures (:func:`layout_measures`), definitions: a *seam edge* is a mesh edge shared by two
faces whose UV corners differ at one of its ends. *Stretch*: per face, the singular values
``s1 >= s2`` of the Jacobian of the affine map from the triangle (in its own plane) to UV,
divided by the mean texel density ``sqrt(total UV area / total 3D area)`` over the faces
measured; the *anisotropy* ``s1 / s2`` (1 = conformal) and the *area scale* ``s1 s2``
(1 = the mean texel density); percentiles weighted by 3D area. On the real FLAME 2023 Open
mesh (``docs/uv_layout.md``, ``tests/head/test_uv_layout.py``; xatlas in brackets):

- 5 charts [132]; 127 seam edges [1,478], 0 with both ends in the face or forehead [465];
  no flipped triangle, all UVs in [0, 1], no texel centre under two triangles;
- the face and forehead take 28.6 % of the UV area [21.6 %] and 17.8 % of the unit square
  [13.3 %] (their share of the 3D surface: 21.7 %; ``FACE_SCALE = 1.2`` gives them 1.44
  times the density of the rest; the lower neck, which the template removes, half of it);
  62 % of the square is used [62 %];
- anisotropy p50 / p90 / p99: face 1.05 / 1.15 / 1.79, head 1.52 / 2.59 / 4.78 (the scalp
  and the neck's sides take the curvature) [xatlas, many small charts: 1.04 / 1.07 / 1.12];
- area scale p10 / p50 / p90: face 0.48 / 1.39 / 2.08 (the hidden inner lips and eye
  sockets are the low end), head 0.38 / 1.00 / 1.55 (measured with the 4-ring lower neck);
- built in 1 to 3 s (two shared CPU cores), cached like the atlas.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _components
from scipy.sparse.csgraph import dijkstra

from .mesh import boundary_loops, boundary_vertices, connected_components, unique_edges
from .mouth import neck_and_mouth_loops
from .regions import derive_regions, eye_frame
from .uv_maps import arap, areas3, lscm, untangle, uv_areas
from .uv_measures import draw_layout, layout_measures

__all__ = ["is_flame_topology", "flame_head_layout", "split_corners", "main"]

#: FLAME (2020, 2023, 2023 Open): 5023 vertices, 9976 faces; a head surface of 3931
#: vertices open at the neck (30 boundary edges) and the mouth (32), and two eyeballs of 546
FLAME_SIZES = (5023, 9976)
FLAME_COMPONENTS = (3931, 546, 546)
FLAME_HOLES = (30, 32)

#: linear texel density of the face relative to the rest of the head (its area share grows
#: with the square); 1.0 keeps the face at its share of the surface. See the module docstring.
FACE_SCALE = 1.2
LOWER_NECK_SCALE = 0.5
FACE_STIFFNESS = 10.0
MARGIN = 0.01  # UV units between charts and at the border


# --- topology ---------------------------------------------------------------------------


def is_flame_topology(faces: np.ndarray, num_vertices: int) -> bool:
    """Whether ``faces (F, 3)`` is FLAME's mesh: sizes, components and holes all FLAME's.

    Structural, so that every FLAME release (same topology, other mean shapes) passes and a
    mesh that only happens to have 5023 vertices does not.
    """
    faces = np.asarray(faces)
    if (num_vertices, len(faces)) != FLAME_SIZES or faces.ndim != 2 or faces.shape[1] != 3:
        return False
    labels = connected_components(faces, num_vertices)
    if tuple(np.bincount(labels)) != FLAME_COMPONENTS:
        return False
    head = faces[(labels[faces] == 0).all(axis=1)]
    try:
        loops = boundary_loops(head)
    except ValueError:  # a boundary that is not simple loops is not FLAME's
        return False
    return tuple(sorted(len(loop) for loop in loops)) == FLAME_HOLES


def split_corners(faces: np.ndarray, seams: np.ndarray) -> np.ndarray:
    """UV index of every face corner, ``(F, 3)``: corners of one vertex share a UV unless a
    seam separates them.

    Args:
        faces: ``(F, 3)`` vertex indices.
        seams: ``(E,)`` bool over ``unique_edges(faces)[0]``: the edges to cut along.
    Corners of one vertex in two faces across a non-seam edge are joined; the connected
    classes of corners are the UV vertices (numbered in order of their first corner).
    """
    F = len(faces)
    _, face_edges, _ = unique_edges(faces)
    slot_edge = face_edges.ravel()  # (3F,) edge of (face, slot), slot s = corners s -> s+1
    order = np.argsort(slot_edge, kind="stable")
    sorted_edges = slot_edge[order]
    pair = sorted_edges[1:] == sorted_edges[:-1]  # manifold: at most two faces per edge
    a, b = order[:-1][pair], order[1:][pair]
    keep = ~seams[sorted_edges[:-1][pair]]
    a, b = a[keep], b[keep]
    fa, sa, fb, sb = a // 3, a % 3, b // 3, b % 3
    links_a, links_b = [], []
    for shift in (0, 1):  # both ends of the shared edge
        ca = 3 * fa + (sa + shift) % 3
        vertex = faces[fa, (sa + shift) % 3]
        cb = np.where(faces[fb, sb] == vertex, 3 * fb + sb, 3 * fb + (sb + 1) % 3)
        links_a.append(ca)
        links_b.append(cb)
    ca, cb = np.concatenate(links_a), np.concatenate(links_b)
    G = sp.coo_matrix((np.ones(len(ca)), (ca, cb)), shape=(3 * F, 3 * F))
    _, labels = _components(G, directed=False)
    # renumber in order of first corner, so the numbering does not depend on scipy's
    first = np.full(labels.max() + 1, 3 * F)
    np.minimum.at(first, labels, np.arange(3 * F))
    rank = np.empty_like(first)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    return rank[labels].reshape(F, 3)


# --- the layout -------------------------------------------------------------------------


def _midline_seam(vertices, faces, head_faces, origin, unit) -> np.ndarray:
    """``(E,)`` bool over ``unique_edges(faces)``: the back seam, neck cut to crown."""
    V = len(vertices)
    p = (vertices - origin) / unit  # eye frame: x left, y up, z forwards, unit = eye distance
    neck, _ = neck_and_mouth_loops(vertices, head_faces)  # the lower hole
    behind = neck[p[neck, 2] < p[neck, 2].mean()]
    start = int(behind[np.argmin(np.abs(p[behind, 0]))])
    on_head = np.zeros(V, bool)
    on_head[head_faces.ravel()] = True
    head_idx = np.flatnonzero(on_head)
    crown = int(head_idx[np.argmin(np.linalg.norm(p[head_idx] - [0.0, 1.6, -0.6], axis=1))])
    edges, _, _ = unique_edges(faces)
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    off_mid = np.abs(p[edges, 0]).max(axis=1)
    weight = length * (1.0 + (off_mid / 0.1) ** 2)
    head_edge = on_head[edges].all(axis=1)
    G = sp.coo_matrix((weight[head_edge], (edges[head_edge, 0], edges[head_edge, 1])), shape=(V, V))
    _, pred = dijkstra(G.tocsr(), directed=False, indices=start, return_predecessors=True)
    path = [crown]
    while path[-1] != start:
        if pred[path[-1]] < 0:
            raise ValueError("head layout: the crown is not connected to the neck cut")
        path.append(int(pred[path[-1]]))
    key = {(min(a, b), max(a, b)) for a, b in zip(path[:-1], path[1:])}
    return np.array([(int(a), int(b)) in key for a, b in edges])


def _equator_seams(vertices, faces, eyeball: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Front-cap face mask ``(F,)`` of one eyeball (``(V,)`` mask) and the equator seam
    ``(E,)`` between its caps."""
    in_eye = eyeball[faces].all(axis=1)
    centre = vertices[eyeball].mean(0)
    front = in_eye & (vertices[faces].mean(1)[:, 2] > centre[2])
    edges, face_edges, _ = unique_edges(faces)
    touches_front = np.zeros(len(edges), bool)
    touches_back = np.zeros(len(edges), bool)
    touches_front[face_edges[front].ravel()] = True
    touches_back[face_edges[in_eye & ~front].ravel()] = True
    return front, touches_front & touches_back


def _chart_mesh(vertices, faces, uv_index, face_mask):
    """One chart's own mesh: ``(points (N, 3), tri (M, 3), uv_ids (N,))``."""
    ids, tri = np.unique(uv_index[face_mask], return_inverse=True)
    tri = tri.reshape(-1, 3)
    points = np.zeros((len(ids), 3))
    points[tri.ravel()] = vertices[faces[face_mask]].reshape(-1, 3)
    return points, tri, ids


def _chart_vertices(chart_faces: np.ndarray, tri: np.ndarray, n: int) -> np.ndarray:
    """``(n,)`` the mesh vertex of each chart vertex (``tri`` numbers ``chart_faces``'s corners)."""
    out = np.zeros(n, np.int64)
    out[tri.ravel()] = chart_faces.ravel()
    return out


def _far_pair(points: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """The two of ``candidates`` farthest apart (LSCM's two pins)."""
    c = points[candidates]
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return candidates[[i, j]]


def _close_hole(points: np.ndarray, tri: np.ndarray, loop_mask: np.ndarray) -> np.ndarray:
    """Faces ``(M + B - 2, 3)``: ``tri`` with the hole whose rim is ``loop_mask (N,)``
    closed by a zig-zag strip between its two halves (split at the rim's extremes in the
    direction of its longest extent: the mouth corners), oriented as the faces around it.

    Flattening with the mouth closed keeps its rim a simple, slit-like polygon in UV (with it
    open, FLAME's inner lips fold over the outer ones; a fan to the centre rounds the lips).
    """
    edges, face_edges, counts = unique_edges(tri)
    directed = np.stack([tri, np.roll(tri, -1, axis=1)], -1).reshape(-1, 2)  # (3M, 2) a -> b
    on_rim = (counts[face_edges.ravel()] == 1) & loop_mask[directed].all(axis=1)
    nxt = dict(zip(*directed[on_rim].T))  # the faces' direction around the hole
    c = points[loop_mask] - points[loop_mask].mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    start = min(nxt, key=lambda i: float(points[i] @ axis))
    ring = [start]
    while nxt[ring[-1]] != start:
        ring.append(int(nxt[ring[-1]]))
    ring = ring[::-1]  # the hole's faces run the other way round
    k = int(np.argmax(points[ring] @ axis))
    top, bottom = ring[: k + 1], ring[k:] + [ring[0]]  # both from `start` to the far corner
    bottom = bottom[::-1]
    i = j = 0
    strip = []
    while i < len(top) - 1 or j < len(bottom) - 1:
        # advance on the side whose next diagonal is shorter (ties: the top)
        go_top = j == len(bottom) - 1 or (
            i < len(top) - 1
            and np.linalg.norm(points[top[i + 1]] - points[bottom[j]])
            <= np.linalg.norm(points[top[i]] - points[bottom[j + 1]])
        )
        if go_top:
            strip.append((top[i], top[i + 1], bottom[j]))
            i += 1
        else:
            strip.append((top[i], bottom[j + 1], bottom[j]))
            j += 1
    strip = [t for t in strip if len(set(t)) == 3]
    return np.concatenate([tri, np.array(strip, np.int64).reshape(-1, 3)])


def _density(points, tri, uv) -> float:
    """Linear texel density ``sqrt(UV area / 3D area)``."""
    return math.sqrt(uv_areas(uv[tri]).sum() / areas3(points[tri]).sum())


def _upright(uv: np.ndarray, eye_xy: np.ndarray) -> np.ndarray:
    """Rotate ``uv (N, 2)`` (about its mean) to best match the eye-frame ``(x, y)`` of the
    same vertices, so that the face is upright with its left on ``+u``."""
    a = uv - uv.mean(0)
    b = eye_xy - eye_xy.mean(0)
    u_, _, vt = np.linalg.svd(a.T @ b)
    R = u_ @ vt
    if np.linalg.det(R) < 0:  # LSCM keeps orientation; a reflection here means a mirrored fit
        u_[:, 1] *= -1
        R = u_ @ vt
    return a @ R


def _cap_chart(vertices, faces, uv_index, mask):
    """One eyeball cap flattened: LSCM then ARAP; ``(uv (N, 2) at unit density, ids)``."""
    points, tri, ids = _chart_mesh(vertices, faces, uv_index, mask)
    rim = np.flatnonzero(boundary_vertices(tri, len(points)))
    pins = _far_pair(points, rim)
    uv = lscm(points, tri, pins, np.array([[0.0, 0.0], [1.0, 0.0]]))
    uv = arap(points, tri, uv, pins[:1])
    uv = uv / _density(points, tri, uv)
    return uv - uv.min(0), ids


def flame_head_layout(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The head layout of the module docstring for a FLAME-topology mesh.

    Args:
        vertices: ``(5023, 3)`` the mean shape (``v_template``); faces: ``(9976, 3)``.
    Returns ``(vt (T, 2), ft (F, 3))``, UVs per face corner in the order of ``faces``, in
    ``[0, 1]``, ``v`` up.
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    if not is_flame_topology(faces, len(vertices)):
        raise ValueError(
            f"head layout: not the FLAME topology ({len(vertices)} vertices, {len(faces)} faces)"
        )
    regions = derive_regions(vertices, faces)
    origin, unit = eye_frame(vertices, faces)
    head_mask = ~regions["eyeballs"][faces].all(axis=1)
    head_faces = faces[head_mask]

    # 1. seams: the back midline of the head, each eyeball's equator
    seams = _midline_seam(vertices, faces, head_faces, origin, unit)
    fronts = []
    for side in ("left_eyeball", "right_eyeball"):
        front, equator = _equator_seams(vertices, faces, regions[side])
        fronts.append(front)
        seams |= equator
    uv_index = split_corners(faces, seams)
    vt = np.zeros((uv_index.max() + 1, 2))

    # 2. the face by LSCM, at FACE_SCALE times the 3D size
    points, tri, ids = _chart_mesh(vertices, faces, uv_index, head_mask)
    tri_face = (regions["face"] | regions["forehead"])[head_faces].all(axis=1)
    # the mouth closed by a strip of faces, for the flattening only
    mouth = np.zeros(len(points), bool)
    mouth[boundary_vertices(tri, len(points))] = True
    mouth &= (regions["face"] | regions["forehead"])[
        _chart_vertices(faces[head_mask], tri, len(points))
    ]
    tri_closed = _close_hole(points, tri, mouth)
    tri_face = np.concatenate([tri_face, np.ones(len(tri_closed) - len(tri), bool)])
    face_ids, face_tri = np.unique(tri_closed[tri_face], return_inverse=True)
    face_tri = face_tri.reshape(-1, 3)
    face_points = points[face_ids]
    rim = np.flatnonzero(boundary_vertices(face_tri, len(face_ids)))
    # pins at the rim's extremes left and right (the temples): symmetric, far apart
    rim_x = ((face_points[rim] - origin) / unit)[:, 0]
    pins = rim[[np.argmin(rim_x), np.argmax(rim_x)]]
    face_uv = lscm(face_points, face_tri, pins, np.array([[0.0, 0.0], [1.0, 0.0]]))
    face_uv *= FACE_SCALE / _density(face_points, face_tri, face_uv)
    face_uv = _upright(face_uv, ((face_points - origin) / unit)[:, :2] * unit)

    # 3. the rest of the head: LSCM with the face pinned, relaxed by ARAP around it
    init = lscm(points, tri_closed, face_ids, face_uv)
    lower = np.concatenate(
        [regions["lower_neck"][head_faces].any(axis=1), np.zeros(len(tri_closed) - len(tri), bool)]
    )
    scale = np.where(lower, LOWER_NECK_SCALE, 1.0)
    # the face's LSCM triangles as ARAP targets, ten times as stiff as the rest: the face
    # keeps its shape while its staircase rim rounds off (fixing the face's vertices
    # instead folds a few faces in the rim's concave corners)
    targets = np.full((len(tri_closed), 3, 2), np.nan)
    index_in_face = np.zeros(len(points), np.int64)
    index_in_face[face_ids] = np.arange(len(face_ids))
    targets[tri_face] = face_uv[index_in_face[tri_closed[tri_face]]]
    weights = np.where(tri_face, FACE_STIFFNESS, 1.0)
    pin = face_ids[pins[:1]]
    head_uv = arap(points, tri_closed, init, pin, scale=scale, targets=targets, weights=weights)
    fixed = np.zeros(len(points), bool)
    fixed[pin] = True
    head_uv = untangle(head_uv, tri_closed, fixed)

    # 4. the eyeball caps
    caps = []
    for front, side in zip(fronts, ("left_eyeball", "right_eyeball")):
        in_eye = regions[side][faces].all(axis=1)
        for mask, density in ((front, 2.0), (in_eye & ~front, 0.5)):
            uv, cap_ids = _cap_chart(vertices, faces, uv_index, mask)
            caps.append((uv * density, cap_ids))

    # 5. pack: head across the top, caps in a row below, one common scale
    _pack(vt, head_uv, ids, caps)
    return vt, uv_index


def _pack(vt: np.ndarray, head_uv: np.ndarray, head_ids: np.ndarray, caps) -> None:
    """Place the charts into ``vt`` in ``[0, 1]``: the head chart ``head_uv`` (its UV indices
    ``head_ids``) centred across the top, the ``caps`` (``(uv, ids)`` each) in a row below, one
    common scale, :data:`MARGIN` between charts and at the border."""
    head_uv = head_uv - head_uv.min(0)
    head_w, head_h = head_uv.max(0)
    cap_w = sum(uv[:, 0].max() for uv, _ in caps)
    cap_h = max(uv[:, 1].max() for uv, _ in caps)
    usable = 1.0 - 2 * MARGIN
    s = min(
        usable / head_w,
        (usable - MARGIN - cap_h * usable / head_w) / head_h,
        (usable - 3 * MARGIN) / max(cap_w, 1e-12),
    )
    s = min(s, (usable - MARGIN) / (head_h + cap_h))
    vt[head_ids] = head_uv * s + [MARGIN + (usable - head_w * s) / 2, 1.0 - MARGIN - head_h * s]
    x = MARGIN
    for uv, cap_ids in caps:
        vt[cap_ids] = uv * s + [x, MARGIN]
        x += uv[:, 0].max() * s + MARGIN


def main(argv: list[str] | None = None) -> int:
    """``python -m optimizer.head.uv_layout MODEL [OUT.png]``: build the layout of a FLAME
    model file, print its measures (JSON) and, with ``OUT.png``, draw it (the figure of
    ``docs/uv_layout.md``)."""
    import argparse
    import json

    from .flame_file import HeadFileError, read_head_file

    parser = argparse.ArgumentParser(
        prog="python -m optimizer.head.uv_layout", description=main.__doc__
    )
    parser.add_argument("model", help="FLAME .pkl / .npz (or an .npz with v_template and faces)")
    parser.add_argument("out", nargs="?", help="PNG to draw the layout into")
    args = parser.parse_args(argv)
    try:
        arrays = read_head_file(args.model)
        vertices, faces = arrays.v_template, arrays.faces
    except HeadFileError:  # e.g. a mesh-only extract: v_template and faces
        with np.load(args.model, allow_pickle=False) as z:
            vertices, faces = z["v_template"].astype(np.float64), z["faces"].astype(np.int64)
    vt, ft = flame_head_layout(vertices, faces)
    regions = derive_regions(vertices, faces)
    print(
        json.dumps(dataclasses.asdict(layout_measures(vertices, faces, vt, ft, regions)), indent=1)
    )
    if args.out:
        draw_layout(vt, ft, faces, regions, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
