"""The textureless shading cue: a grey Lambertian head under a fixed directional light."""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .rasterize import Fragments
from .texture import interpolate

__all__ = ["ShadingConfig", "vertex_normals", "shade_lambert"]


@dataclasses.dataclass
class ShadingConfig:
    #: world-space direction *towards* the light: from the front, above and to the right
    light_direction: tuple[float, float, float] = (0.3, 0.5, 1.0)
    ambient: float = 0.35
    diffuse: float = 0.65
    albedo: float = 0.8


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals ``(B, V, 3)`` of ``(B, V, 3)`` vertices."""
    if vertices.dim() == 2:
        vertices = vertices[None]
    a, b, c = (vertices[:, faces[:, i]] for i in range(3))
    face_n = torch.cross(b - a, c - a, dim=-1)  # length = twice the area
    normals = torch.zeros_like(vertices)
    for i in range(3):
        normals = normals.index_add(1, faces[:, i], face_n)
    return F.normalize(normals, dim=-1, eps=1e-20)


def shade_lambert(
    vertices: Tensor,
    faces: Tensor,
    fragments: Fragments,
    config: ShadingConfig | None = None,
    view_rotation: Tensor | None = None,
) -> Tensor:
    """Grey shaded image ``(B, 3, H, W)`` in ``[0, 1]``, zero on background pixels.

    ``albedo * (ambient + diffuse * max(0, n . l))`` with interpolated vertex normals
    (smooth shading) and two-sided lighting off: back-facing normals get ambient only.
    ``view_rotation`` ``(B, 3, 3)`` (the cameras' world-to-eye rotations): the light is fixed
    to the camera instead, ``light_direction`` read in eye coordinates, which is where the
    frontal camera (azimuth 0, elevation 0: the identity rotation) sees the world light, so
    every view of a full circle is lit as the front is (without it the back gets ambient only).
    """
    config = config or ShadingConfig()
    normals = vertex_normals(vertices, faces)
    n = F.normalize(interpolate(normals, faces, fragments), dim=-1, eps=1e-20)  # (B, H, W, 3)
    if view_rotation is not None:
        n = torch.einsum(
            "bij,bhwj->bhwi", view_rotation.to(n.dtype), n
        )  # normals in eye coordinates
    # the light as host numbers: a tensor copied to the GPU per render would make the host wait
    lx, ly, lz = config.light_direction
    norm = max(math.sqrt(lx * lx + ly * ly + lz * lz), 1e-12)  # no light: ambient only
    lambert = ((n[..., 0] * lx + n[..., 1] * ly + n[..., 2] * lz) / norm).clamp(min=0)
    value = config.albedo * (config.ambient + config.diffuse * lambert)
    value = value * fragments.mask.to(value.dtype)
    return value[:, None].expand(-1, 3, -1, -1)
