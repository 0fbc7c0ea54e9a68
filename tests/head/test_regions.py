import pickle

import numpy as np
import pytest

from optimizer.head import HeadFileError
from optimizer.head.regions import REGION_NAMES, derive_regions, read_masks_file


def _landmarks(flame_partial, ringnet_static):
    v = flame_partial["v_template"].astype(float)
    f = flame_partial["faces"]
    tri = f[ringnet_static["lmk_face_idx"].astype(int)]
    points = (v[tri] * ringnet_static["lmk_b_coords"][:, :, None]).sum(1)
    return v, f, tri, points


def test_derived_regions_on_the_real_mesh(flame_partial, ringnet_static):
    v, f, tri, points = _landmarks(flame_partial, ringnet_static)
    r = derive_regions(v, f)
    assert set(REGION_NAMES) <= set(r)
    # FLAME's eyeballs: two closed components of 546 vertices, left eye at +x
    assert r["left_eyeball"].sum() == r["right_eyeball"].sum() == 546
    assert v[r["left_eyeball"], 0].mean() > 0 > v[r["right_eyeball"], 0].mean()
    head = ~r["eyeballs"]
    # all 51 RingNet facial landmarks (brows, nose, eyes, mouth) lie on the face region
    on_face = r["face"][tri].mean(1)
    assert (on_face >= 2 / 3).all(), np.flatnonzero(on_face < 2 / 3)
    # the forehead lies above the brows and in front; the scalp holds the crown and the back
    brow_top = points[:10, 1].max()
    assert r["forehead"].sum() > 100 and (v[r["forehead"], 1] > brow_top).all()
    assert r["scalp"][np.argmax(np.where(head, v[:, 1], -np.inf))]
    assert r["scalp"][np.argmin(np.where(head, v[:, 2], np.inf))]
    # the neck holds the lowest vertices; the lower neck is the band at the neck cut (the
    # neck loop and its 4 rings: 140 vertices, 276 faces, NHA's lower_neck_face_idcs.npy, a
    # fact checked once against it), not at the mouth loop (the old count, one ring of both
    # loops, was 244 faces: 128 of them inner lips)
    assert r["neck"][np.argmin(np.where(head, v[:, 1], np.inf))]
    lower_faces = r["lower_neck"][f].any(1)
    assert r["lower_neck"].sum() == 140 and lower_faces.sum() == 276
    lips = points[31:, 1].min()  # the lowest RingNet mouth landmark
    assert v[np.unique(f[lower_faces]), 1].max() < lips - 0.04
    assert (~r["lower_neck"] | r["neck"]).all()
    one = derive_regions(v, f, neck_rings=1)["lower_neck"]
    assert one.sum() == 60 and one[f].any(1).sum() == 116 and (one <= r["lower_neck"]).all()
    assert v[np.unique(f[one[f].any(1)]), 1].max() < lips - 0.06
    assert not (r["face"] & r["forehead"]).any() and not (r["face"] & r["scalp"]).any()
    assert not (r["eyeballs"] & (r["face"] | r["scalp"] | r["neck"])).any()


def test_derived_regions_on_the_standin(standin):
    for name in REGION_NAMES:
        assert standin.regions[name].any(), name
    assert standin.regions["eyeballs"].sum() == 2 * standin.regions["left_eyeball"].sum()


def test_masks_file(tmp_path, standin):
    V = standin.num_vertices
    masks = {
        "face": np.arange(10, 200),
        "scalp": np.arange(300, 400),
        "left_eyeball": np.arange(V - 20, V - 10),
        "right_eyeball": np.arange(V - 10, V),
    }
    path = tmp_path / "FLAME_masks.pkl"
    path.write_bytes(pickle.dumps(masks, protocol=2))
    r = read_masks_file(path, V)
    assert r["face"].sum() == 190 and r["eyeballs"].sum() == 20
    masks["face"] = np.array([V + 5])
    path.write_bytes(pickle.dumps(masks, protocol=2))
    with pytest.raises(HeadFileError, match="'face' indexes vertex"):
        read_masks_file(path, V)


def test_load_with_masks_prefers_the_file(tmp_path, standin_path, standin):
    from optimizer import load_head_model

    face = np.flatnonzero(standin.regions["face"])[:50]
    path = tmp_path / "FLAME_masks.pkl"
    path.write_bytes(pickle.dumps({"face": face}))
    head = load_head_model(standin_path, masks=path)
    assert np.array_equal(np.flatnonzero(head.regions["face"]), face)
    assert np.array_equal(head.regions["scalp"], standin.regions["scalp"])  # derived ones fill in


def test_masks_file_without_lower_neck_keeps_the_mouth(tmp_path, flame_partial_arrays):
    """``FLAME_masks.pkl`` has no ``lower_neck`` (its regions are face, neck, boundary,
    lips, ...): the lower neck is then derived, from the neck loop only, and the template
    made from that model keeps the inner lips and closes the mouth."""
    from optimizer import load_head_model
    from optimizer.head import prepare_template
    from optimizer.head.mesh import boundary_loops
    from optimizer.head.mouth import neck_and_mouth_loops

    a = flame_partial_arrays
    model = tmp_path / "flame.npz"
    np.savez(
        model,
        v_template=a.v_template,
        f=a.faces,
        shapedirs=np.concatenate([a.shapedirs, a.exprdirs], 2),
        num_shape=a.shapedirs.shape[2],
        posedirs=a.posedirs,
        J_regressor=a.J_regressor,
        weights=a.weights,
        kintree_table=np.stack([a.parents, np.arange(len(a.parents))]),
        vt=a.uv_coords,
        ft=a.uv_faces,
    )
    head = ~a.regions["eyeballs"]
    neck, mouth = neck_and_mouth_loops(a.v_template, a.faces[head[a.faces].all(1)])
    # a masks file in FLAME's layout: here the lips and a 'boundary' band at both loops
    lips = np.flatnonzero(
        a.regions["face"] & (a.v_template[:, 1] < -0.03) & (a.v_template[:, 1] > -0.07)
    )
    masks = {
        "lips": lips,
        "boundary": np.concatenate([neck, mouth]),
        "face": np.flatnonzero(a.regions["face"]),
        "left_eyeball": np.flatnonzero(a.regions["left_eyeball"]),
        "right_eyeball": np.flatnonzero(a.regions["right_eyeball"]),
    }
    path = tmp_path / "FLAME_masks.pkl"
    path.write_bytes(pickle.dumps(masks, protocol=2))
    loaded = load_head_model(model, masks=path)
    lower = loaded.regions["lower_neck"]
    np.testing.assert_array_equal(lower, a.regions["lower_neck"])
    assert not lower[mouth].any() and lower[neck].all()
    assert np.array_equal(
        np.flatnonzero(loaded.regions["lips"]), lips
    )  # the file's own regions kept
    t = prepare_template(loaded.arrays)
    h = t.head
    assert len(boundary_loops(h.faces[~h.regions["eyeballs"][h.faces].any(1)])) == 1
    assert t.cavity.sum() == 120
