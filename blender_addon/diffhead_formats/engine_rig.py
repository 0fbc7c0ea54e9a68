"""The exported rig as a game or web engine drives it (numpy and the standard library only).

A GLB / FBX export carries FLAME's five joints with identity rest rotations at the neutral
joints ``J0`` (the bundle's joints at expression 0), the expression and pose-corrective morph
targets, and the description :func:`rig_description` (glTF ``extras["diffhead_rig"]`` on the
armature node; an FBX custom property holding the same as JSON). Per frame an engine sets
(``docs/engines.md``)::

    weight Exp%03d  = psi_e                        (expression coefficients)
    weight Pose%02d = vec(R_j - I), j = 1..4       (neck, jaw, eyes; 9 entries each, row-major)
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
    "RIG_DESCRIPTION_VERSION",
    "rest_joints",
    "joint_expression_basis",
    "rig_description",
    "pose_feature",
    "joint_shifts",
    "joint_translations",
]

#: ``diffhead_rig["version"]``: bumped when the layout of the description changes
RIG_DESCRIPTION_VERSION = 1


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
) -> dict:
    """The JSON-compatible ``diffhead_rig`` an export carries: joints, parents, ``rest_joints``
    ``(J * 3,)`` row-major ``(j, xyz)``, ``expression_count`` E and ``joint_expression_basis``
    ``(E * J * 3,)`` row-major ``(e, j, xyz)``, and the morph targets' name prefixes."""
    basis = joint_expression_basis(rig)
    return {
        "version": RIG_DESCRIPTION_VERSION,
        "joints": [str(n) for n in joint_names],
        "parents": _parents(rig),
        "rest_joints": [float(x) for x in rest_joints(rig).reshape(-1)],
        "expression_count": int(basis.shape[0]),
        "joint_expression_basis": [float(x) for x in basis.reshape(-1)],
        "expression_morph_prefix": expression_prefix,
        "pose_morph_prefix": pose_prefix,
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
