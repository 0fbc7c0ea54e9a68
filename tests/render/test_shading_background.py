import torch
import trimesh

from optimizer.render import (
    Camera,
    ShadingConfig,
    checkerboard,
    composite,
    random_backgrounds,
    rasterize,
    shade_lambert,
)


def test_lambert_on_a_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float32)[None]
    f = torch.as_tensor(sphere.faces)
    config = ShadingConfig(light_direction=(0.0, 0.0, 1.0), ambient=0.3, diffuse=0.7, albedo=1.0)
    frags = rasterize(v, f, Camera.orbit(0.0), 64)
    image = shade_lambert(v, f, frags, config)
    assert image.shape == (1, 3, 64, 64)
    centre = image[0, 0, 31:33, 31:33].mean()  # normal faces the light: ambient + diffuse
    assert abs(centre - 1.0) < 0.01
    edge = image[0, 0][frags.mask[0]].min()  # grazing at the rim: towards ambient
    assert edge < 0.6 and edge >= 0.3 - 1e-6
    assert (image[0][:, ~frags.mask[0]] == 0).all()
    assert torch.equal(image[:, 0], image[:, 1])  # grey


def test_backgrounds():
    g = torch.Generator().manual_seed(1)
    bg = random_backgrounds(64, 128, 128, g)
    assert bg.shape == (64, 3, 128, 128) and bg.min() >= 0 and bg.max() <= 1
    kinds = []
    for img in bg:
        colours = torch.unique(img.reshape(3, -1), dim=1)
        kinds.append(colours.shape[1])
        assert colours.shape[1] in (1, 2)
    assert 1 in kinds and 2 in kinds
    board = checkerboard(
        torch.zeros(1, 3),
        torch.ones(1, 3),
        torch.tensor([20]),
        torch.zeros(1, 2, dtype=torch.long),
        64,
        64,
    )
    row = board[0, 0, 0]
    assert torch.equal(row[:20], torch.zeros(20)) and torch.equal(row[20:40], torch.ones(20))
    # square sizes stay in 15..25 px: measure runs along rows of the checkerboards
    for img in bg:
        line = img[0, 64]
        changes = torch.nonzero(line[1:] != line[:-1])[:, 0]
        if len(changes) > 2:
            runs = changes[1:] - changes[:-1]
            assert runs.min() >= 15 and runs.max() <= 25
    image, alpha = torch.ones(1, 3, 4, 4), torch.zeros(1, 4, 4)
    alpha[0, :2] = 1
    out = composite(image, alpha, torch.zeros(1, 3, 4, 4))
    assert out[0, :, :2].eq(1).all() and out[0, :, 2:].eq(0).all()


def test_a_light_that_follows_the_camera_lights_the_back_as_the_front():
    """Full-circle training turns the light with the camera (``view_rotation``): a sphere seen
    from behind then shades as from the front; the paper's world light leaves it ambient only."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float32)[None]
    f = torch.as_tensor(sphere.faces)
    config = ShadingConfig(light_direction=(0.0, 0.0, 1.0), ambient=0.3, diffuse=0.7, albedo=1.0)
    front, back = Camera.orbit(0.0), Camera.orbit(180.0)
    frags_front, frags_back = rasterize(v, f, front, 64), rasterize(v, f, back, 64)
    world_front = shade_lambert(v, f, frags_front, config)
    assert torch.allclose(
        shade_lambert(v, f, frags_front, config, front.view[:, :3, :3]), world_front, atol=1e-5
    )
    world_back = shade_lambert(v, f, frags_back, config)
    assert (
        world_back[0, 0][frags_back.mask[0]] - 0.3
    ).abs().max() < 1e-5  # facing away: ambient only, flat
    following = shade_lambert(v, f, frags_back, config, back.view[:, :3, :3])
    assert abs(following[0, 0, 31:33, 31:33].mean() - 1.0) < 0.01
    assert (
        following - world_front
    ).abs().mean() < 1e-3  # the sphere from behind, lit as from the front
