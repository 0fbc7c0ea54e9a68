"""Small configurations and analytic parts for optimiser tests."""

from __future__ import annotations

import torch

from optimizer.guidance.sds import sds_gradient, sds_surrogate_loss
from optimizer.train.config import build_config


def smoke_config(tmp_path, **overrides):
    sets = {"segment.kind": "background", "run.device": "cpu"}
    sets.update(overrides)
    return build_config("a zombie", "smoke", overrides=sets)


class TargetTextureGuidance:
    """Distillation (``method``: sds, csd or nfsd, through ``sds_gradient``) whose denoiser is
    optimal for one known texture: every prompt's distribution is centred on the blended latent
    that the *target* texture would have produced for this iteration's render, the prompt a
    point mass there, the unconditional row ``N(target, 0.5^2)`` and the negative one
    ``N(target, 1)`` (``tests.guidance.analytic.gaussian_noise_prediction``), so that each
    method's fixed point is the target. SDS at scale 1 is the point mass's ``eps_c - eps``."""

    #: the rows' embeddings are markers: the value is the row's std
    UNCOND_STD, COND_STD, NEGATIVE_STD = 0.5, 0.0, 1.0

    def __init__(
        self,
        trainer,
        target_texture: torch.Tensor,
        decode=None,
        method: str = "sds",
        guidance_scale: float = 1.0,
        weighting: str = "uniform",
    ) -> None:
        self.trainer = trainer
        self.target = target_texture
        self._decode = decode
        self.method, self.guidance_scale, self.weighting = method, guidance_scale, weighting
        self.prompts, self.azimuths = (
            [],
            [],
        )  # what the loop asked for and the views' azimuths, per iteration
        from optimizer.guidance.offline_models import sd_alphas_cumprod

        self.alphas = sd_alphas_cumprod()

    def prepare(self, prompt):
        pass

    def loss(self, latents, prompt, progress, generator, context):
        from tests.guidance.analytic import gaussian_noise_prediction

        self.prompts.append(prompt)
        self.azimuths.append(context.azimuth)
        tr = self.trainer
        head = tr.recipe.avatar.head
        with torch.no_grad():
            vertices = tr.recipe.avatar.vertices(context.expression, context.pose)
            feats = tr.recipe.renderer.features(
                vertices, head.faces, head.uv_coords, head.uv_faces, self.target, context.camera
            )
            target = (
                context.alpha * (feats.image + (1 - feats.alpha) * context.background_latent)
                + (1 - context.alpha) * context.shaded_latent
            )
        B = latents.shape[0]
        alphas = self.alphas

        class PerViewGaussians:  # the optimal denoiser of N(target, std^2) per row, std = the marker
            alphas_cumprod = alphas

            def __call__(self, x_t, t, embeddings):
                a = alphas[t][:, None, None, None]
                mean = target.repeat(x_t.shape[0] // B, 1, 1, 1)
                return gaussian_noise_prediction(
                    a, x_t, mean, embeddings[:, 0, 0][:, None, None, None]
                )

        t = torch.randint(20, 981, (B,), generator=generator)
        noise = torch.randn(latents.shape, generator=generator)
        uncond, cond, negative = (
            torch.full((1, 1, 1), v) for v in (self.UNCOND_STD, self.COND_STD, self.NEGATIVE_STD)
        )
        g = sds_gradient(
            PerViewGaussians(),
            latents,
            t,
            noise,
            uncond,
            cond,
            self.guidance_scale,
            self.weighting,
            self.method,
            negative,
        )
        return sds_surrogate_loss(latents, g), g, t

    def decode(self, latents):
        from optimizer.guidance.latent import latents_to_rgb_linear

        up = torch.nn.functional.interpolate(
            latents, scale_factor=8, mode="bilinear", align_corners=False
        )
        return latents_to_rgb_linear(up)

    def encode(self, images):
        raise AssertionError("not used with the linear shading encoder")


class TargetMeshSegmenter:
    """Reference masks = the hard silhouette of a known target mesh (an analytic segmenter);
    ``as_the_loss_sees_it``: instead, the target's soft silhouette at the loss's size, upsampled
    as the loss upsamples it, at 0.5 (the soft silhouette of a finely tessellated mesh is
    fatter than its hard one: 1.5 mm at the outline on the real FLAME template at 64 px);
    ``soft_values``: that soft silhouette itself, not thresholded, each view computed by the
    very call the loss makes (one camera at a time), so that at the target L_seg's residual is
    exactly zero."""

    needs_backgrounds = False

    def __init__(
        self,
        trainer,
        target_vertices: torch.Tensor,
        as_the_loss_sees_it: bool = False,
        soft_values: bool = False,
    ) -> None:
        self.trainer = trainer
        self.target = target_vertices
        self.soft = as_the_loss_sees_it
        self.soft_values = soft_values

    def __call__(self, images, centre, boxes, backgrounds=None):
        tr = self.trainer
        if self.soft_values:
            size = images.shape[-1]
            with torch.no_grad():
                views = [
                    torch.nn.functional.interpolate(
                        tr.recipe.renderer.silhouette(
                            self.target[None],
                            tr.recipe.avatar.head.faces,
                            tr.recipe.masks.cameras[k],
                        ),
                        size=(size, size),
                        mode="bilinear",
                        align_corners=False,
                    )[0, 0]
                    for k in range(len(tr.recipe.mask_azimuths))
                ]
            return torch.stack(views), torch.ones(len(images), dtype=torch.bool)
        cam = tr.recipe.renderer.camera(tr.recipe.mask_azimuths, 0.0)
        target = self.target[None].expand(len(tr.recipe.mask_azimuths), -1, -1)
        size = images.shape[-1]
        if self.soft:
            with torch.no_grad():
                soft = tr.recipe.renderer.silhouette(target, tr.recipe.avatar.head.faces, cam)
            up = torch.nn.functional.interpolate(
                soft, size=(size, size), mode="bilinear", align_corners=False
            )
            return up[:, 0] > 0.5, torch.ones(len(images), dtype=torch.bool)
        frags = tr.recipe.renderer.rasterize(target, tr.recipe.avatar.head.faces, cam, size=size)
        return frags.mask, torch.ones(len(images), dtype=torch.bool)


class NoGuidance:
    """No SDS: a zero loss (so the texture gets a zero gradient and Adam leaves it exactly
    where it is), for tests of the geometry step alone. ``decode`` only gives the reference
    views their size (the analytic segmenters do not look at the pixels)."""

    def prepare(self, prompt):
        pass

    def loss(self, latents, prompt, progress, generator, context=None):
        return latents.sum() * 0.0, torch.zeros_like(latents), torch.zeros(latents.shape[0])

    def decode(self, latents):
        return torch.nn.functional.interpolate(latents[:, :3], scale_factor=8, mode="nearest")
