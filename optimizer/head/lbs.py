"""FLAME's linear blend skinning as small pure functions.

The steps are those of FLAME / SMPL (and of ``smplx.lbs``, our test oracle):

1. shaped rest vertices  ``v_shaped = v_template + shapedirs @ coefficients``
2. joints                ``J = J_regressor @ v_shaped``
3. pose correctives      ``v_posed = v_shaped + posedirs @ vec(R_j - I), j = 1..J-1``
4. rigid joint transforms along the kinematic tree, relative to the rest joints
5. skinning              ``v = sum_j w_j A_j [v_posed; 1]``

Shapes use ``B`` batch, ``V`` vertices, ``J`` joints, ``K`` blend-shape components.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "blend_shapes",
    "vertices_to_joints",
    "axis_angle_to_matrix",
    "pose_feature",
    "rigid_transforms",
    "skin",
    "lbs",
]


def blend_shapes(coefficients: Tensor, dirs: Tensor) -> Tensor:
    """Linear blend shapes: ``(B, K), (V, 3, K) -> (B, V, 3)``."""
    # out[b, v, c] = sum_k coefficients[b, k] * dirs[v, c, k]
    return torch.einsum("bk,vck->bvc", coefficients, dirs)


def vertices_to_joints(J_regressor: Tensor, vertices: Tensor) -> Tensor:
    """Regress joints: ``(J, V), (B, V, 3) -> (B, J, 3)``."""
    # out[b, j, c] = sum_v J_regressor[j, v] * vertices[b, v, c]
    return torch.einsum("jv,bvc->bjc", J_regressor, vertices)


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula: ``(..., 3) -> (..., 3, 3)``, smooth (and differentiable) at zero.

    ``R = I + a K + b K^2`` with ``K`` the cross-product matrix of the (unnormalised)
    rotation vector, ``a = sin(t) / t`` and ``b = (1 - cos(t)) / t^2``; near ``t = 0`` the
    Taylor series of ``a`` and ``b`` replace the quotients so no division by zero occurs.
    """
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(
        *axis_angle.shape[:-1], 3, 3
    )
    t2 = (axis_angle * axis_angle).sum(-1)
    small = t2 < 1e-8
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2_safe)
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2_safe)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def pose_feature(rotations: Tensor) -> Tensor:
    """Pose-corrective weights: ``(B, J, 3, 3) -> (B, 9 (J - 1))``, ``vec(R_j - I)`` of non-root joints."""
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    return (rotations[:, 1:] - eye).reshape(rotations.shape[0], -1)


def rigid_transforms(
    rotations: Tensor, joints: Tensor, parents: Tensor | Sequence[int]
) -> tuple[Tensor, Tensor]:
    """World transforms of the kinematic chain, relative to the rest pose.

    Args:
        rotations: ``(B, J, 3, 3)`` local joint rotations.
        joints: ``(B, J, 3)`` rest joint positions.
        parents: ``(J,)`` parent indices, ``parents[0] = -1``, ``parents[j] < j``; a host
            sequence (the chain is walked on the host: a device tensor is read first).

    Returns:
        posed joints ``(B, J, 3)`` and the skinning transforms ``(B, J, 4, 4)`` that map
        rest-pose points to posed points (``A_j = G_j [I, -J_j; 0, 1]``).
    """
    B, J = joints.shape[:2]
    parents = parents.tolist() if isinstance(parents, Tensor) else list(parents)
    local_t = joints.clone()
    if J > 1:
        local_t[:, 1:] = joints[:, 1:] - torch.stack([joints[:, p] for p in parents[1:]], 1)
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype, device=joints.device)
    local[:, :, :3, :3] = rotations
    local[:, :, :3, 3] = local_t
    local[:, :, 3, 3] = 1.0
    chain = [local[:, 0]]
    for j in range(1, J):
        chain.append(chain[parents[j]] @ local[:, j])
    world = torch.stack(chain, dim=1)
    posed_joints = world[:, :, :3, 3]
    # subtract the transformed rest joint so A_j maps rest positions, not joint-local ones
    offset = (world[:, :, :3, :3] @ joints[..., None])[..., 0]
    skinning = world.clone()
    skinning[:, :, :3, 3] = posed_joints - offset
    return posed_joints, skinning


def skin(vertices: Tensor, weights: Tensor, transforms: Tensor) -> Tensor:
    """Blend joint transforms per vertex: ``(B, V, 3), (V, J), (B, J, 4, 4) -> (B, V, 3)``."""
    # T[b, v] = sum_j weights[v, j] * transforms[b, j]
    T = torch.einsum("vj,bjrc->bvrc", weights, transforms)
    return (T[..., :3, :3] @ vertices[..., None])[..., 0] + T[..., :3, 3]


def lbs(
    coefficients: Tensor,
    pose: Tensor,
    v_template: Tensor,
    dirs: Tensor,
    posedirs: Tensor,
    J_regressor: Tensor,
    parents: Tensor | Sequence[int],
    weights: Tensor,
) -> tuple[Tensor, Tensor]:
    """FLAME articulation.

    Args:
        coefficients: ``(B, K)`` identity and expression coefficients, matching ``dirs``.
        pose: ``(B, J, 3)`` axis-angle per joint.
        v_template: ``(V, 3)`` or ``(B, V, 3)`` rest vertices.
        dirs: ``(V, 3, K)`` blend shapes.
        posedirs: ``(V, 3, 9 (J - 1))`` pose correctives.
        J_regressor: ``(J, V)``.
        parents: ``(J,)``, best a host sequence (see :func:`rigid_transforms`).
        weights: ``(V, J)`` skinning weights.

    Returns:
        vertices ``(B, V, 3)`` and posed joints ``(B, J, 3)``.
    """
    # 1. identity + expression blend shapes
    v_shaped = v_template + blend_shapes(coefficients, dirs)
    # 2. joints from the shaped (not yet posed) mesh
    joints = vertices_to_joints(J_regressor, v_shaped)
    # 3. pose correctives from vec(R - I) of the non-root joints
    rotations = axis_angle_to_matrix(pose)
    # v_posed[b, v, c] = v_shaped[b, v, c] + sum_p feature[b, p] * posedirs[v, c, p]
    v_posed = v_shaped + torch.einsum("bp,vcp->bvc", pose_feature(rotations), posedirs)
    # 4. transforms along the kinematic tree
    posed_joints, transforms = rigid_transforms(rotations, joints, parents)
    # 5. linear blend skinning
    return skin(v_posed, weights, transforms), posed_joints
