"""The FLAME head layout (optimizer/head/uv_layout.py, with uv_maps.py and uv_measures.py), measured on the
real topology."""

import numpy as np
import pytest

from optimizer import load_head_model
from optimizer.head.mesh import unique_edges
from optimizer.head.regions import derive_regions, eye_frame
from optimizer.head.uv import build_uv_atlas
from optimizer.head.uv_layout import flame_head_layout, is_flame_topology, split_corners
from optimizer.head.uv_maps import arap, lscm
from optimizer.head.uv_measures import coverage_count, draw_layout, face_stretch, layout_measures
from tests.flame_files import random_flame, write_flame2023, write_npz


@pytest.fixture(scope="module")
def real(flame_partial):
    v = flame_partial["v_template"].astype(np.float64)
    f = flame_partial["faces"].astype(np.int64)
    vt, ft = flame_head_layout(v, f)
    return v, f, vt, ft, derive_regions(v, f)


@pytest.fixture(scope="module")
def measures(real):
    v, f, vt, ft, regions = real
    return layout_measures(v, f, vt, ft, regions)


def test_face_has_no_seam_and_the_layout_is_valid(measures):
    m = measures
    assert m.seam_edges_in_face == 0
    assert m.charts == 5  # the head and four eyeball caps
    assert m.flipped == 0
    assert m.in_unit_square
    assert m.max_coverage == 1  # no two triangles over one texel centre: charts do not overlap


def test_face_share_and_stretch(measures):
    """Bounds a little looser than measured (face 28.6 % of the UV area, 17.8 % of the square;
    xatlas gives the face 21.6 % / 13.3 %), and the face nearly conformal."""
    m = measures
    assert m.face_share_of_uv > 0.25
    assert m.face_share_of_square > 0.165
    p50, p90, p99 = m.anisotropy["face"]
    assert p50 < 1.08 and p90 < 1.2 and p99 < 2.0  # measured 1.05, 1.15, 1.79
    p50, p90, p99 = m.anisotropy["head"]
    assert p50 < 1.6 and p90 < 2.8 and p99 < 5.2  # measured 1.52, 2.59, 4.78
    lo, mid, hi = m.area_scale["face"]  # texel density on the face, relative to the head's mean
    assert 1.15 < mid < 1.5 and lo > 0.35 and hi < 2.3  # measured 0.48, 1.39, 2.08


def test_seams_run_only_up_the_back_and_around_the_eyeballs(real):
    v, f, vt, ft, regions = real
    # vertices on a seam: their corners carry more than one distinct UV
    uv_of = {}
    for face, corners in zip(f, ft):
        for a, ua in zip(face, corners):
            uv_of.setdefault(a, set()).add(tuple(vt[ua]))
    split = np.array([len(uv_of.get(i, ())) > 1 for i in range(len(v))])
    origin, unit = eye_frame(v, f)
    p = (v - origin) / unit
    on_seam = split & ~regions["eyeballs"]
    assert on_seam.sum() > 20
    assert np.abs(p[on_seam, 0]).max() < 0.1  # the midline
    assert p[on_seam, 2].max() < -0.5  # behind the forehead
    assert not (on_seam & (regions["face"] | regions["forehead"])).any()


def test_the_layout_is_deterministic(real, flame_partial):
    v, f, vt, ft, _ = real
    vt2, ft2 = flame_head_layout(v.copy(), f.copy())
    np.testing.assert_array_equal(vt, vt2)
    np.testing.assert_array_equal(ft, ft2)


def test_xatlas_cuts_the_face(real):
    """The reason for the head layout: today's atlas puts seams across the face."""
    v, f, _, _, regions = real
    vt, ft = build_uv_atlas(v, f)
    m = layout_measures(v, f, vt, ft, regions, coverage_size=256)
    assert m.charts > 100 and m.seam_edges_in_face > 100  # measured 132 charts, 465 edges


def test_flame_topology_is_recognised(flame_partial):
    f = flame_partial["faces"].astype(np.int64)
    assert is_flame_topology(f, 5023)
    assert not is_flame_topology(f[1:], 5023)
    g = f.copy()
    g[0] = [0, 1, 2]  # same sizes, other structure
    assert not is_flame_topology(g, 5023)
    model = random_flame()
    assert not is_flame_topology(model["f"].astype(np.int64), len(model["v_template"]))


def _plane_mesh(n=7, seed=0):
    """A jittered grid triangulated, ``(points2 (N, 2), tri (M, 3))``, counter-clockwise."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    pts = np.stack([x.ravel(), y.ravel()], 1) + rng.uniform(-0.2, 0.2, size=(n * n, 2))
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
    )
    tri = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return pts, tri


def test_lscm_of_a_plane_is_a_similarity():
    pts, tri = _plane_mesh()
    rot = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    points = np.concatenate([pts, np.zeros((len(pts), 1))], 1) @ rot.T + [1.0, 2.0, 3.0]
    uv = lscm(points, tri, np.array([0, len(pts) - 1]), np.array([[0.0, 0.0], [1.0, 0.0]]))
    # the plane itself, up to a similarity: fit it by least squares and compare
    zc = uv[:, 0] + 1j * uv[:, 1]
    wc = pts[:, 0] + 1j * pts[:, 1]
    coef = np.linalg.lstsq(np.stack([wc, np.ones_like(wc)], 1), zc, rcond=None)[0]
    np.testing.assert_allclose(coef[0] * wc + coef[1], zc, atol=1e-9)


def test_arap_unrolls_a_cylinder_isometrically():
    pts, tri = _plane_mesh(9, seed=2)
    pts[:, 0] = np.round(pts[:, 0])  # columns on the rulings: every quad is planar, so the
    radius = 3.0  # triangulated cylinder is exactly developable
    theta = pts[:, 0] / radius  # a turn and a half of a radian: developable, not flat
    points = np.stack([radius * np.sin(theta), pts[:, 1], radius * np.cos(theta)], 1)
    init = lscm(points, tri, np.array([0, len(pts) - 1]), np.array([[0.0, 0.0], [0.5, 0.3]]))
    uv = arap(points, tri, init, np.array([0]), iterations=100)
    aniso, area, det = face_stretch(points, tri, uv[tri])
    np.testing.assert_allclose(aniso, 1.0, atol=1e-5)
    np.testing.assert_allclose(area, 1.0, atol=1e-5)
    # and the lengths themselves, not only up to the mean density: an isometry
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    np.testing.assert_allclose(
        np.linalg.norm(uv[e[:, 0]] - uv[e[:, 1]], axis=1),
        np.linalg.norm(points[e[:, 0]] - points[e[:, 1]], axis=1),
        rtol=1e-5,
    )
    assert (det > 0).all()


def test_split_corners_cuts_only_along_seams():
    faces = np.array([[0, 1, 2], [2, 1, 3], [2, 3, 4]])
    edges, _, _ = unique_edges(faces)
    none = split_corners(faces, np.zeros(len(edges), bool))
    assert none.max() + 1 == 5 and np.array_equal(none, np.array([[0, 1, 2], [2, 1, 3], [2, 3, 4]]))
    cut = np.array([tuple(e) == (1, 2) for e in edges])
    ids = split_corners(faces, cut)
    # vertices 1 and 2 each split in two (the cut edge runs between faces 0 and 1); 2 stays
    # joined across edge (2, 3) between faces 1 and 2
    assert ids.max() + 1 == 7
    assert ids[0, 1] != ids[1, 1] and ids[0, 2] != ids[1, 0] and ids[1, 0] == ids[2, 0]


def test_coverage_counts_overlaps():
    vt = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]])
    assert (
        coverage_count(vt, np.array([[0, 1, 2], [1, 3, 2]]), 64).max() == 1
    )  # two halves of a square
    assert coverage_count(vt, np.array([[0, 1, 2], [0, 1, 3]]), 64).max() == 2  # overlapping


def test_the_figure_is_drawn(real, tmp_path):
    v, f, vt, ft, regions = real
    from PIL import Image

    path = draw_layout(vt, ft, f, regions, tmp_path / "layout.png", size=256)
    image = np.asarray(Image.open(path))
    assert image.shape == (256, 256, 3) and (image != 255).any()


def test_load_head_model_says_which_uvs(
    tmp_path, capsys, standin_path, flame_partial_arrays, monkeypatch
):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    load_head_model(standin_path)
    assert "diffhead: UVs: from the model file" in capsys.readouterr().err
    # a non-FLAME mesh without UVs still gets the xatlas atlas
    head = load_head_model(write_flame2023(tmp_path / "m.pkl", random_flame()))
    err = capsys.readouterr().err
    assert "diffhead: UVs: xatlas atlas (" in err and " charts)" in err
    assert head.uv_faces.shape == head.faces.shape
    # the real FLAME topology without UVs: the head layout, cached beside the model
    a = flame_partial_arrays
    model = {
        "v_template": a.v_template,
        "f": a.faces.astype(np.uint32),
        "shapedirs": a.shapedirs,
        "posedirs": a.posedirs.reshape(len(a.v_template), 3, -1),
        "J_regressor": a.J_regressor,
        "weights": a.weights,
        "kintree_table": random_flame()["kintree_table"],
    }
    (tmp_path / "flame").mkdir()
    path = write_npz(tmp_path / "flame" / "flame.npz", model)
    head = load_head_model(path, num_shape=10)
    out = capsys.readouterr()
    assert "diffhead: UVs: head layout (FLAME topology, built from the mesh)" in out.err
    assert "UVs" not in out.out
    np.testing.assert_allclose(head.uv_coords.double().numpy(), a.uv_coords, atol=1e-6)
    np.testing.assert_array_equal(head.uv_faces.numpy(), a.uv_faces)
    assert list((tmp_path / "flame").glob("diffhead_uv_head_*.npz"))
    # a user's UV file wins, and is named
    np.savez(tmp_path / "FLAME_texture.npz", vt=a.uv_coords, ft=a.uv_faces)
    load_head_model(path, uv=tmp_path / "FLAME_texture.npz", num_shape=10)
    assert f"diffhead: UVs: {tmp_path / 'FLAME_texture.npz'}" in capsys.readouterr().err
