"""Rendering a written bundle (torch): the frames of videos and the images of the evaluation.

A bundle is rendered from its own arrays (FLAME's LBS on ``avatar.npz``), the camera of the
run that made it (field of view and radius from its resolved config), in three looks:

- ``color``: the baked RGB texture (``texture.png``), anti-aliased (rendered at twice the
  size, then downsampled). No model needed.
- ``decoded``: the paper's path: the latent texture rasterised at the run's ``render_size``
  (512), downsampled to its latent size (64), composited over the background's latent and
  decoded by the Stable Diffusion VAE; the decoded head is then laid over the background
  itself by its coverage at the output size, so that the background stays what it is per
  pixel (the evaluation's per-pixel RGB noise, a video's flat colour) instead of its blurred
  VAE reconstruction.
- ``geometry``: the textureless Lambert render of the mesh (the paper's "Geo" images).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from diffhead_formats.bundle import Bundle

from ..guidance.latent import rgb_to_latents_linear
from ..head.lbs import lbs
from ..render import RenderConfig, Renderer, downsample

__all__ = [
    "trained_sweep_views",
    "View",
    "BundleViews",
    "turntable_views",
    "sequence_views",
    "noise_backgrounds",
]


@dataclasses.dataclass
class View:
    """One frame: expression ``(E',)``, axis-angle pose ``(5, 3)``, camera angles in degrees."""

    expression: np.ndarray
    pose: np.ndarray
    azimuth: float = 0.0
    elevation: float = 0.0


def turntable_views(
    frames: int, num_expression: int, elevation: float = 0.0, sweep: float = 360.0
) -> list[View]:
    """``frames`` views at the neutral face, azimuth from 0 through ``sweep`` degrees."""
    zero_e, zero_p = np.zeros(num_expression), np.zeros((5, 3))
    return [View(zero_e, zero_p, sweep * i / frames, elevation) for i in range(frames)]


def trained_sweep_views(
    frames: int, num_expression: int, run: dict, elevation: float = 0.0
) -> list[View]:
    """A turntable over what the avatar was trained to be seen from (``run``: its bundle's
    ``config.run``): the whole circle for ``azimuth_mode`` "full" (the ``quality`` preset);
    else from the front to one end of ``azimuth_range`` and across to the other and back,
    a sine (the paper's front-only views never train the back of the head)."""
    if run.get("azimuth_mode") == "full":
        return turntable_views(frames, num_expression, elevation, 360.0)
    low, high = (float(a) for a in run.get("azimuth_range", (-30.0, 30.0)))
    centre, half = (low + high) / 2, (high - low) / 2
    zero_e, zero_p = np.zeros(num_expression), np.zeros((5, 3))
    return [
        View(zero_e, zero_p, centre + half * math.sin(2 * math.pi * i / frames), elevation)
        for i in range(frames)
    ]


def sequence_views(
    expression: np.ndarray,
    pose: np.ndarray,
    azimuth: float = 0.0,
    sway: float = 0.0,
    elevation: float = 0.0,
) -> list[View]:
    """One view per sequence frame (``(T, E)``, ``(T, 15)``); ``sway`` degrees of slow camera
    swing (one period over the clip) to show the 3D shape while it talks."""
    T = len(expression)
    return [
        View(
            expression[t],
            pose[t].reshape(5, 3),
            azimuth + sway * math.sin(2 * math.pi * t / max(T, 1)),
            elevation,
        )
        for t in range(T)
    ]


def noise_backgrounds(batch: int, size: int, generator: torch.Generator | None = None) -> Tensor:
    """``(B, 3, size, size)`` noise, ``U(0, 1)`` independently per pixel and RGB channel (mean
    0.5, std ``1 / sqrt(12)`` = 0.289): the evaluation's background (the paper's supplement),
    so that CLIP cannot match prompts on the silhouette against a flat colour."""
    return torch.rand(batch, 3, size, size, generator=generator)


class BundleViews:
    """Renders of one bundle at ``size`` pixels; all methods take a list of :class:`View`."""

    def __init__(self, bundle: Bundle, size: int = 512, device: torch.device | str = "cpu") -> None:
        self.bundle = bundle
        self.size = size
        self.device = torch.device(device)
        rig = bundle.rig
        f32 = dict(dtype=torch.float32, device=self.device)
        self.v_template = torch.as_tensor(rig["v_template"], **f32)
        self.exprdirs = torch.as_tensor(rig["shapedirs"], **f32)
        self.posedirs = torch.as_tensor(rig["posedirs"], **f32)
        self.J_regressor = torch.as_tensor(rig["J_regressor"], **f32)
        self.weights = torch.as_tensor(rig["weights"], **f32)
        self.parents = torch.as_tensor(bundle.parents, device=self.device)
        self.faces = torch.as_tensor(rig["f"], dtype=torch.long, device=self.device)
        self.uv_coords = torch.as_tensor(rig["vt"], **f32)
        self.uv_faces = torch.as_tensor(rig["ft"], dtype=torch.long, device=self.device)
        trained = dict(bundle.meta.get("config", {}).get("render", {}))
        camera = {k: trained[k] for k in ("fov", "radius", "shading") if k in trained}
        # 2x supersampling for the RGB and textureless looks; the trained sizes for the decoded one
        self.renderer = Renderer(RenderConfig(render_size=2 * size, latent_size=size, **camera))
        # the decoded look at the sizes the run trained at (RenderConfig's own defaults for an
        # older bundle that did not record them)
        sizes = {k: trained[k] for k in ("render_size", "latent_size") if k in trained}
        self.latent_renderer = Renderer(RenderConfig(**sizes, **camera))
        self._texture_rgb: Tensor | None = None
        self._texture_latent: Tensor | None = None

    # -- inputs --------------------------------------------------------------------------------------
    @property
    def texture_rgb(self) -> Tensor:
        """``(1, 3, H, W)`` in [0, 1]: texture.png, else the linear decoding of the latent."""
        if self._texture_rgb is None:
            from PIL import Image

            from diffhead_formats.bundle import latent_to_rgb

            if self.bundle.texture_png is not None:
                rgb = np.asarray(Image.open(self.bundle.texture_png).convert("RGB"))
            else:
                rgb = latent_to_rgb(
                    self.bundle.texture_latent, self.bundle.meta.get("latent_to_rgb")
                )
            self._texture_rgb = (
                torch.as_tensor(np.array(rgb), device=self.device).permute(2, 0, 1)[None].float()
                / 255
            )
        return self._texture_rgb

    @property
    def texture_latent(self) -> Tensor:
        if self.bundle.texture_latent is None:
            raise ValueError(
                f"{self.bundle.folder}: the bundle has no texture_latent.npy, so it cannot be "
                "decoded by the VAE; use the baked texture instead"
            )
        if self._texture_latent is None:
            self._texture_latent = torch.as_tensor(self.bundle.texture_latent, device=self.device)[
                None
            ].float()
        return self._texture_latent

    def vertices(self, views: list[View]) -> Tensor:
        """``(B, V, 3)`` posed vertices (FLAME's LBS on the bundle's arrays)."""
        E = self.exprdirs.shape[2]
        expr = np.zeros((len(views), E), np.float32)
        for i, v in enumerate(views):
            e = np.asarray(v.expression, np.float32)[:E]
            expr[i, : len(e)] = e
        pose = np.stack([np.asarray(v.pose, np.float32).reshape(5, 3) for v in views])
        vertices, _ = lbs(
            torch.as_tensor(expr, device=self.device),
            torch.as_tensor(pose, device=self.device),
            self.v_template,
            self.exprdirs,
            self.posedirs,
            self.J_regressor,
            self.parents,
            self.weights,
        )
        return vertices

    def _camera(self, renderer: Renderer, views: list[View]):
        return renderer.camera(
            [v.azimuth for v in views], [v.elevation for v in views], device=self.device
        )

    # -- looks ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def color(self, views: list[View], background: Tensor) -> Tensor:
        """``(B, 3, size, size)``: the baked RGB texture over ``background`` ``(B, 3, size, size)``."""
        out = self.renderer.features(
            self.vertices(views),
            self.faces,
            self.uv_coords,
            self.uv_faces,
            self.texture_rgb.expand(len(views), -1, -1, -1),
            self._camera(self.renderer, views),
        )
        # features are premultiplied (zero where no face): add the background where uncovered
        return (out.image + (1 - out.alpha) * background.to(self.device)).clamp(0, 1)

    @torch.no_grad()
    def geometry(
        self, views: list[View], background: Tensor, light_follows_camera: bool = False
    ) -> Tensor:
        """``(B, 3, size, size)``: the textureless mesh (Lambert) over ``background``; the
        shading cue's fixed light, or with ``light_follows_camera`` one that turns with each
        view (a turntable's back of the head is then lit, not a flat silhouette)."""
        out = self.renderer.shading(
            self.vertices(views),
            self.faces,
            self._camera(self.renderer, views),
            size=self.size,
            light_follows_camera=light_follows_camera,
        )
        # the downsampled shading is premultiplied (zero off the mesh), as the features are
        return (out.image + (1 - out.alpha) * background.to(self.device)).clamp(0, 1)

    def textured(
        self,
        views: list[View],
        background: Tensor,
        decode: Callable[[Tensor], Tensor] | None = None,
    ) -> Tensor:
        """The textured look: ``decoded`` with a VAE ``decode`` function, else ``color``."""
        return (
            self.color(views, background)
            if decode is None
            else self.decoded(views, background, decode)
        )

    @torch.no_grad()
    def decoded(
        self, views: list[View], background: Tensor, decode: Callable[[Tensor], Tensor]
    ) -> Tensor:
        """``(B, 3, size, size)``: the latent texture decoded by ``decode`` (the VAE), as in training."""
        r = self.latent_renderer
        vertices = self.vertices(views)
        out = r.features(
            vertices,
            self.faces,
            self.uv_coords,
            self.uv_faces,
            self.texture_latent.expand(len(views), -1, -1, -1),
            self._camera(r, views),
        )
        background = background.to(self.device)
        bg = torch.nn.functional.interpolate(
            background, size=r.config.render_size, mode="bilinear", align_corners=False
        )
        bg_latent = rgb_to_latents_linear(downsample(bg, r.config.latent_size))
        rgb = decode(out.image + (1 - out.alpha) * bg_latent)
        if rgb.shape[-1] != self.size:
            rgb = torch.nn.functional.interpolate(
                rgb, size=self.size, mode="bilinear", antialias=True, align_corners=False
            )
        # the VAE reconstructs the background blurred (8 pixels per latent): keep the decoded
        # head only, by its coverage at the output size, over the background as it is
        coverage = self.coverage(views, vertices)
        return (rgb.clamp(0, 1) * coverage + (1 - coverage) * background).clamp(0, 1)

    @torch.no_grad()
    def coverage(self, views: list[View], vertices: Tensor | None = None) -> Tensor:
        """``(B, 1, size, size)`` share of each pixel the head covers (2x supersampled)."""
        vertices = self.vertices(views) if vertices is None else vertices
        fragments = self.renderer.rasterize(
            vertices, self.faces, self._camera(self.renderer, views)
        )
        return downsample(fragments.mask[:, None].float(), self.size)
