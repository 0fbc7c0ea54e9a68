"""bpy-free rig math for the Blender import: FLAME conventions as Blender drivers.

FLAME's pose correctives are weighted by ``vec(R_j - I)`` of joints 1..4. A bone's rotation
matrix is a quadratic polynomial of its quaternion ``(w, x, y, z)`` (divided by its squared
norm, which keeps non-normalised quaternions right), so each corrective weight is a Blender
*simple expression* of four driver variables: it evaluates without "auto-run Python scripts".

FLAME also regresses joints from the expression-deformed mesh, so an expression moves the
joints by ``dJ = J_regressor @ (shapedirs @ expression)`` (:func:`joint_expression_offsets`);
the rig carries it on driven bones around each joint, linear in the expression (``build``'s
module docstring), in driver expressions of at most :data:`MAX_EXPRESSION` characters
(:func:`linear_chunks`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "rotation_entry_expression",
    "corrective_expressions",
    "axis_angle_to_quaternion",
    "axis_angles_to_quaternions",
    "joint_expression_offsets",
    "linear_chunks",
]

_NORM = "(w*w+x*x+y*y+z*z)"

# R = I + 2/n * [[-(y2+z2), xy-wz, xz+wy], [xy+wz, -(x2+z2), yz-wx], [xz-wy, yz+wx, -(x2+y2)]]
_R_MINUS_I = {
    (0, 0): "-2*(y*y+z*z)",
    (0, 1): "2*(x*y-w*z)",
    (0, 2): "2*(x*z+w*y)",
    (1, 0): "2*(x*y+w*z)",
    (1, 1): "-2*(x*x+z*z)",
    (1, 2): "2*(y*z-w*x)",
    (2, 0): "2*(x*z-w*y)",
    (2, 1): "2*(y*z+w*x)",
    (2, 2): "-2*(x*x+y*y)",
}


def rotation_entry_expression(row: int, col: int) -> str:
    """``(R - I)[row, col]`` of the quaternion ``(w, x, y, z)`` as a simple expression."""
    return f"{_R_MINUS_I[(row, col)]}/{_NORM}"


def corrective_expressions(num_joints: int = 5) -> list[tuple[int, str]]:
    """``(joint, expression)`` of the ``9 (J - 1)`` pose correctives in FLAME's order."""
    return [
        (j, rotation_entry_expression(r, c))
        for j in range(1, num_joints)
        for r in range(3)
        for c in range(3)
    ]


def axis_angle_to_quaternion(r) -> tuple[float, float, float, float]:
    r = np.asarray(r, dtype=np.float64)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    axis = r / angle
    s = math.sin(angle / 2)
    return (math.cos(angle / 2), *(float(a) * s for a in axis))


def axis_angles_to_quaternions(r) -> np.ndarray:
    """``(..., 3)`` axis-angles as ``(..., 4)`` unit quaternions ``(w, x, y, z)``."""
    r = np.asarray(r, dtype=np.float64)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    safe = np.where(angle < 1e-12, 1.0, angle)
    return np.concatenate([np.cos(angle / 2), r / safe * np.sin(angle / 2)], -1)


def quaternions_to_axis_angles(q) -> np.ndarray:
    """``(..., 4)`` quaternions ``(w, x, y, z)`` (any norm) as ``(..., 3)`` axis-angles, the
    angle in [0, pi] (``q`` and ``-q`` give the same)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, w)
    # atan2 keeps angle / s accurate down to the smallest s; only s == 0 needs its limit, 2
    scale = np.where(s > 0, angle / np.where(s > 0, s, 1.0), 2.0)
    return v * scale


def joint_expression_offsets(J_regressor: np.ndarray, shapedirs: np.ndarray) -> np.ndarray:
    """``(J, 3, E)``: how far each expression component moves each joint."""
    return np.einsum("jv,vck->jck", J_regressor.astype(np.float64), shapedirs.astype(np.float64))


#: Blender stores driver expressions in 256 characters
MAX_EXPRESSION = 255


def linear_chunks(coefficients: np.ndarray, threshold: float = 0.0) -> list[list[tuple[int, str]]]:
    """Split ``sum_k c_k e_k`` into simple expressions that fit a driver: lists of
    ``(k, "c*e{k}")`` terms, each list's joined length within ``MAX_EXPRESSION``."""
    chunks: list[list[tuple[int, str]]] = [[]]
    length = 0
    for k in np.flatnonzero(np.abs(coefficients) > threshold):
        term = f"{float(coefficients[k]):.9g}*e{k}"
        if chunks[-1] and length + len(term) + 1 > MAX_EXPRESSION:
            chunks.append([])
            length = 0
        chunks[-1].append((int(k), term))
        length += len(term) + 1
    return [c for c in chunks if c]
