"""Differentiable rendering in pure PyTorch: cameras, rasterisation, textures, soft
silhouettes, shading and backgrounds. Conventions are in ``camera.py`` and ``texture.py``."""

from .background import (
    BackgroundDraw,
    checkerboard,
    composite,
    draw_backgrounds,
    random_backgrounds,
    render_backgrounds,
)
from .camera import Camera
from .rasterize import Fragments, rasterize
from .renderer import Render, RenderConfig, Renderer
from .shading import ShadingConfig, shade_lambert, vertex_normals
from .silhouette import blur_radius_for, soft_silhouette
from .texture import downsample, interpolate, sample_texture

__all__ = [
    "BackgroundDraw",
    "Camera",
    "Fragments",
    "Render",
    "RenderConfig",
    "Renderer",
    "ShadingConfig",
    "blur_radius_for",
    "checkerboard",
    "composite",
    "downsample",
    "draw_backgrounds",
    "interpolate",
    "random_backgrounds",
    "rasterize",
    "render_backgrounds",
    "sample_texture",
    "shade_lambert",
    "soft_silhouette",
    "vertex_normals",
]
