import numpy as np
import torch

from optimizer.head import HeadModel, TemplateConfig, prepare_template
from optimizer.head.mesh import unique_edges
from optimizer.head.subdivide import split_faces, subdivide_head


def test_split_faces_counts_and_orientation():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    faces = sphere.faces.astype(np.int64)
    V, F = len(sphere.vertices), len(faces)
    E = len(unique_edges(faces)[0])
    new, edges = split_faces(faces, np.ones(F, bool), V)
    assert len(new) == 4 * F and len(edges) == E
    v = np.concatenate([sphere.vertices, sphere.vertices[edges].mean(1)])
    fine = trimesh.Trimesh(v, new, process=False)
    assert fine.is_watertight and fine.is_winding_consistent
    assert fine.euler_number == sphere.euler_number
    assert fine.volume > 0  # orientation kept (outward)
    # partial split keeps unsplit faces unchanged, in place
    split = np.arange(F) % 2 == 0
    new, _ = split_faces(faces, split, V)
    assert len(new) == F + 3 * split.sum()
    assert np.array_equal(new[4], faces[1])


def test_subdivided_standin_interpolates_and_keeps_joints(standin):
    a = standin.arrays
    eyes = a.regions["eyeballs"]
    split = ~eyes[a.faces].any(1)
    sub, refit = subdivide_head(a, split, np.zeros(len(a.faces), bool))
    assert refit == 0.0
    V = a.num_vertices
    edges = split_faces(a.faces, split, V)[1]
    mid = slice(V, None)
    for key in ("v_template", "shapedirs", "exprdirs", "posedirs", "weights"):
        np.testing.assert_allclose(
            getattr(sub, key)[mid], getattr(a, key)[edges].mean(1), err_msg=key
        )
        np.testing.assert_array_equal(getattr(sub, key)[:V], getattr(a, key))
    for name, mask in a.regions.items():
        assert np.array_equal(sub.regions[name][mid], mask[edges[:, 0]] & mask[edges[:, 1]])
    # UV corners of every child are UV midpoints of the parent's corners
    parent_uv = a.uv_coords[a.uv_faces[split]]  # (Fs, 3, 2)
    order = np.repeat(np.arange(len(a.faces)), np.where(split, 4, 1))
    kids = sub.uv_coords[sub.uv_faces][np.isin(order, np.flatnonzero(split))].reshape(-1, 4, 3, 2)
    a_uv, b_uv, c_uv = parent_uv[:, 0], parent_uv[:, 1], parent_uv[:, 2]
    np.testing.assert_allclose(kids[:, 0, 1], 0.5 * (a_uv + b_uv))  # (a, ab, ca)
    np.testing.assert_allclose(kids[:, 3, 1], 0.5 * (b_uv + c_uv))  # (ca, bc, c)
    # joints identical for any coefficients; LBS at the original vertices identical
    rng = np.random.default_rng(0)
    coarse, fine = HeadModel(a, torch.float64), HeadModel(sub, torch.float64)
    shape = torch.as_tensor(rng.normal(size=(3, coarse.num_shape)), dtype=torch.float64)
    expr = torch.as_tensor(rng.normal(size=(3, coarse.num_expression)), dtype=torch.float64)
    pose = torch.as_tensor(rng.normal(size=(3, 5, 3)) * 0.5, dtype=torch.float64)
    vc, jc = coarse.articulate(shape, expr, pose)
    vf, jf = fine.articulate(shape, expr, pose)
    assert (jc - jf).abs().max() < 1e-12
    assert (vc - vf[:, :V]).abs().max() < 1e-12


def test_lower_neck_removal_refits_the_root_joint(flame_partial_arrays):
    a = flame_partial_arrays
    assert (a.J_regressor[0][a.regions["lower_neck"]] > 0).any()  # the fixture's root uses the cut
    template = prepare_template(a)
    # the ridge-regularised refit: micrometres of joint error for weights that stay small (the
    # exact minimum-norm fit cancels weights of hundreds to 1e5, which turn float32 rounding
    # and neck offsets into joint motion); measured 0.25 um, sum |w| = 11.3
    assert template.joint_refit_error < 1e-6
    assert np.abs(template.head.J_regressor[0]).sum() < 20
    coarse, fine = HeadModel(a, torch.float64), HeadModel(template.head, torch.float64)
    rng = np.random.default_rng(1)
    shape = torch.as_tensor(rng.normal(size=(4, coarse.num_shape)) * 2, dtype=torch.float64)
    expr = torch.as_tensor(rng.normal(size=(4, coarse.num_expression)) * 2, dtype=torch.float64)
    _, jc = coarse.articulate(shape, expr)
    _, jf = fine.articulate(shape, expr)
    print(f"joint change after removing the lower neck: {(jc - jf).abs().max().item():.3g} m")
    assert (jc - jf).abs().max() < 5e-6  # measured 1.4 um for coefficients of std 2


def test_counts_on_the_real_flame_topology(flame_partial_arrays):
    """Neural Head Avatars' template from FLAME 2020 has 16,227 vertices / 32,392 faces
    (the figure the paper's supplement quotes); FLAME 2023 Open has the same 5,023 / 9,976
    topology. Both keep the 2,176 eyeball faces and split 4 x (7,800 head faces - lower
    neck + 30 mouth-cavity faces), the cavity subdivided with the rest. The lower neck is
    the neck loop's 4 rings, 276 faces (NHA's lower_neck_face_idcs.npy exactly) -> NHA's
    counts exactly. NHA's 30 cavity faces lie elsewhere (on the lip contact line, see
    ``mouth.py``) but add the same 29 interior edges. Without the cavity: 29 midpoints and
    120 faces fewer; with one ring of lower neck (116 faces) 160 faces more stay: 640
    faces, 80 original vertices and 240 midpoints more."""
    from optimizer.head.regions import derive_regions

    a = flame_partial_arrays
    t = prepare_template(a, TemplateConfig(enlarge_strength=0.0)).head
    print(
        f"subdivided FLAME template: {t.num_vertices} vertices, {len(t.faces)} faces "
        f"(Neural Head Avatars: 16,227 / 32,392)"
    )
    assert (t.num_vertices, len(t.faces)) == (16227, 32392)
    assert t.regions["eyeballs"].sum() == 2 * 546  # eyeballs not subdivided
    assert not t.regions["lower_neck"].any()  # lower neck removed
    assert t.uv_faces.shape == t.faces.shape
    open_mouth = prepare_template(a, TemplateConfig(close_mouth=False, enlarge_strength=0.0)).head
    assert (open_mouth.num_vertices, len(open_mouth.faces)) == (16227 - 29, 32392 - 120)
    one_ring = a.replace(regions=derive_regions(a.v_template, a.faces, neck_rings=1))
    thin = prepare_template(one_ring, TemplateConfig(enlarge_strength=0.0)).head
    assert (thin.num_vertices, len(thin.faces)) == (16227 + 320, 32392 + 640)
