"""The paper's geometry losses as small pure functions (eqs. 6-10 and the supplement).

``L_seg  = mean (S0(a) - Upsample(M(a)))^2``                    (x 1000)
``L_geom = 0.5 L_off + 5000 L_lap + 5000 L_prior``
``L_off   = sum |G_theta([T; C])|``  offsets from the un-enlarged base
``L_lap   = |L V|``                   uniform-weight Laplacian of the avatar mesh
``L_prior = |w (L V - L T)|``         against the base template's Laplacian, per-vertex weights

``|.|`` of a vertex field is read as the mean Euclidean norm per vertex for the Laplacian terms
(PyTorch3D's ``mesh_laplacian_smoothing`` with uniform weights, which the paper used) and as
the sum of absolute values for ``L_off`` (eq. 8).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..head.mesh import uniform_laplacian

__all__ = ["EdgeLaplacian", "laplacian_matrix", "segmentation_loss", "offset_loss", "laplacian_loss", "prior_loss"]


@dataclasses.dataclass
class EdgeLaplacian:
    """A sparse ``(V, V)`` matrix applied as a gather and a scatter-add over its entries:
    ``(L X)_i = sum_k value_k X_{col_k}`` over the entries ``k`` of row ``i``. The same
    product as ``torch.sparse.mm``, with fixed shapes both ways: the sparse product's
    backward transposes the matrix and coalesces it, which on CUDA reads its new size on the
    host (a sync every geometry iteration)."""

    row: Tensor  # (K,) long
    col: Tensor  # (K,) long
    value: Tensor  # (K,)
    num_vertices: int

    def __matmul__(self, x: Tensor) -> Tensor:
        """``(V, C) -> (V, C)``."""
        return x.new_zeros(self.num_vertices, x.shape[1]).index_add(0, self.row, x[self.col] * self.value[:, None])


def laplacian_matrix(faces: np.ndarray, num_vertices: int, device=None) -> EdgeLaplacian:
    """The uniform Laplacian ``I - D^-1 A`` of the mesh (:func:`~optimizer.head.mesh.uniform_laplacian`)."""
    L = uniform_laplacian(faces, num_vertices).tocoo()
    L.sum_duplicates()
    return EdgeLaplacian(torch.as_tensor(L.row, dtype=torch.long, device=device),
                         torch.as_tensor(L.col, dtype=torch.long, device=device),
                         torch.as_tensor(L.data, dtype=torch.float32, device=device), num_vertices)


def segmentation_loss(reference: Tensor, silhouette: Tensor) -> Tensor:
    """``mean (S0 - Upsample(M))^2``: ``reference (B, H, W)`` in {0, 1}, ``silhouette (B, 1, h, w)``."""
    up = F.interpolate(silhouette, size=reference.shape[-2:], mode="bilinear", align_corners=False)[:, 0]
    return ((reference.to(up.dtype) - up) ** 2).mean()


def offset_loss(offsets: Tensor) -> Tensor:
    """``sum |G|`` over vertices and coordinates: ``offsets (V, 3)``."""
    return offsets.abs().sum()


def laplacian_loss(L: EdgeLaplacian, vertices: Tensor) -> Tensor:
    """Mean per-vertex norm of ``L V``: ``vertices (V, 3)``."""
    return (L @ vertices).norm(dim=1).mean()


def prior_loss(L: EdgeLaplacian, vertices: Tensor, base_laplacian: Tensor, weights: Tensor) -> Tensor:
    """Weighted mean per-vertex norm of ``L V - L T``: ``base_laplacian (V, 3)``, ``weights (V,)``."""
    return (weights * ((L @ vertices) - base_laplacian).norm(dim=1)).mean()
