"""The exported rig as a game or web engine drives it (numpy and the standard library only).

A GLB / FBX export carries FLAME's five joints with identity rest rotations at the neutral
joints ``J0`` (the bundle's joints at expression 0), the expression and pose-corrective morph
targets, and the description :func:`rig_description` (glTF ``extras["diffhead_rig"]`` on the
armature node; an FBX custom property holding the same as JSON). Every signed channel (an
expression coefficient, an entry of a corrective) is two morph targets, ``NAME_pos`` holding
``+S`` times its direction and ``NAME_neg`` ``-S`` times it, so that every weight lies in
[0, 1], as Blender's importers, Unity and Unreal want them. Per frame an engine sets
(``docs/engines.md``)::

    weight Exp%03d_pos / _neg  = max(+-psi_e / S_e, 0)     (S_e: expression_morph_scales)
    weight Pose%02d_pos / _neg = max(+-vec(R_j - I) / 2, 0), j = 1..4 (9 entries each)
    joint j rotation    = R_j                      (the quaternion of FLAME's axis-angle)
    joint j translation = (J0_j - J0_parent) + (I - R_j) dJ_j(psi),  dJ_j(psi) = sum_e psi_e basis[e, j]

(the root's translation is ``J0_root + (I - R_root) dJ_root(psi)``). Why the translation: FLAME
skins with ``G_j T(-J_j)``, ``J = J0 + dJ(psi)`` regressed from the expression-shaped mesh; the
file's skin is bound at ``J0`` (inverse bind matrices ``T(-J0_j)``), so its joint's world
transform must be ``G_j T(-dJ_j)``, and by induction over the chain its local transform is the
one above (the parent's shift cancels).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "EXPRESSION_MORPH_RANGE",
    "MORPH_LAYOUT",
    "NEGATIVE_SUFFIX",
    "POSE_MORPH_SCALE",
    "POSITIVE_SUFFIX",
    "RIG_DESCRIPTION_VERSION",
    "expression_morph_scales",
    "morph_description",
    "signed_pair_weights",
    "rest_joints",
    "joint_expression_basis",
    "rig_description",
    "pose_feature",
    "joint_shifts",
    "joint_translations",
]

#: ``diffhead_rig["version"]``: bumped when the layout of the description changes (2: the
#: signed morph pairs, every weight in [0, 1])
RIG_DESCRIPTION_VERSION = 2
#: ``diffhead_rig["morph_layout"]``: each signed channel is two morph targets (:func:`signed_pair_weights`)
MORPH_LAYOUT = "signed_pairs"


def rest_joints(rig: dict[str, np.ndarray]) -> np.ndarray:
    """``(J, 3)`` the neutral joints ``J0 = J_regressor @ v_template`` (float64)."""
    return rig["J_regressor"].astype(np.float64) @ rig["v_template"].astype(np.float64)


def joint_expression_basis(rig: dict[str, np.ndarray]) -> np.ndarray:
    """``(E, J, 3)``: how far expression component ``e`` moves joint ``j`` (FLAME regresses the
    joints from the expression-shaped mesh: ``dJ = J_regressor @ (shapedirs @ psi)``)."""
    return np.einsum(
        "jv,vce->ejc", rig["J_regressor"].astype(np.float64), rig["shapedirs"].astype(np.float64)
    )


def _parents(rig: dict[str, np.ndarray]) -> list[int]:
    parents = rig["kintree_table"][0].astype(np.int64)
    parents[0] = -1
    return [int(p) for p in parents]


def rig_description(
    rig: dict[str, np.ndarray],
    joint_names,
    expression_prefix: str = "Exp",
    pose_prefix: str = "Pose",
    expression_scales=None,
) -> dict:
    """The JSON-compatible ``diffhead_rig`` an export carries: joints, parents, ``rest_joints``
    ``(J * 3,)`` row-major ``(j, xyz)``, ``expression_count`` E and ``joint_expression_basis``
    ``(E * J * 3,)`` row-major ``(e, j, xyz)``, and the morph targets' names and scales
    (:func:`morph_description`; ``expression_scales``: :func:`expression_morph_scales`)."""
    basis = joint_expression_basis(rig)
    E = int(basis.shape[0])
    scales = expression_morph_scales(E) if expression_scales is None else expression_scales
    return {
        "version": RIG_DESCRIPTION_VERSION,
        "joints": [str(n) for n in joint_names],
        "parents": _parents(rig),
        "rest_joints": [float(x) for x in rest_joints(rig).reshape(-1)],
        "expression_count": E,
        "joint_expression_basis": [float(x) for x in basis.reshape(-1)],
        **morph_description(expression_prefix, pose_prefix, scales),
    }


def morph_description(expression_prefix: str, pose_prefix: str, expression_scales) -> dict:
    """The morph targets' part of ``diffhead_rig``: the layout, the name prefixes and suffixes,
    and the scales ``S`` (an expression component's morph targets reach ``psi = +-S_e`` at
    weight 1, a corrective's ``+-POSE_MORPH_SCALE``)."""
    return {
        "morph_layout": MORPH_LAYOUT,
        "expression_morph_prefix": expression_prefix,
        "pose_morph_prefix": pose_prefix,
        "morph_suffixes": [POSITIVE_SUFFIX, NEGATIVE_SUFFIX],
        "expression_morph_scales": [float(x) for x in expression_scales],
        "pose_morph_scale": POSE_MORPH_SCALE,
    }


def pose_feature(R: np.ndarray) -> np.ndarray:
    """``(..., J, 3, 3)`` joint rotations -> ``(..., 9 (J - 1))`` the corrective weights
    ``vec(R_j - I)`` of joints 1.. (FLAME's pose feature; the root has none)."""
    R = np.asarray(R, np.float64)
    return (R[..., 1:, :, :] - np.eye(3)).reshape(*R.shape[:-3], -1)


def joint_shifts(basis: np.ndarray, expression: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``(..., J, 3)`` the joints' offsets from their rest translation, ``(I - R_j) dJ_j(psi)``:
    ``basis (E, J, 3)``, ``expression (..., E')`` (E' <= E, missing components 0), ``R (..., J, 3, 3)``."""
    expression = np.asarray(expression, np.float64)
    E = basis.shape[0]
    if expression.shape[-1] > E:
        raise ValueError(f"{expression.shape[-1]} expression coefficients given, the rig has {E}")
    dJ = np.einsum("...e,ejc->...jc", expression, basis[: expression.shape[-1]])
    R = np.asarray(R, np.float64)
    return dJ - np.einsum("...jrc,...jc->...jr", R, dJ)


def joint_translations(
    rest: np.ndarray, parents, basis: np.ndarray, expression: np.ndarray, R: np.ndarray
) -> np.ndarray:
    """``(..., J, 3)`` each joint's local translation ``(J0_j - J0_parent) + (I - R_j) dJ_j(psi)``
    (root: ``J0_root + ...``); ``rest (J, 3)``, the rest as :func:`joint_shifts`."""
    rest = np.asarray(rest, np.float64)
    local = rest - np.stack([rest[p] if p >= 0 else np.zeros(3) for p in parents])
    return local + joint_shifts(basis, expression, R)


# -- the morph layout: every weight in [0, 1] ---------------------------------------------------
#: the name suffixes of a signed channel's two morph targets: ``Exp000_pos`` holds
#: ``+S * direction``, ``Exp000_neg`` ``-S * direction``
POSITIVE_SUFFIX, NEGATIVE_SUFFIX = "_pos", "_neg"
#: the coefficient an expression morph target reaches at weight 1 when the export's animation
#: asks for no more (FLAME's coefficients are in units of the PCA's standard deviation)
EXPRESSION_MORPH_RANGE = 3.0
#: the corrective weights ``vec(R - I)`` lie in [-2, 2] (a rotation matrix's entries in [-1, 1])
POSE_MORPH_SCALE = 2.0


def expression_morph_scales(count: int, expression: np.ndarray | None = None) -> np.ndarray:
    """``(count,)`` the coefficient each expression component's morph targets reach at weight 1:
    :data:`EXPRESSION_MORPH_RANGE`, or more where the export's animation ``expression (T, E')``
    goes further (rounded up to a whole number), so that every keyed weight is in [0, 1]."""
    scales = np.full(count, EXPRESSION_MORPH_RANGE)
    if expression is not None and len(expression):
        reach = np.abs(np.asarray(expression, np.float64)[:, :count]).max(0)
        scales[: len(reach)] = np.maximum(scales[: len(reach)], np.ceil(reach))
    return scales


def signed_pair_weights(values: np.ndarray, scales) -> np.ndarray:
    """``(..., 2 K)`` the weights of ``K`` signed channels' morph-target pairs, interleaved
    ``[pos_0, neg_0, pos_1, ...]``: ``max(+-value / scale, 0)``, in [0, 1] wherever
    ``|value| <= scale`` (an export's own animation: :func:`expression_morph_scales`);
    ``values (..., K)``."""
    scaled = np.asarray(values, np.float64) / np.asarray(scales, np.float64)
    pairs = np.stack([np.maximum(scaled, 0.0), np.maximum(-scaled, 0.0)], axis=-1)
    return pairs.reshape(*pairs.shape[:-2], -1)
