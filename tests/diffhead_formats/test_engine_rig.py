"""The exported rig's formula in float64: joints at rest J0, local transforms [R_j | t_j] with
t_j = (J0_j - J0_parent) + (I - R_j) dJ_j(psi), skin bound at J0, reproduce FLAME's LBS exactly."""

import numpy as np

from diffhead_formats.bundle import articulate, axis_angle_to_matrix
from diffhead_formats.engine_rig import (
    joint_expression_basis,
    joint_translations,
    pose_feature,
    rest_joints,
    rig_description,
)


def _rig(rng, V=200, E=7):
    v = rng.normal(size=(V, 3)) * 0.1
    J_regressor = rng.uniform(size=(5, V))
    J_regressor /= J_regressor.sum(1, keepdims=True)
    weights = rng.uniform(size=(V, 5)) ** 3
    weights /= weights.sum(1, keepdims=True)
    return {
        "v_template": v,
        "f": np.array([[0, 1, 2]]),
        "shapedirs": rng.normal(size=(V, 3, E)) * 0.01,
        "posedirs": rng.normal(size=(V, 3, 36)) * 0.01,
        "J_regressor": J_regressor,
        "weights": weights,
        "kintree_table": np.array([[-1, 0, 1, 1, 1], [0, 1, 2, 3, 4]]),
        "vt": np.zeros((1, 2)),
        "ft": np.zeros((1, 3), int),
    }


def test_the_formula_skinned_at_the_neutral_joints_is_flame():
    rng = np.random.default_rng(0)
    rig = _rig(rng)
    description = rig_description(rig, ["root", "neck", "jaw", "left_eye", "right_eye"])
    J = 5
    rest = np.array(description["rest_joints"]).reshape(J, 3)
    basis = np.array(description["joint_expression_basis"]).reshape(
        description["expression_count"], J, 3
    )
    assert np.allclose(rest, rest_joints(rig)) and np.allclose(basis, joint_expression_basis(rig))
    for _ in range(5):
        psi = rng.normal(size=description["expression_count"]) * 2
        pose = rng.normal(size=(J, 3)) * 0.5  # the root's rotation included
        R = axis_angle_to_matrix(pose)
        t = joint_translations(rest, description["parents"], basis, psi, R)
        world = []
        for j in range(J):
            local = np.eye(4)
            local[:3, :3], local[:3, 3] = R[j], t[j]
            world.append(local if j == 0 else world[description["parents"][j]] @ local)
        skin = np.stack(
            [
                G @ np.block([[np.eye(3), -rest[j][:, None]], [np.zeros((1, 3)), 1]])
                for j, G in enumerate(world)
            ]
        )
        v = rig["v_template"] + rig["shapedirs"] @ psi + rig["posedirs"] @ pose_feature(R)
        T = np.einsum("vj,jrc->vrc", rig["weights"], skin)
        engine = np.einsum("vrc,vc->vr", T[:, :3, :3], v) + T[:, :3, 3]
        assert np.abs(engine - articulate(rig, psi, pose)).max() < 1e-12
        # without the translations' second term (joints at rest) it is not
        assert (
            np.abs(articulate(rig, psi, pose, fixed_joints=True) - articulate(rig, psi, pose)).max()
            > 1e-4
        )
