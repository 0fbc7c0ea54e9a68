import math

import numpy as np
import torch

from optimizer.render import Camera


def _to_ndc(camera, points):
    M = camera.full_matrix
    h = torch.cat([points, torch.ones(*points.shape[:-1], 1)], -1) @ M.transpose(1, 2)
    return h[..., :3] / h[..., 3:]


def test_orbit_positions_and_frontal_view():
    cam = Camera.orbit([0.0, 90.0, -90.0, 0.0], [0.0, 0.0, 0.0, 90.0 - 1e-3], 0.7)
    pos = cam.position
    assert torch.allclose(pos[0], torch.tensor([0.0, 0.0, 0.7]), atol=1e-6)  # frontal: on +Z
    assert torch.allclose(pos[1], torch.tensor([0.7, 0.0, 0.0]), atol=1e-6)  # +azimuth: towards +X
    assert torch.allclose(pos[2], torch.tensor([-0.7, 0.0, 0.0]), atol=1e-6)
    assert pos[3, 1] > 0.69  # +elevation: up
    # the target projects to the image centre; eye space looks down -Z
    ndc = _to_ndc(cam, torch.zeros(4, 1, 3))
    assert torch.allclose(ndc[..., :2], torch.zeros(4, 1, 2), atol=1e-6)
    eye = torch.cat([torch.zeros(4, 1, 3), torch.ones(4, 1, 1)], -1) @ cam.view.transpose(1, 2)
    assert torch.allclose(eye[..., 2], torch.full((4, 1), -0.7), atol=1e-6)


def test_image_axes_and_pixel_centres():
    cam = Camera.orbit(0.0, 0.0, 1.0, fov=90.0)
    # frontal camera: world +X appears on the right, +Y at the top (OpenGL NDC)
    ndc = _to_ndc(cam, torch.tensor([[[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]]))
    assert ndc[0, 0, 0] > 0 and ndc[0, 1, 1] > 0
    # with fov 90 at distance 1, x = tan(45) = 1 maps to the right edge of the image
    edge = _to_ndc(cam, torch.tensor([[[1.0, 0.0, 0.0]]]))
    assert math.isclose(edge[0, 0, 0].item(), 1.0, rel_tol=1e-6)
    x, y = Camera.pixel_centres_ndc(4, 8)
    assert torch.allclose(x, torch.tensor([2 * (j + 0.5) / 8 - 1 for j in range(8)]))
    assert torch.allclose(y, torch.tensor([1 - 2 * (i + 0.5) / 4 for i in range(4)]))
    # NDC depth spans [-1, 1] between the clipping planes
    near = _to_ndc(cam, torch.tensor([[[0.0, 0.0, 1.0 - cam.znear]]]))
    far = _to_ndc(cam, torch.tensor([[[0.0, 0.0, 1.0 - cam.zfar]]]))
    assert math.isclose(near[0, 0, 2].item(), -1.0, abs_tol=1e-5) and math.isclose(
        far[0, 0, 2].item(), 1.0, abs_tol=1e-4
    )


def test_batching_and_indexing():
    cam = Camera.orbit(np.linspace(-30, 30, 61), 0.0, 0.7)
    assert (
        cam.batch_size == 61 and cam.view.shape == (61, 4, 4) and cam.projection.shape == (61, 4, 4)
    )
    one = cam[30]
    assert one.batch_size == 1 and torch.allclose(
        one.position, torch.tensor([[0.0, 0.0, 0.7]]), atol=1e-6
    )
