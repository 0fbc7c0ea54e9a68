"""Procedural skin textures in the head's UV layout.

The texture is painted in 3D, not in UV space: :func:`uv_surface` rasterises the UV layout
itself with our rasteriser (each UV triangle drawn at its UV position by an orthographic
camera), which gives every texel the rest-pose point of the surface it maps to and the
regions there. :func:`skin_texture` then colours those points: the named skin colour, a
smooth noise field over the surface (so neighbouring texels agree across UV seams), darker
lips and brows, the hair colour on the scalp, white eyeballs with a dark iris. This works
for any head with UVs (the stand-in's, FLAME's).

Feature positions are in the eye-anchored frame of ``regions.py`` (origin between the
eyeball centres, unit ``d`` = their distance), so they sit on the features of either head.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor

from ..head.flame_file import HeadArrays
from ..head.regions import eye_frame
from ..render import Camera, interpolate, rasterize

__all__ = ["UVSurface", "uv_surface", "skin_texture", "grey_texture"]


@dataclasses.dataclass
class UVSurface:
    """What each texel of a ``T x T`` texture shows (row 0 = top = ``v`` 1)."""

    covered: np.ndarray  # (T, T) bool: the texel lies inside a UV triangle
    position: np.ndarray  # (T, T, 3) rest-pose point in the eye frame, in units of d
    eyeball: (
        np.ndarray
    )  # (T, T, 3) position relative to its eyeball's centre (units of d); 0 elsewhere
    is_eyeball: np.ndarray  # (T, T) bool
    scalp: np.ndarray  # (T, T) float in [0, 1]: the scalp region, interpolated
    normal_z: np.ndarray  # (T, T) the rest normal's z (faces forward when > 0)


def _orthographic_identity(dtype=torch.float32) -> Camera:
    # clip = world (w = 1): a UV point (u, v) drawn at NDC (2u - 1, 2v - 1) is the texel the
    # sampler reads for that UV (texture.py: row 0 = v 1, pixel centres as camera.py's)
    eye = torch.eye(4, dtype=dtype)[None]
    return Camera(eye.clone(), eye.clone())


def uv_surface(arrays: HeadArrays, size: int) -> UVSurface:
    """Rasterise the UV layout of ``arrays`` at ``size x size`` texels (see module docstring)."""
    if arrays.uv_coords is None or arrays.uv_faces is None:
        raise ValueError(
            f"{arrays.source or 'head model'}: no UVs, so no texture can be painted on it"
        )
    vt = torch.as_tensor(arrays.uv_coords, dtype=torch.float32)
    flat = torch.cat(
        [2 * vt - 1, torch.zeros(len(vt), 1)], 1
    )  # every face at depth 0: UV charts do not overlap
    uv_faces = torch.as_tensor(arrays.uv_faces, dtype=torch.long)
    fragments = rasterize(flat[None], uv_faces, _orthographic_identity(), size)
    faces = torch.as_tensor(arrays.faces.astype(np.int64))
    origin, unit = eye_frame(arrays.v_template, arrays.faces)
    rest = torch.as_tensor((arrays.v_template - origin) / unit, dtype=torch.float32)
    position = interpolate(rest, faces, fragments)[0]
    regions = arrays.regions
    V = arrays.num_vertices
    eyes = regions.get("eyeballs", np.zeros(V, bool))
    # each eyeball's centre, per vertex (0 on the head), so a texel knows where it sits on its eye
    centre = np.zeros((V, 3))
    for name in ("left_eyeball", "right_eyeball"):
        if name in regions and regions[name].any():
            centre[regions[name]] = ((arrays.v_template[regions[name]] - origin) / unit).mean(0)
    eyeball = interpolate(rest - torch.as_tensor(centre, dtype=torch.float32), faces, fragments)[0]
    is_eye = (
        interpolate(torch.as_tensor(eyes, dtype=torch.float32)[:, None], faces, fragments)[
            0, ..., 0
        ]
        > 0.5
    )
    scalp = interpolate(
        torch.as_tensor(regions.get("scalp", np.zeros(V, bool)), dtype=torch.float32)[:, None],
        faces,
        fragments,
    )[0, ..., 0]
    from ..render.shading import vertex_normals

    normals = vertex_normals(torch.as_tensor(arrays.v_template, dtype=torch.float32), faces)[0]
    normal_z = interpolate(normals[:, 2:], faces, fragments)[0, ..., 0]
    covered = fragments.mask[0].numpy()
    eyeball = torch.where(is_eye[..., None], eyeball, torch.zeros_like(eyeball))
    return UVSurface(
        covered, position.numpy(), eyeball.numpy(), is_eye.numpy(), scalp.numpy(), normal_z.numpy()
    )


def _gauss(x: np.ndarray, centre: float, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - centre) / sigma) ** 2)


def _noise(
    points: np.ndarray, rng: np.random.Generator, waves: int = 6, frequency: float = 4.0
) -> np.ndarray:
    """A smooth random field on ``(..., 3)`` points (units of d), about unit std: a sum of
    ``waves`` plane waves of random direction and phase."""
    directions = rng.normal(size=(waves, 3)) * frequency
    phases = rng.uniform(0, 2 * np.pi, size=waves)
    return np.sin(points @ directions.T + phases).sum(-1) * np.sqrt(2.0 / waves)


def lips_and_brows(surface: UVSurface) -> tuple[np.ndarray, np.ndarray]:
    """``(T, T)`` weights in [0, 1] of the lips and the brows (the eye frame, units of d:
    the lips about 1.07 d below the eyes, the brows 0.35 d above them, on the front)."""
    x, y, z = np.moveaxis(surface.position, -1, 0)
    front = np.clip((surface.normal_z - 0.2) / 0.4, 0, 1) * (z > -0.5) * ~surface.is_eyeball
    lips = _gauss(x, 0, 0.28) * (_gauss(y, -0.95, 0.07) + _gauss(y, -1.18, 0.08)) * front
    brows = (_gauss(np.abs(x), 0.5, 0.22) * _gauss(y, 0.36, 0.06)) * front
    return np.clip(lips, 0, 1), np.clip(brows, 0, 1)


def skin_texture(
    surface: UVSurface,
    skin_rgb,
    hair_rgb,
    rng: np.random.Generator,
    noise: float = 0.08,
    hue_jitter: float = 0.04,
) -> np.ndarray:
    """``(3, T, T)`` float32 albedo in [0, 1]: the skin colour ``skin_rgb`` (with a per-image
    jitter of ``hue_jitter`` per channel and a smooth noise of relative amplitude ``noise``),
    lips at 0.55 and brows at 0.3 of it, ``hair_rgb`` on the scalp (None: bald, skin there),
    eyeballs white with a dark iris towards +z."""
    skin = np.clip(np.asarray(skin_rgb, float) + rng.uniform(-hue_jitter, hue_jitter, 3), 0, 1)
    field = _noise(surface.position, rng)
    albedo = skin[:, None, None] * (1 + noise * field)[None]
    lips, brows = lips_and_brows(surface)
    albedo = albedo * (1 - 0.45 * lips)[None] * (1 - 0.7 * brows)[None]
    if hair_rgb is not None:
        hair = np.clip(np.asarray(hair_rgb, float) + rng.uniform(-hue_jitter, hue_jitter, 3), 0, 1)
        strands = 1 + 0.5 * noise * _noise(surface.position, rng, frequency=12.0)
        w = np.clip((surface.scalp - 0.3) / 0.4, 0, 1)[None]
        albedo = albedo * (1 - w) + hair[:, None, None] * strands[None] * w
    eye = surface.eyeball
    radius = np.maximum(np.linalg.norm(eye, axis=-1), 1e-9)
    iris = (eye[..., 2] / radius) > 0.85
    eye_rgb = np.where(iris[None], 0.08, 0.92)
    albedo = np.where(surface.is_eyeball[None], eye_rgb, albedo)
    return np.clip(albedo, 0, 1).astype(np.float32)


def grey_texture(surface: UVSurface, albedo: float) -> np.ndarray:
    """``(3, T, T)`` uniform grey albedo (the textureless renders)."""
    return np.full((3, *surface.covered.shape), albedo, np.float32)


def as_tensor(texture: np.ndarray) -> Tensor:
    return torch.as_tensor(texture)[None]
