import numpy as np
import pytest

from optimizer.head import TemplateConfig, prepare_template
from optimizer.head.mesh import uniform_laplacian, vertex_normals
from optimizer.head.template import enlarge_offsets
from tests.mesh_checks import edge_face_crossings


@pytest.fixture(scope="module")
def real_template(flame_partial_arrays):
    return prepare_template(flame_partial_arrays)


def _head_faces(t):
    return t.head.faces[~t.head.regions["eyeballs"][t.head.faces].any(1)]


def test_enlargement_on_the_real_mesh_is_outward_smooth_and_folds_nothing(real_template):
    t = real_template
    base, faces = t.base_vertices, _head_faces(t)
    head = ~t.head.regions["eyeballs"]
    off = t.enlarge
    mag = np.linalg.norm(off, axis=1)
    normals = vertex_normals(base, faces)
    cos = (off * normals).sum(1)[head] / np.maximum(mag[head], 1e-12)
    weighted_cos = (cos * mag[head]).sum() / mag[head].sum()
    L = uniform_laplacian(faces, len(base))

    def roughness(field):
        return (
            np.linalg.norm(L @ field, axis=1)[head].mean()
            / np.linalg.norm(field, axis=1)[head].mean()
        )

    # as smooth as a uniform offset along the surface normals (the smoothest "inflation" the
    # surface itself allows), and far smoother than the raw unsmoothed displacement
    uniform = roughness(normals)
    print(
        f"enlarged template: offsets mean {1e3 * mag[head].mean():.1f} mm, max {1e3 * mag.max():.1f} mm; "
        f"scalp {1e3 * mag[t.head.regions['scalp']].mean():.1f} mm, face {1e3 * mag[t.head.regions['face']].mean():.1f} mm; "
        f"outward {100 * (cos > 0).mean():.1f} %, magnitude-weighted cos to the normal {weighted_cos:.3f}; "
        f"roughness |L off|/|off| {roughness(off):.4f} (uniform normal offset {uniform:.4f})"
    )
    assert 0.003 < mag[head].mean() < 0.02
    assert (
        mag[t.head.regions["scalp"]].mean() > mag[t.head.regions["face"]].mean()
    )  # room for hair and hats
    assert (cos > 0).mean() > 0.85 and weighted_cos > 0.75
    assert roughness(off) < uniform
    # no self-intersection that the base mesh does not already have: FLAME's lips and ears
    # already touch themselves slightly, and those contacts may shift by a fraction of a
    # millimetre, but nothing may cross anywhere else (head surface, eyeballs excluded)
    before = edge_face_crossings(base, faces)
    after = edge_face_crossings(base + off, faces)
    new = after - before
    centres = base[faces].mean(1)
    old_sites = centres[[f for _, f in before]]
    distance = np.array([np.linalg.norm(old_sites - centres[f], axis=1).min() for _, f in new])
    print(
        f"edge-face crossings: base {len(before)}, enlarged {len(after)}, "
        f"new {len(new)}, all within {1e3 * distance.max(initial=0):.2f} mm of a crossing of the base"
    )
    assert (distance < 1e-3).all()

    # no face flips
    def face_normals(v):
        tri = v[faces]
        return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])

    assert ((face_normals(base) * face_normals(base + off)).sum(1) > 0).all()


def test_eyeballs_move_rigidly_and_the_base_is_kept(real_template, flame_partial_arrays):
    flat = prepare_template(flame_partial_arrays, TemplateConfig(enlarge_strength=0.0))
    t = real_template
    for name in ("left_eyeball", "right_eyeball"):
        eye = t.head.regions[name]
        assert np.ptp(t.enlarge[eye], axis=0).max() < 1e-12
    np.testing.assert_array_equal(t.enlarged_vertices, t.base_vertices + t.enlarge)
    # the base is the subdivided FLAME mesh itself, not moved by the enlargement
    np.testing.assert_array_equal(t.base_vertices, flat.base_vertices)
    assert t.enlarge.any()


def test_strength_is_configurable(flame_partial_arrays):
    a = flame_partial_arrays
    eyes = a.regions["eyeballs"]
    one = enlarge_offsets(a.v_template, a.faces, 1.0, 40, eyeballs=eyes)
    two = enlarge_offsets(a.v_template, a.faces, 2.0, 40, eyeballs=eyes)
    np.testing.assert_allclose(two, 2 * one)
    assert not enlarge_offsets(a.v_template, a.faces, 0.0, 40).any()
    flat = prepare_template(a, TemplateConfig(enlarge_strength=0.0))
    assert not flat.enlarge.any()


def test_prior_weights(real_template):
    t = real_template
    r = t.head.regions
    assert np.allclose(t.prior_weights[r["scalp"]], 0.1)
    assert np.allclose(t.prior_weights[r["face"]], 0.5)
    assert np.allclose(t.prior_weights[r["forehead"]], 0.5)
    rest = ~(r["scalp"] | r["face"] | r["forehead"])
    assert np.allclose(t.prior_weights[rest], 1.0) and rest.any()


def test_standin_template(standin):
    t = prepare_template(standin.arrays)
    assert t.head.num_vertices > 3 * standin.num_vertices
    assert np.isfinite(t.enlarge).all() and np.linalg.norm(t.enlarge, axis=1).max() < 0.05
