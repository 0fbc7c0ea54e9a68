import shutil

import numpy as np
import torch
from PIL import Image

from diffhead_formats.bundle import read_bundle
from optimizer.bundle.renders import BundleViews, View, sequence_views, turntable_views
from optimizer.guidance.sds import load_vae, vae_decode


def _views(E):
    rng = np.random.default_rng(0)
    poses = rng.normal(size=(3, 5, 3)) * 0.3
    poses[:, 0] = 0  # the camera orbits; the root stays
    return [
        View(rng.normal(size=E), p, az, el)
        for p, (az, el) in zip(poses, ((0, 0), (25, -10), (-40, 15)))
    ]


def test_vertices_are_the_bundles_articulation(smoke_bundle):
    bundle = read_bundle(smoke_bundle)
    views = _views(bundle.num_expression)
    torch_vertices = BundleViews(bundle, 64).vertices(views).double().numpy()
    numpy_vertices = bundle.vertices(
        np.stack([v.expression for v in views]), np.stack([v.pose for v in views])
    )
    assert np.abs(torch_vertices - numpy_vertices).max() < 1e-5


def test_color_render_shows_the_texture_over_the_background(smoke_bundle, tmp_path):
    folder = tmp_path / "flat"
    shutil.copytree(smoke_bundle, folder)
    colour = np.array([50, 150, 100], np.uint8)
    Image.fromarray(np.broadcast_to(colour, (64, 64, 3)).copy()).save(folder / "texture.png")
    views_of = BundleViews(read_bundle(folder), 64)
    views = _views(views_of.bundle.num_expression)
    background = torch.rand(3, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    image = views_of.color(views, background)
    frags = views_of.renderer.rasterize(
        views_of.vertices(views), views_of.faces, views_of._camera(views_of.renderer, views)
    )
    # 2x supersampled, anti-aliased: a pixel sees about 3 render pixels either way
    mask = frags.mask[:, None].float()
    inside = -torch.nn.functional.max_pool2d(-mask, 6, 2, 2)[:, 0] == 1
    outside = torch.nn.functional.max_pool2d(mask, 6, 2, 2)[:, 0] == 0
    assert (
        inside.float().mean() > 0.15 and outside.float().mean() > 0.2
    )  # the head covers a good share
    assert torch.allclose(
        image.permute(0, 2, 3, 1)[inside], torch.as_tensor(colour / 255).float(), atol=1e-5
    )
    assert torch.allclose(
        image.permute(0, 2, 3, 1)[outside], background.permute(0, 2, 3, 1)[outside], atol=1e-6
    )
    grey = views_of.geometry(views, background).permute(0, 2, 3, 1)[inside]
    assert torch.allclose(grey[:, 0], grey[:, 2]) and grey.std() > 0.02  # shaded, untextured
    # both looks composite once: linear in the background with slope (1 - coverage), no dark fringe
    zeros, ones = torch.zeros_like(background), torch.ones_like(background)
    for look in (views_of.color, views_of.geometry):
        slope = look(views, ones) - look(views, zeros)
        assert torch.allclose(
            slope, slope[:, :1].expand_as(slope), atol=1e-6
        )  # the same for every channel
        assert float(slope[:, 0][inside].abs().max()) < 1e-6 and torch.allclose(
            slope[:, 0][outside], torch.ones(1)
        )
    # over black, the textureless look is the renderer's premultiplied shading itself (no alpha^2 fringe)
    shading = views_of.renderer.shading(
        views_of.vertices(views),
        views_of.faces,
        views_of._camera(views_of.renderer, views),
        size=64,
    ).image
    assert torch.allclose(views_of.geometry(views, zeros), shading.clamp(0, 1), atol=1e-6)
    flat = torch.as_tensor(colour / 255).float()[None, :, None, None].expand(3, 3, 64, 64)
    assert torch.allclose(
        views_of.color(views, flat), flat, atol=1e-5
    )  # same colour inside and out: no seam


def test_decoded_render_uses_the_vae_at_the_trained_sizes(smoke_bundle, offline_models):
    bundle = read_bundle(smoke_bundle)
    trained = bundle.meta["config"]["render"]
    vae = load_vae(str(offline_models["sd"]))
    seen = []

    def decode(latents):
        seen.append(tuple(latents.shape))
        return vae_decode(vae, latents)

    image = BundleViews(bundle, 96).decoded(
        _views(bundle.num_expression)[:2], torch.full((2, 3, 96, 96), 0.5), decode
    )
    latent = trained["latent_size"]
    assert (
        seen == [(2, 4, latent, latent)]
        and image.shape == (2, 3, 96, 96)
        and 0 <= float(image.min()) <= float(image.max()) <= 1
    )
    # the decoded head over the background itself: where the head covers nothing, the background
    # exactly (per pixel, not its VAE reconstruction)
    views_of = BundleViews(bundle, 96)
    views = _views(bundle.num_expression)[:2]
    noise = torch.rand(2, 3, 96, 96, generator=torch.Generator().manual_seed(0))
    coverage = views_of.coverage(views).expand(-1, 3, -1, -1)
    assert (
        float((coverage == 0).float().mean()) > 0.2 and float((coverage == 1).float().mean()) > 0.05
    )
    over_noise = views_of.decoded(views, noise, decode)
    assert torch.equal(over_noise[coverage == 0], noise[coverage == 0])
    flat = torch.full_like(noise, 0.5)
    decoded_flat = views_of.decoded(views, flat, decode)
    assert torch.allclose(decoded_flat[coverage == 0], flat[coverage == 0])
    inside = coverage == 1
    assert (over_noise[inside] - noise[inside]).abs().mean() > 0.1  # the head, not the noise


def test_frame_schedules():
    turn = turntable_views(8, 4, elevation=10)
    assert [v.azimuth for v in turn] == [45.0 * i for i in range(8)] and all(
        v.elevation == 10 for v in turn
    )
    seq = sequence_views(np.ones((5, 4)), np.zeros((5, 15)), azimuth=10, sway=20)
    assert len(seq) == 5 and seq[0].azimuth == 10 and max(abs(v.azimuth - 10) for v in seq) > 15
