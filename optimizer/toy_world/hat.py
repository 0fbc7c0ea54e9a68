"""The hat: a separate mesh on the scalp, real geometry, and the margin it is sized to.

The paper's mechanism for a hat is the enlarged template: the texture paints the hat on the
enlarged scalp and L_seg keeps that part of the surface while it trims the rest back. A hat
thicker than the enlargement's margin over the crown could not be reached from the template,
so the world's hat is a shell over the scalp at that margin: :func:`crown_margin` measures
it (the enlarged template's highest point above the base's, ``template.py``), and
:class:`Hat` offsets the head's own scalp faces along the posed vertex normals by it, so the
hat follows identity, expression and pose as the scalp does.

The hat covers the head above a brim that runs through the eye frame (units of ``d``, the
eyeball distance): 0.75 d above the eyes at the front (above the brows, on the forehead),
falling to 0.1 d above them at the back.

The tall hat is the same shell with a taller crown: its offset rises from the hat's thickness at
the brim to ``1 + TALL_HAT_RISE`` times it at the crown (:attr:`Hat.rise`, the vertex's height
between the brim and the crown, squared, so that the sides stay close to the head and the
crown stands up). With the default rise of 1 the tall hat's crown stands two margins above the
scalp: no enlarged template reaches it, so only geometry that grows can wear it (the world's
analogue of the paper's wizard hat, Fig. 6).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor

from ..head.flame_file import HeadArrays
from ..head.regions import eye_frame

__all__ = ["crown_margin", "template_crowns", "Hat", "build_hat", "TALL_HAT_RISE"]

#: brim height in the eye frame (units of d) at the front and at the back of the head
BRIM_FRONT, BRIM_BACK = 0.75, 0.1
#: the tall hat's crown stands ``1 + TALL_HAT_RISE`` hat thicknesses above the scalp
TALL_HAT_RISE = 1.0


def template_crowns(arrays: HeadArrays) -> tuple[float, float]:
    """The template's own crown height (metres, its highest non-eyeball point) and the
    enlarged template's margin above it (the paper's enlargement with its default settings,
    ``prepare_template``)."""
    from ..head.template import prepare_template

    template = prepare_template(arrays)
    eyes = template.head.regions.get("eyeballs", np.zeros(template.head.num_vertices, bool))
    base = float(template.base_vertices[~eyes, 1].max())
    return base, float(template.enlarged_vertices[~eyes, 1].max()) - base


def crown_margin(arrays: HeadArrays) -> float:
    """Metres by which the enlarged template's crown stands above the base's."""
    return template_crowns(arrays)[1]


@dataclasses.dataclass
class Hat:
    """The hat's topology over a head: ``vertex_map`` ``(H,)`` head vertices it is built on,
    ``faces`` ``(Fh, 3)`` indices into its own ``H`` vertices, ``thickness`` metres, ``rise``
    ``(H,)`` in [0, 1] the tall hat's extra offset profile (0 at the brim, 1 at the crown)."""

    vertex_map: Tensor
    faces: Tensor
    thickness: float
    rise: Tensor

    def vertices(
        self,
        head_vertices: Tensor,
        head_normals: Tensor,
        worn: Tensor,
        tall: Tensor | None = None,
        tall_hat_rise: float = TALL_HAT_RISE,
    ) -> Tensor:
        """``(B, H, 3)`` hat vertices over posed ``(B, V, 3)`` head vertices and their unit
        normals; where ``tall`` ``(B,)`` is True, the tall hat's (module docstring). Where
        ``worn`` ``(B,)`` is False every hat vertex collapses to the origin (inside the head):
        its faces have no area and never rasterise."""
        dtype = head_vertices.dtype
        offset = self.thickness * torch.ones(
            len(head_vertices), len(self.vertex_map), dtype=dtype, device=head_vertices.device
        )
        if tall is not None:
            offset = offset * (
                1 + tall_hat_rise * tall.to(dtype)[:, None] * self.rise.to(dtype)[None]
            )
        shell = (
            head_vertices[:, self.vertex_map] + offset[..., None] * head_normals[:, self.vertex_map]
        )
        return shell * worn.to(dtype)[:, None, None]


def build_hat(arrays: HeadArrays, thickness: float) -> Hat:
    """The hat of ``thickness`` metres over the head's faces above the brim (module docstring)."""
    origin, unit = eye_frame(arrays.v_template, arrays.faces)
    rel = (arrays.v_template - origin) / unit
    eyes = arrays.regions.get("eyeballs", np.zeros(arrays.num_vertices, bool))
    # front-back position: the cosine of the azimuth about the head's vertical axis through
    # its bounding box's centre, +1 at the front, -1 at the back
    head = rel[~eyes]
    centre = 0.5 * (head.min(0) + head.max(0))
    forward = np.cos(np.arctan2(rel[:, 0] - centre[0], rel[:, 2] - centre[2]))
    brim = BRIM_BACK + (BRIM_FRONT - BRIM_BACK) * 0.5 * (1 + forward)
    inside = (rel[:, 1] > brim) & ~eyes
    faces = arrays.faces[inside[arrays.faces].all(1)]
    if len(faces) == 0:
        raise ValueError(f"{arrays.source or 'head model'}: no faces above the hat's brim")
    used = np.unique(faces)
    remap = np.full(arrays.num_vertices, -1, np.int64)
    remap[used] = np.arange(len(used))
    # the tall hat's profile: the vertex's height from its brim to the crown, squared
    height = (rel[used, 1] - brim[used]) / max(float(rel[used, 1].max() - brim[used].min()), 1e-9)
    rise = np.clip(height, 0.0, 1.0) ** 2
    rise /= max(float(rise.max()), 1e-9)
    return Hat(
        torch.as_tensor(used, dtype=torch.long),
        torch.as_tensor(remap[faces], dtype=torch.long),
        float(thickness),
        torch.as_tensor(rise, dtype=torch.float32),
    )
