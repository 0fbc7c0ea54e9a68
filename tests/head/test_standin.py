import pickle

import numpy as np
import torch

from optimizer.head import HeadModel
from optimizer.head.mesh import boundary_vertices, connected_components, vertex_normals
from optimizer.head.standin import EXPRESSION_NAMES


def test_standin_layout(standin_path, standin):
    with open(standin_path, "rb") as fh:
        raw = pickle.load(fh)
    for key in (
        "v_template",
        "f",
        "shapedirs",
        "posedirs",
        "J_regressor",
        "weights",
        "kintree_table",
        "vt",
        "ft",
    ):
        assert key in raw
    assert raw["posedirs"].shape[2] == 36 and raw["J_regressor"].shape == (
        5,
        len(raw["v_template"]),
    )
    assert standin.parents.tolist() == [-1, 0, 1, 1, 1]
    assert standin.num_expression == len(EXPRESSION_NAMES) >= 20
    v, f = standin.arrays.v_template, standin.arrays.faces
    labels = connected_components(f, len(v))
    assert labels.max() == 2  # head + two eyeballs
    # FLAME's scale and frame: about 30 cm tall, eyes 62 mm apart at +-x, face towards +Z
    assert 0.25 < np.ptp(v[:, 1]) < 0.4
    joints = standin.arrays.J_regressor @ v
    assert np.allclose(joints[3], [0.031, 0.023, 0.03]) and np.allclose(
        joints[4], [-0.031, 0.023, 0.03]
    )
    assert v[:, 2].argmax() in np.flatnonzero(labels == 0)  # the nose is the front-most point
    # normals point outwards; only the neck cut is open
    n = vertex_normals(v, f)
    head = labels == 0
    assert ((n[head] * (v[head] - v[head].mean(0))).sum(1) > 0).mean() > 0.95
    assert v[boundary_vertices(f, len(v)), 1].max() < -0.18


def test_standin_articulates_like_a_head(standin):
    head = HeadModel(standin.arrays, torch.float64)
    rest = head.vertices()[0]
    w_jaw = torch.as_tensor(standin.arrays.weights[:, 2])
    chin = int(torch.argmax(w_jaw * (rest[:, 2] > 0)))
    # jaw open (expression 0) moves the chin down
    expression = torch.zeros(1, head.num_expression, dtype=torch.float64)
    expression[0, 0] = 2.0
    assert head.vertices(expression=expression)[0, chin, 1] < rest[chin, 1] - 0.01
    # a jaw rotation about x opens the mouth too
    pose = torch.zeros(1, 5, 3, dtype=torch.float64)
    pose[0, 2, 0] = 0.3
    assert head.vertices(pose=pose)[0, chin, 1] < rest[chin, 1] - 0.005
    # eye rotations turn the eyeball about its centre
    pose = torch.zeros(1, 5, 3, dtype=torch.float64)
    pose[0, 3, 1] = 0.4
    eye = torch.as_tensor(standin.regions["left_eyeball"])
    moved = head.vertices(pose=pose)[0]
    centre = rest[eye].mean(0)
    assert torch.allclose(
        (moved[eye] - centre).norm(dim=1), (rest[eye] - centre).norm(dim=1), atol=1e-9
    )
    assert (moved[eye] - rest[eye]).abs().max() > 1e-3
    # the eye's pose correctives move the eyelids around it, nothing far away
    far = (rest - centre).norm(dim=1) > 0.06
    assert (moved[far] - rest[far]).abs().max() < 1e-8
    assert (moved[~far & ~eye] - rest[~far & ~eye]).abs().max() > 1e-5
