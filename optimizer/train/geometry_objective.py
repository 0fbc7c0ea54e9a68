"""A dual iteration's objective on the neutral avatar, weighted as the paper weighs it:
``1000 L_seg + 0.5 L_off + 5000 L_lap + 5000 L_prior`` (``loss.*``; the terms in
:mod:`.losses`), and the opt-in ``loss.anchor x L_anchor`` beyond the paper."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..device import upload
from .config import LossConfig
from .losses import laplacian_loss, laplacian_matrix, offset_loss, prior_loss, segmentation_loss

__all__ = ["GeometryObjective"]


class GeometryObjective:
    """The geometry objective of one template: its mesh Laplacian, the base template's
    Laplacian coordinates (for ``L_prior``) and, with ``loss.anchor``, the eyeballs' centre."""

    def __init__(self, template, v_template: Tensor, weights: LossConfig, device) -> None:
        self.weights = weights
        self.laplacian = laplacian_matrix(template.head.faces, len(v_template), device)
        with torch.no_grad():
            self.base_laplacian = self.laplacian @ v_template
        #: L_anchor's vertices (the eyeballs) and their centre on the template, when opted in
        self.anchor = _anchor_target(template, device) if weights.anchor > 0 else None

    def __call__(
        self,
        reference: Tensor,
        silhouette: Tensor,
        vertices: Tensor,
        offsets: Tensor,
        prior_weights: Tensor,
    ) -> dict[str, Tensor]:
        """The terms and their weighted sum ``"geometry"`` (not detached): ``reference``
        ``(1, H, W)`` the view's mask, ``silhouette`` the neutral avatar's soft silhouette in
        that view, ``vertices (V, 3)`` its rest vertices, ``offsets`` its displacement from the
        un-enlarged base, ``prior_weights (V,)`` the per-region weights of ``L_prior``."""
        w = self.weights
        terms = {
            "seg": segmentation_loss(reference, silhouette),
            "offset": offset_loss(offsets),
            "laplacian": laplacian_loss(self.laplacian, vertices),
            "prior": prior_loss(
                self.laplacian, vertices, self.base_laplacian, prior_weights, w.prior_form
            ),
        }
        geometry = (
            w.seg * terms["seg"]
            + w.offset * terms["offset"]
            + w.laplacian * terms["laplacian"]
            + w.prior * terms["prior"]
        )
        if self.anchor is not None:  # beyond the paper, opt-in (loss.anchor)
            index, centre = self.anchor
            terms["anchor"] = (vertices[index].mean(0) - centre).square().sum()
            geometry = geometry + w.anchor * terms["anchor"]
        return {**terms, "geometry": geometry}


def _anchor_target(template, device: torch.device) -> tuple[Tensor, Tensor]:
    """L_anchor's eyeball vertices and their centre on the enlarged template (``loss.anchor``)."""
    eyes = template.head.regions.get("eyeballs")
    if eyes is None or not eyes.any():
        raise ValueError(
            "loss.anchor holds the eyeballs' centre, and this head has no eyeballs "
            "(separate closed meshes, as FLAME's): leave loss.anchor at 0"
        )
    index = torch.as_tensor(np.flatnonzero(eyes))
    centre = torch.as_tensor(template.enlarged_vertices[eyes].mean(0), dtype=torch.float32)
    return upload(index, device), upload(centre, device)
