"""An iteration's views as the guidance sees them: the latent-texture features ``F`` and the
textureless shading cue ``I``, each over its background in latent space, blended
``alpha F + (1 - alpha) I``; the encoder that takes RGB into latents; the encoded background
pool (``run.background_pool``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..guidance.interface import RenderContext
from ..guidance.latent import rgb_to_latents_linear
from ..landmarks import LandmarkAnnotator
from ..render import BackgroundDraw, composite, downsample, draw_backgrounds, render_backgrounds

if TYPE_CHECKING:
    from .recipe import Recipe, Scene

__all__ = ["LatentRenderer"]


class LatentRenderer:
    """Renders a recipe's scenes into latents (:meth:`render`), with the run's encoder
    (:meth:`to_latent`) and background pool (:meth:`background_pool`)."""

    def __init__(self, recipe: Recipe) -> None:
        self.recipe = recipe
        config = recipe.config
        #: the ControlNet's conditioning image of each view (``guidance.controlnet``), or None
        self._annotator = (
            LandmarkAnnotator(recipe.landmarks, 8 * config.render.latent_size, recipe.device)
            if config.guidance.controlnet
            else None
        )
        self._pool: tuple[BackgroundDraw, Tensor] | None = None  # the pool on the device

    def render(self, scene: Scene) -> tuple[Tensor, RenderContext]:
        """``alpha F + (1 - alpha) I`` in latent space ``(B, 4, h, w)``: the latent-texture
        features ``F`` (hard rasterisation: no gradient to the geometry) and the textureless
        shading image ``I``, each over the background."""
        recipe = self.recipe
        timer, av, renderer = recipe.timer, recipe.avatar, recipe.renderer
        head, alpha, B = av.head, scene.draw.alpha, recipe.config.run.views_per_iteration
        with timer("render_features"):
            with torch.no_grad():
                vertices = av.vertices(scene.expression, scene.pose)
                budget = recipe.state.budgets.get("render")
                fragments = renderer.rasterize(vertices, head.faces, scene.camera, budget=budget)
            features = renderer.features(
                vertices,
                head.faces,
                head.uv_coords,
                head.uv_faces,
                av.texture,
                scene.camera,
                fragments=fragments,
            )
        pooled = scene.background_latent
        with torch.no_grad():
            if alpha < 1.0:
                with timer("render_shading"):
                    # all round the head the light turns with the camera: a world light from the
                    # front would leave back views an ambient-only, flat cue
                    shade = renderer.shading(
                        vertices,
                        head.faces,
                        scene.camera,
                        fragments=fragments,
                        size=renderer.size,
                        light_follows_camera=recipe.config.run.azimuth_mode == "full",
                    )
                    shaded_rgb = composite(shade.image, shade.alpha, scene.background)
                with timer("shading_encode"):
                    if pooled is not None:
                        background_latent, shaded_latent = pooled, self.to_latent(shaded_rgb)
                    else:  # one encoder call for both
                        both = self.to_latent(torch.cat([scene.background, shaded_rgb]))
                        background_latent, shaded_latent = both[:B], both[B:]
            else:
                with timer("shading_encode"):
                    background_latent = shaded_latent = (
                        pooled if pooled is not None else self.to_latent(scene.background)
                    )
        feature_latent = features.image + (1 - features.alpha) * background_latent
        latents = alpha * feature_latent + (1 - alpha) * shaded_latent
        control = None
        if self._annotator is not None:
            with timer("landmark_annotation"):  # the rendered mesh's own landmarks
                control = self._annotator(vertices, scene.camera, fragments)
        context = RenderContext(
            scene.camera,
            scene.expression,
            scene.pose,
            background_latent,
            shaded_latent,
            alpha,
            scene.draw.azimuth,
            control=control,
        )
        return latents, context

    def to_latent(self, rgb_full: Tensor) -> Tensor:
        """RGB at render size -> latent at latent size, by the configured encoder."""
        recipe = self.recipe
        encoder = recipe.config.run.shading_encoder
        if encoder == "vae":
            return recipe.guidance.encode(rgb_full)
        if encoder == "tiny_vae":
            return recipe.guidance.encode_tiny(rgb_full)
        return rgb_to_latents_linear(downsample(rgb_full, recipe.config.render.latent_size))

    @property
    def pools_backgrounds(self) -> bool:
        """Whether backgrounds come from the encoded pool (``run.background_pool``)."""
        run = self.recipe.config.run
        return run.background_pool > 0 and run.shading_encoder != "linear"

    def background_pool(self) -> tuple[BackgroundDraw, Tensor]:
        """The pooled backgrounds' draws on the device and their latents ``(P, 4, h, w)``:
        drawn once per run from its generator (checkpointed) and encoded (in
        ``run.decode_batch`` chunks) at first use."""
        recipe = self.recipe
        run, state = recipe.config.run, recipe.state
        if state.pool_draw is None:
            state.pool_draw = draw_backgrounds(run.background_pool, state.generator)
        if self._pool is None:
            R, step = recipe.renderer.size, run.decode_batch
            draw = state.pool_draw.to(recipe.device)
            with torch.no_grad():
                parts = [
                    self.to_latent(render_backgrounds(draw[s : s + step], R, R))
                    for s in range(0, len(draw.square), step)
                ]
            self._pool = (draw, torch.cat(parts))
        return self._pool

    def forget_pool(self) -> None:
        """Drop the encoded pool (encoded again from ``state.pool_draw`` at next use)."""
        self._pool = None
