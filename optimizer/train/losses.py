"""The paper's geometry losses as small pure functions (eqs. 6-10 and the supplement).

``L_seg  = E_a ||S0(a) - Upsample(M(a))||^2``                     (eq. 6, x 1000)
``L_geom = 0.5 L_off + 5000 L_lap + 5000 L_prior``                  (eq. 7)
``L_off   = sum |G_theta([T; C])|``  offsets from the un-enlarged base (eq. 8)
``L_lap   = |L V|``                   uniform-weight Laplacian of the avatar mesh (eq. 9)
``L_prior = |L V - L T|``             against the base template's Laplacian, per-region weights (eq. 10)

How each norm is reduced (the paper writes norms, its weights were tuned on its code, which
used PyTorch3D, whose losses are means):

- ``L_seg``: the squared difference *averaged* over the mask's pixels; ``E_a`` over the
  reference views is sampled, one view per dual iteration (a mean over views in
  expectation). 1000 x L_seg is then 1000 x the fraction of wrongly covered pixels.
- ``L_lap``: PyTorch3D's ``mesh_laplacian_smoothing(method="uniform")`` exactly: its
  ``L = D^-1 A - I`` (``laplacian_packed``: 1/deg off the diagonal, -1 on it; ours is
  ``I - D^-1 A``, the same norms), the Euclidean norm of ``(L V)_i`` per vertex, weighted by
  ``1 / V`` and summed: the *mean* per-vertex norm, in metres.
- ``L_prior``: "a weighted L2 difference" with the base mesh's Laplacian: the per-vertex
  Euclidean norm of ``(L V - L T)_i`` times its region weight (1; scalp 0.1; face and
  forehead 0.5), *averaged* over the vertices like ``L_lap``, so that lambda_2 = lambda_3 =
  5000 weigh the two on one scale. Its square (``loss.prior_form = "squared"``, opt-in) is
  the other reading; at the first dual iteration on the real template it is 1.1e-4 weighted
  (the norm: 0.47) and its gradient 3,200 x smaller: off at lambda_3 = 5000
  (``docs/method.md``, Loss reductions).
- ``L_off``: ``|G_i|`` is the L1 norm of vertex ``i``'s offset (the sum of its three
  coordinates' magnitudes) and the sum over vertices is read, as in the two Laplacian
  terms, as a *mean* over the ``V`` vertices: metres of mean L1 offset. 0.5 x L_off is then
  0.5 per metre: an offset of 1 cm along one axis at every vertex costs 0.005, against
  1000 x L_seg = 10 for 1 % of the mask's pixels wrong. The offsets are the avatar's whole
  displacement from the un-enlarged base (enlargement + ``G_theta``): at initialisation, on
  the real FLAME template, 15.6 mm (the enlargement alone 8.8 mm, the default-initialised
  MLP's output the rest), so 0.5 L_off = 0.0078; as the old sum it was 0.5 x 254 = 127.

Why means. Adam normalises each parameter's gradient by its running RMS, so a common scale of
the total loss changes nothing and only the terms' *ratios* set the direction of the step
(the learning rate sets its size). A sum over the ~16k vertices multiplies the offset term's
ratio to the others by V = 16,262 (a sum over coordinates by 3 V): 0.5 x sum |G| weighs like
8,131 x the mean, and since every offset points outwards from the base it pulls the whole
shared MLP inwards harder than the silhouette can hold it. Measured on the real topology
(``tests/train/test_geometry_growth.py``; 6 cm hat, analytic masks, no SDS, the paper's
weights, lr 5e-3, 100 iterations): with the sum the IoU rises (0.876 -> 0.983) while the
scalp moves *inwards* (-2.1 cm where the hat grows 4.5 cm); with the mean it grows outwards
(the test's hat over the top of the head through the Trainer, lr 2e-3, 300 iterations: 3 cm
IoU 0.854 -> 0.987, 80 % of the growth where the views see it; 6 cm 0.765 -> 0.989, 84 %).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..head.mesh import uniform_laplacian

__all__ = [
    "EdgeLaplacian",
    "laplacian_matrix",
    "segmentation_loss",
    "offset_loss",
    "laplacian_loss",
    "prior_loss",
]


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
        return x.new_zeros(self.num_vertices, x.shape[1]).index_add(
            0, self.row, x[self.col] * self.value[:, None]
        )


def laplacian_matrix(faces: np.ndarray, num_vertices: int, device=None) -> EdgeLaplacian:
    """The uniform Laplacian ``I - D^-1 A`` of the mesh (:func:`~optimizer.head.mesh.uniform_laplacian`)."""
    L = uniform_laplacian(faces, num_vertices).tocoo()
    L.sum_duplicates()
    return EdgeLaplacian(
        torch.as_tensor(L.row, dtype=torch.long, device=device),
        torch.as_tensor(L.col, dtype=torch.long, device=device),
        torch.as_tensor(L.data, dtype=torch.float32, device=device),
        num_vertices,
    )


def segmentation_loss(reference: Tensor, silhouette: Tensor) -> Tensor:
    """``mean (S0 - Upsample(M))^2`` over the views and the reference's pixels (eq. 6):
    ``reference (B, H, W)`` in {0, 1}, ``silhouette (B, 1, h, w)`` bilinearly upsampled to it."""
    up = F.interpolate(silhouette, size=reference.shape[-2:], mode="bilinear", align_corners=False)[
        :, 0
    ]
    return ((reference.to(up.dtype) - up) ** 2).mean()


def offset_loss(offsets: Tensor) -> Tensor:
    """Mean over vertices of each offset's L1 norm, ``(1/V) sum_i sum_c |G_ic|`` (eq. 8 as a
    mean over vertices, module docstring): ``offsets (V, 3)`` in metres."""
    return offsets.abs().sum(dim=1).mean()


def laplacian_loss(L: EdgeLaplacian, vertices: Tensor) -> Tensor:
    """Mean per-vertex Euclidean norm of ``L V`` (eq. 9; PyTorch3D's uniform
    ``mesh_laplacian_smoothing``): ``vertices (V, 3)``."""
    return (L @ vertices).norm(dim=1).mean()


def prior_loss(
    L: EdgeLaplacian, vertices: Tensor, base_laplacian: Tensor, weights: Tensor, form: str = "norm"
) -> Tensor:
    """``(1/V) sum_i w_i |(L V - L T)_i|`` (eq. 10; ``form = "norm"``, metres) or
    ``(1/V) sum_i w_i |(L V - L T)_i|^2`` (``"squared"``, square metres): ``base_laplacian (V, 3)``
    is ``L T`` of the un-enlarged base, ``weights (V,)`` the region weights."""
    difference = (L @ vertices) - base_laplacian
    if form == "squared":
        return (weights * difference.square().sum(dim=1)).mean()
    return (weights * difference.norm(dim=1)).mean()
