import numpy as np
import torch

from optimizer.bundle.bake import bake_agreement, bake_texture, pull_push
from optimizer.guidance.latent import latents_to_rgb_linear
from optimizer.train.loop import Trainer
from tests.train.helpers import smoke_config


def _linear_decode(latents):
    # a view-consistent decoder: the linear latent -> RGB map, upsampled 8x like the VAE
    up = torch.nn.functional.interpolate(
        latents, scale_factor=8, mode="bilinear", align_corners=False
    )
    return latents_to_rgb_linear(up)


def test_pull_push_fills_every_texel_and_keeps_known_ones():
    values = torch.zeros(3, 16, 16)
    weights = torch.zeros(16, 16)
    values[:, 3, 4] = torch.tensor([1.0, 0.5, 0.25])
    weights[3, 4] = 1
    out = pull_push(values, weights)
    assert torch.allclose(out[:, 3, 4], values[:, 3, 4])
    assert torch.allclose(out, values[:, 3, 4][:, None, None].expand(3, 16, 16), atol=1e-6)


def test_baked_texture_reproduces_the_decoded_renders(tmp_path, tiny_guidance):
    config = smoke_config(tmp_path, **{"render.render_size": 256, "render.latent_size": 32})
    trainer = Trainer(config, tmp_path / "bake", guidance=tiny_guidance)
    with torch.no_grad():  # a smooth latent texture with visible structure
        g = torch.Generator().manual_seed(0)
        trainer.recipe.avatar.texture.copy_(
            torch.nn.functional.interpolate(
                torch.randn(1, 4, 8, 8, generator=g) * 1.5,
                size=64,
                mode="bilinear",
                align_corners=False,
            )
        )
    views = dict(azimuths=(-60.0, -30.0, 0.0, 30.0, 60.0), elevations=(-10.0, 10.0))
    texture = bake_texture(
        trainer.recipe.avatar, trainer.recipe.renderer, _linear_decode, 256, **views
    )
    assert texture.shape == (256, 256, 3) and texture.dtype == np.uint8
    consistent = bake_agreement(
        trainer.recipe.avatar, trainer.recipe.renderer, _linear_decode, texture, **views
    )
    vae_texture = bake_texture(
        trainer.recipe.avatar, trainer.recipe.renderer, tiny_guidance.decode, 256, **views
    )
    vae = bake_agreement(
        trainer.recipe.avatar, trainer.recipe.renderer, tiny_guidance.decode, vae_texture, **views
    )
    print(
        f"baked texture vs decoded renders: {consistent:.1f} dB with a view-consistent decoder, "
        f"{vae:.1f} dB with the tiny random-weight VAE"
    )
    assert consistent > 30 and vae > 15
