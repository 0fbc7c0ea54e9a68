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


def test_signed_pairs_carry_every_value_with_weights_in_0_1():
    """The morph layout (docs/engines.md): a pair's targets +-S d weighted max(+-x / S, 0) add up
    to x d, and within +-S every weight is in [0, 1]; the expression scales reach as far as an
    export's animation, never below the static default."""
    from diffhead_formats.engine_rig import (
        EXPRESSION_MORPH_RANGE,
        expression_morph_scales,
        signed_pair_weights,
    )

    rng = np.random.default_rng(1)
    values = rng.normal(size=(6, 4)) * 4
    scales = expression_morph_scales(5, values)
    assert scales.shape == (5,) and scales[4] == EXPRESSION_MORPH_RANGE
    assert np.all(scales[:4] >= np.abs(values).max(0)) and np.all(scales >= EXPRESSION_MORPH_RANGE)
    assert np.array_equal(scales, np.ceil(scales))
    weights = signed_pair_weights(values, scales[:4])
    assert weights.shape == (6, 8) and weights.min() >= 0 and weights.max() <= 1
    direction = rng.normal(size=(4, 3))
    targets = scales[:4, None] * direction  # (4, 3): each channel's +S d
    pairs = np.stack([targets, -targets], axis=1).reshape(8, 3)  # interleaved pos, neg
    assert np.allclose(weights @ pairs, values @ direction)
    assert np.array_equal(expression_morph_scales(3), [EXPRESSION_MORPH_RANGE] * 3)
    # beyond the scale the weight passes 1 (three.js plays it; engines that clamp stop at S)
    assert np.allclose(signed_pair_weights(np.array([-7.5]), 3.0), [0.0, 2.5])


def test_the_description_names_the_morph_layout():
    rng = np.random.default_rng(2)
    description = rig_description(_rig(rng, E=3), ["root", "neck", "jaw", "left_eye", "right_eye"])
    assert description["version"] == 2 and description["morph_layout"] == "signed_pairs"
    assert description["morph_suffixes"] == ["_pos", "_neg"]
    assert description["expression_morph_scales"] == [3.0, 3.0, 3.0]
    assert description["pose_morph_scale"] == 2.0
