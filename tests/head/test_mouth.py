"""The mouth: boundary loops, the cavity that closes the mouth loop, on toy and real meshes.

Real FLAME 2023 Open topology (same faces as FLAME 2020): the head surface has two open
loops, the neck cut (30 vertices) and the mouth opening (32). The template keeps the 128
inner-lip faces around the mouth loop and closes it with 30 cavity faces (120 after
subdivision), so that its only boundary is the neck cut.
"""

import numpy as np
import pytest
import scipy.sparse as sp

from optimizer.head import TemplateConfig, prepare_template
from optimizer.head.mesh import boundary_loops, grow_rings, unique_edges
from optimizer.head.mouth import cavity_uv_faces, mouth_cavity_faces, neck_and_mouth_loops


def _directed_edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _annulus(inner, scale=3.0):
    """A flat ring in z = 0, all normals +z: the ``(L, 2)`` polygon ``inner`` (star-shaped
    about the origin) joined by a quad strip to its copy scaled by ``scale``."""
    L = len(inner)
    v = np.concatenate([inner, scale * inner])
    v = np.concatenate([v, np.zeros((2 * L, 1))], 1)
    i = np.arange(L)
    j = (i + 1) % L
    faces = np.concatenate([np.stack([i, j, L + i], 1), np.stack([j, L + j, L + i], 1)])
    n = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])[:, 2]
    faces[n < 0] = faces[n < 0][:, ::-1]
    return v, faces


def _mouth_like_polygon(L=32):
    # wide in x like a mouth, upper and lower halves of different curvature, uneven spacing
    t = np.linspace(0, 2 * np.pi, L, endpoint=False) + 0.05 * np.sin(
        3 * np.linspace(0, 2 * np.pi, L, endpoint=False)
    )
    return np.stack([1.0 * np.cos(t), np.where(np.sin(t) > 0, 0.35, 0.2) * np.sin(t)], 1)


def test_boundary_loops_of_a_ring():
    v, f = _annulus(_mouth_like_polygon())
    loops = boundary_loops(f)
    assert [len(loop) for loop in loops] == [32, 32] and loops[0][0] == 0 and loops[1][0] == 32
    directed = {tuple(e) for e in _directed_edges(f).tolist()}
    for loop in loops:
        # ordered as the faces traverse it, starting at its smallest vertex
        assert loop[0] == loop.min()
        assert all((a, b) in directed for a, b in zip(loop, np.roll(loop, -1)))
    # two fans sharing one vertex: that vertex starts two open edges
    bowtie = np.array([[0, 1, 2], [0, 3, 4]])
    with pytest.raises(ValueError, match="boundary vertex 0"):
        boundary_loops(bowtie)


def test_cavity_closes_a_planar_hole_exactly_once():
    inner = _mouth_like_polygon()
    v, f = _annulus(inner)
    loops = boundary_loops(f)
    hole = loops[0]  # the inner polygon: vertices 0..31
    cavity = mouth_cavity_faces(v, hole)
    assert cavity.shape == (30, 3)
    closed = np.concatenate([f, cavity])
    assert [loop[0] for loop in boundary_loops(closed)] == [32]  # the outer edge only
    # every directed edge once: the cavity uses each hole edge against the ring's faces
    directed = _directed_edges(closed)
    assert len(np.unique(directed, axis=0)) == len(directed)
    # it covers the hole without overlap: same orientation as the ring (+z) and the
    # triangle areas add up to the polygon's (shoelace) area
    cross = np.cross(v[cavity[:, 1]] - v[cavity[:, 0]], v[cavity[:, 2]] - v[cavity[:, 0]])
    assert (cross[:, 2] > 0).all()
    x, y = inner.T
    shoelace = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    np.testing.assert_allclose(0.5 * cross[:, 2].sum(), shoelace, rtol=1e-12)
    # a strip: every cavity face joins the upper and the lower half (corners aside)
    corners = {int(hole[np.argmin(v[hole, 0])]), int(hole[np.argmax(v[hole, 0])])}
    upper = set(hole[v[hole, 1] > 0].tolist()) - corners
    lower = set(hole[v[hole, 1] < 0].tolist()) - corners
    for face in cavity.tolist():
        assert set(face) & corners or (set(face) & upper and set(face) & lower)
    # deterministic, and the same faces whichever vertex the loop starts at
    again = mouth_cavity_faces(v, np.roll(hole, 7))
    assert {tuple(np.roll(t, -np.argmin(t))) for t in again.tolist()} == {
        tuple(np.roll(t, -np.argmin(t))) for t in cavity.tolist()
    }


def test_cavity_uvs_are_the_lip_corners():
    v, f = _annulus(_mouth_like_polygon())
    uv_faces = np.arange(3 * len(f)).reshape(-1, 3)  # every corner its own UV (all seams)
    hole = boundary_loops(f)[0]
    cavity = mouth_cavity_faces(v, hole)
    cav_uv = cavity_uv_faces(f, uv_faces, hole, cavity)
    for k, a in enumerate(hole.tolist()):
        b = int(hole[(k + 1) % len(hole)])
        face, corner = next(
            (i, c)
            for i, t in enumerate(f.tolist())
            for c in range(3)
            if t[c] == a and t[(c + 1) % 3] == b
        )
        assert (cav_uv[cavity == a] == uv_faces[face, corner]).all()


# --- the real FLAME topology ---------------------------------------------------------------


@pytest.fixture(scope="module")
def real(flame_partial_arrays):
    a = flame_partial_arrays
    head = ~a.regions["eyeballs"]
    head_faces = a.faces[head[a.faces].all(1)]
    neck, mouth = neck_and_mouth_loops(a.v_template, head_faces)
    return a, head_faces, neck, mouth, prepare_template(a)


def test_flame_has_a_neck_loop_and_a_mouth_loop(real):
    a, head_faces, neck, mouth, _ = real
    v = a.v_template
    assert len(boundary_loops(head_faces)) == 2
    assert (len(neck), len(mouth)) == (30, 32)
    assert v[neck, 1].max() < v[mouth, 1].min() - 0.05  # the cut is far below the lips


def test_template_has_only_the_neck_cut_open(real):
    a, _, _, mouth, t = real
    h = t.head
    v, f = t.base_vertices, h.faces
    eyes = h.regions["eyeballs"]
    head_faces = f[~eyes[f].any(1)]
    loops = boundary_loops(head_faces)
    assert len(loops) == 1
    lowest_lip = a.v_template[mouth, 1].min()
    print(
        f"template: one open loop of {len(loops[0])} vertices, highest at y = {v[loops[0], 1].max():.3f} m "
        f"(lowest lip vertex {lowest_lip:.3f} m); {t.cavity.sum()} cavity faces"
    )
    assert len(loops[0]) == 2 * 26  # the 26-vertex cut the lower neck leaves, subdivided
    assert v[loops[0], 1].max() < lowest_lip - 0.04  # below the chin (-0.086 m on FLAME)
    # manifold and consistently oriented: no edge in three faces, no directed edge twice
    _, _, counts = unique_edges(head_faces)
    assert counts.max() == 2
    directed = _directed_edges(head_faces)
    assert len(np.unique(directed, axis=0)) == len(directed)
    # 30 cavity faces, each split in four, facing forwards out of the mouth
    assert t.cavity.sum() == 4 * 30 and t.cavity[-120:].all()
    cav = f[t.cavity]
    normal = np.cross(v[cav[:, 1]] - v[cav[:, 0]], v[cav[:, 2]] - v[cav[:, 0]])
    assert (normal[:, 2] > 0).all()
    # the eyeballs stay two closed, unsubdivided spheres
    assert eyes.sum() == 2 * 546 and eyes[f].all(1).sum() == len(a.faces) - 7800
    assert boundary_loops(f[eyes[f].all(1)]) == []


def test_the_inner_lips_are_kept(real):
    """The 128 faces touching the mouth loop or its first ring (the inner lips, which the
    lower neck used to take) are in the template, each as its four subdivided children,
    found by vertex position."""
    a, head_faces, _, mouth, t = real
    v = a.v_template
    ring = np.zeros(a.num_vertices, bool)
    ring[mouth] = True
    ring = grow_rings(ring, head_faces, 1)
    lips = head_faces[ring[head_faces].any(1)]
    assert len(lips) == 128
    where = {tuple(p): i for i, p in enumerate(t.base_vertices.tolist())}

    def index(p):
        return where[tuple(p.tolist())]

    template_faces = {tuple(np.roll(x, -np.argmin(x))) for x in t.head.faces.tolist()}
    for i0, i1, i2 in lips.tolist():
        A, B, C = v[i0], v[i1], v[i2]
        ab, bc, ca = 0.5 * (A + B), 0.5 * (B + C), 0.5 * (C + A)
        for child in ((A, ab, ca), (ab, B, bc), (ca, ab, bc), (ca, bc, C)):
            ids = [index(p) for p in child]
            assert tuple(np.roll(ids, -np.argmin(ids))) in template_faces
    # the mouth's vertices are face, not neck (with and without the template)
    for regions, idx in ((a.regions, mouth), (t.head.regions, [index(v[m]) for m in mouth])):
        assert regions["face"][idx].all() and not regions["neck"][idx].any()
        assert not regions["lower_neck"][idx].any()


def test_closing_the_mouth_needs_no_new_uvs(flame_partial_arrays):
    a = flame_partial_arrays
    flat = TemplateConfig(subdivide=False, enlarge_strength=0.0)
    closed = prepare_template(a, flat)
    open_ = prepare_template(
        a, TemplateConfig(subdivide=False, enlarge_strength=0.0, close_mouth=False)
    )
    assert len(closed.head.faces) == len(open_.head.faces) + 30
    np.testing.assert_array_equal(closed.head.uv_coords, open_.head.uv_coords)
    # each cavity corner has a UV that a lip face gives the same vertex
    h = closed.head
    cav = closed.cavity
    uses = {(int(x), int(u)) for x, u in zip(h.faces[~cav].ravel(), h.uv_faces[~cav].ravel())}
    assert all(
        (int(x), int(u)) in uses for x, u in zip(h.faces[cav].ravel(), h.uv_faces[cav].ravel())
    )


def _open_jaw(t, drop):
    """Template vertices with the mouth opened by ``drop`` metres: vertices nearer (along the
    surface) to the lower half of the mouth loop than to the upper half move down, blended
    over 2 cm across the mouth corners and faded out 3 cm from the mouth (a stand-in for a
    jaw rotation; the fixture's synthetic skinning cannot tell the lips apart)."""
    from scipy.sparse.csgraph import dijkstra

    v, f = t.enlarged_vertices, t.head.faces
    eyes = t.head.regions["eyeballs"]
    lips = f[~t.cavity]
    _, mouth = neck_and_mouth_loops(v, lips[~eyes[lips].any(1)])
    L = len(mouth)
    c0, c1 = int(np.argmin(v[mouth, 0])), int(np.argmax(v[mouth, 0]))
    one = mouth[[(c0 + k) % L for k in range(1, (c1 - c0) % L)]]
    other = mouth[[(c1 + k) % L for k in range(1, (c0 - c1) % L)]]
    upper, lower = (one, other) if v[one, 1].mean() > v[other, 1].mean() else (other, one)
    edges, _, _ = unique_edges(lips)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    graph = sp.coo_matrix((length, (edges[:, 0], edges[:, 1])), shape=(len(v), len(v))).tocsr()
    d_up = dijkstra(graph, directed=False, indices=upper, min_only=True)
    d_low = dijkstra(graph, directed=False, indices=lower, min_only=True)
    with np.errstate(invalid="ignore"):  # inf - inf: vertices only the cavity reaches, and the eyes
        side = np.nan_to_num(d_up - d_low, nan=0.0, posinf=0.0, neginf=0.0)
    fade = np.exp(-0.5 * (np.linalg.norm(v - v[mouth].mean(0), axis=1) / 0.03) ** 2)
    w = np.clip(0.5 + side / 0.02, 0.0, 1.0) * fade * ~eyes
    out = v.copy()
    out[:, 1] -= drop * w
    return out


def _first_hits(vertices, faces, origins, direction):
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    directions = np.tile(direction, (len(origins), 1))
    loc, ray, tri = RayMeshIntersector(mesh).intersects_location(
        origins, directions, multiple_hits=True
    )
    first = np.full(len(origins), -1)
    dist = np.linalg.norm(loc - origins[ray], axis=1)
    order = np.lexsort((dist, ray))
    ray, tri = ray[order], tri[order]
    keep = np.unique(ray, return_index=True)[1]
    first[ray[keep]] = tri[keep]
    return first, mesh.face_normals


def test_views_through_an_open_mouth_meet_the_cavity(real):
    """Rays from 30 cm in front of the face, straight back through points of the mouth's
    interior (the cavity faces), with the jaw dropped 1.5 cm. Without the cavity some pass
    between the lips and first meet a surface from behind (the inside of the head); with
    it those meet the cavity first and no ray sees a back face."""
    t = real[4]
    v = _open_jaw(t, 0.015)
    f, cav = t.head.faces, t.cavity
    rng = np.random.default_rng(0)
    bary = rng.dirichlet([1.0, 1.0, 1.0], size=(cav.sum(), 4))
    targets = (v[f[cav]][:, None] * bary[..., None]).sum(2).reshape(-1, 3)
    direction = np.array([0.0, 0.0, -1.0])
    origins = targets - 0.3 * direction
    first_open, n_open = _first_hits(v, f[~cav], origins, direction)
    first_closed, n_closed = _first_hits(v, f, origins, direction)
    assert (first_open >= 0).all() and (first_closed >= 0).all()
    inside_open = n_open[first_open] @ direction > 0
    inside_closed = n_closed[first_closed] @ direction > 0
    on_cavity = cav[first_closed]
    print(
        f"{len(origins)} rays through the mouth: open mouth, {inside_open.sum()} see the inside of the head; "
        f"closed, {inside_closed.sum()} do and {on_cavity.sum()} meet the cavity first"
    )
    assert inside_open.sum() >= 30
    assert not inside_closed.any()
    assert on_cavity[inside_open].all()
