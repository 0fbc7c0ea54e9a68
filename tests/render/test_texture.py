import numpy as np
import torch

from optimizer.head import prepare_template
from optimizer.render import RenderConfig, Renderer, downsample, interpolate, sample_texture


def test_texel_centre_convention():
    texture = torch.arange(12.0).reshape(1, 1, 3, 4)  # rows top to bottom
    r, c = 2, 1  # texel (row 2, col 1): u = 1.5 / 4, v = 1 - 2.5 / 3
    uv = torch.tensor([[[[(c + 0.5) / 4, 1 - (r + 0.5) / 3]]]])
    assert sample_texture(texture, uv).item() == texture[0, 0, r, c].item()
    # halfway between two texel centres: the mean
    uv = torch.tensor([[[[(c + 1.0) / 4, 1 - (r + 0.5) / 3]]]])
    assert np.isclose(
        sample_texture(texture, uv).item(),
        0.5 * (texture[0, 0, r, c] + texture[0, 0, r, c + 1]).item(),
    )


def test_texture_gradient_matches_finite_differences():
    g = torch.Generator().manual_seed(0)
    texture = torch.rand(1, 4, 6, 5, dtype=torch.float64, generator=g, requires_grad=True)
    uv = torch.rand(1, 3, 7, 2, dtype=torch.float64, generator=g)
    assert torch.autograd.gradcheck(lambda t: sample_texture(t, uv), (texture,))
    uv.requires_grad_()
    assert torch.autograd.gradcheck(lambda u: sample_texture(texture.detach(), u), (uv,))


def test_supersampled_render_reaches_every_touched_texel(standin):
    t = prepare_template(standin.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)[None]
    f = torch.as_tensor(t.head.faces)
    uv = torch.as_tensor(t.head.uv_coords, dtype=torch.float32)
    uvf = torch.as_tensor(t.head.uv_faces)
    renderer = Renderer(RenderConfig(render_size=512, latent_size=64))
    cam = renderer.camera([0.0, 25.0])
    size = 256
    texture = torch.ones(1, 4, size, size, requires_grad=True)
    out = renderer.features(v, f, uv, uvf, texture, cam)
    assert out.image.shape == (2, 4, 64, 64) and out.alpha.shape == (2, 1, 64, 64)
    out.image.sum().backward()
    # the texels a covered 512 px pixel samples bilinearly (weight > 0)
    frags = renderer.rasterize(v, f, cam)
    pix_uv = interpolate(uv, uvf, frags)[frags.mask]
    x = pix_uv[:, 0] * size - 0.5
    y = (1 - pix_uv[:, 1]) * size - 0.5
    touched = torch.zeros(size, size, dtype=torch.bool)
    for dx in (0, 1):
        for dy in (0, 1):
            cx = (torch.floor(x) + dx).clamp(0, size - 1).long()
            cy = (torch.floor(y) + dy).clamp(0, size - 1).long()
            wx = 1 - (x - torch.floor(x) - dx).abs()
            wy = 1 - (y - torch.floor(y) - dy).abs()
            keep = (wx * wy) > 0
            touched[cy[keep], cx[keep]] = True
    grad = texture.grad[0, 0]
    print(
        f"texels touched by the 512 px render: {int(touched.sum())}, with gradient: {int((grad[touched] > 0).sum())}"
    )
    assert (grad[touched] > 0).all()
    assert (grad[~touched] == 0).all()
    # plain bilinear downsampling (no anti-aliasing) reads 4 of every 64 pixels: it misses many
    texture.grad = None
    image = sample_texture(texture, interpolate(uv, uvf, frags)) * frags.mask[:, None]
    torch.nn.functional.interpolate(
        image, size=64, mode="bilinear", align_corners=False
    ).sum().backward()
    reached = (texture.grad[0, 0][touched] > 0).float().mean().item()
    print(f"plain bilinear downsampling reaches {100 * reached:.0f} % of them")
    assert reached < 0.6


def test_downsample_preserves_constant_and_mean():
    x = torch.rand(2, 3, 512, 512)
    y = downsample(x, 64)
    assert y.shape == (2, 3, 64, 64)
    assert torch.allclose(downsample(torch.ones(1, 1, 512, 512), 64), torch.ones(1, 1, 64, 64))
    assert abs(y.mean() - x.mean()) < 1e-3
