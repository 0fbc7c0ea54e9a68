import numpy as np
import pytest

from optimizer import load_head_model
from optimizer.head import HeadFileError
from optimizer.head.obj import read_obj, write_obj
from optimizer.head.uv import build_uv_atlas, read_uv_file, uv_atlas
from tests.flame_files import random_flame, write_flame2023, write_npz


def test_obj_and_npz_uv_files(tmp_path, standin):
    a = standin.arrays
    obj = write_obj(tmp_path / "head_template.obj", a.v_template, a.faces, a.uv_coords, a.uv_faces)
    vt, ft = read_uv_file(obj, a.faces)
    np.testing.assert_allclose(vt, a.uv_coords, atol=1e-6)
    np.testing.assert_array_equal(ft, a.uv_faces)
    npz = tmp_path / "FLAME_texture.npz"
    np.savez(npz, vt=a.uv_coords, ft=a.uv_faces)
    vt2, ft2 = read_uv_file(npz, a.faces)
    np.testing.assert_array_equal(ft2, a.uv_faces)
    # seams kept: some vertices have several UVs
    corners = np.unique(np.stack([a.faces.ravel(), a.uv_faces.ravel()], 1), axis=0)
    assert len(corners) > a.num_vertices


def test_uv_file_errors(tmp_path, standin):
    a = standin.arrays
    other = write_obj(
        tmp_path / "other.obj", a.v_template, a.faces[::-1], a.uv_coords, a.uv_faces[::-1]
    )
    with pytest.raises(HeadFileError, match="other.obj.*faces differ"):
        read_uv_file(other, a.faces)
    no_uv = write_obj(tmp_path / "plain.obj", a.v_template, a.faces)
    with pytest.raises(HeadFileError, match="plain.obj.*no 'vt'"):
        read_uv_file(no_uv, a.faces)
    with pytest.raises(HeadFileError, match="missing.obj"):
        read_uv_file(tmp_path / "missing.obj", a.faces)
    npz = tmp_path / "FLAME_texture.npz"
    np.savez(npz, vt=a.uv_coords)
    with pytest.raises(HeadFileError, match="missing 'vt'/'ft'"):
        read_uv_file(npz, a.faces)


def test_obj_round_trip(tmp_path, standin):
    a = standin.arrays
    path = write_obj(tmp_path / "m.obj", a.v_template, a.faces, a.uv_coords, a.uv_faces)
    v, f, vt, ft = read_obj(path)
    np.testing.assert_allclose(v, a.v_template, atol=1e-7)
    assert np.array_equal(f, a.faces) and np.array_equal(ft, a.uv_faces)


def test_xatlas_atlas_on_the_real_mesh_is_cached(tmp_path, flame_partial):
    v = flame_partial["v_template"].astype(float)
    f = flame_partial["faces"].astype(np.int64)
    vt, ft = uv_atlas(v, f, tmp_path)
    assert ft.shape == f.shape and vt.min() >= 0 and vt.max() <= 1
    cached = list(tmp_path.glob("diffhead_uv_atlas_*.npz"))
    assert len(cached) == 1
    stamp = cached[0].stat().st_mtime_ns
    vt2, ft2 = uv_atlas(v, f, tmp_path)
    assert cached[0].stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(vt, vt2)
    np.testing.assert_array_equal(ft, ft2)
    # charts are not degenerate: all but a few tiny faces (12 of 9,976 on FLAME, each about
    # 50 times smaller than the median face, which xatlas collapses) have UV area
    tri = vt[ft]
    area = 0.5 * np.abs(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    assert (area > 0).mean() > 0.998


def test_model_without_uvs_gets_a_cached_atlas(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    path = write_flame2023(tmp_path / "m.pkl", random_flame())
    head = load_head_model(path)
    assert head.uv_faces.shape == head.faces.shape
    assert list(tmp_path.glob("diffhead_uv_atlas_*.npz"))
    # read-only model folder: the atlas goes to the user cache instead
    ro = tmp_path / "ro"
    ro.mkdir()
    path2 = write_npz(ro / "m.npz", random_flame(seed=3))
    ro.chmod(0o555)
    try:
        load_head_model(path2)
    finally:
        ro.chmod(0o755)
    if not list(ro.glob("diffhead_uv_atlas_*.npz")):  # root may write anyway
        assert list((tmp_path / "cache" / "diffhead").glob("diffhead_uv_atlas_*.npz"))


def test_build_uv_atlas_keeps_face_order():
    model = random_flame()
    vt, ft = build_uv_atlas(model["v_template"], model["f"].astype(np.int64))
    assert ft.shape == model["f"].shape
