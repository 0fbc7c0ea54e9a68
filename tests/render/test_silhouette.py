import math

import numpy as np
import torch
import trimesh

from optimizer.head import prepare_template
from optimizer.render import Camera, blur_radius_for, rasterize, soft_silhouette
from optimizer.render.rasterize import CandidateBudget


def test_single_triangle_matches_the_formula():
    # a triangle in the z = 0 plane seen frontally by an orthographic-like narrow camera
    cam = Camera.orbit(0.0, 0.0, 1.0, fov=90.0, dtype=torch.float64)  # NDC = (x, y) / 1 at z=0
    v = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.5, 0.0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2]])
    size, sigma = 64, 1e-3
    alpha = soft_silhouette(v[None], f, cam, size, sigma=sigma)[0]
    x, y = Camera.pixel_centres_ndc(size, size, dtype=torch.float64)
    # independent: signed squared distance from each pixel centre to the triangle, per pixel
    tri = v[:, :2].numpy()
    expected = np.zeros((size, size))
    radius = blur_radius_for(sigma)

    def segment_distance2(p, a, b):
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
        return float(np.sum((p - (a + t * (b - a))) ** 2))

    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    for i in range(size):
        for j in range(size):
            p = np.array([x[j].item(), y[i].item()])
            d = min(segment_distance2(p, tri[k], tri[(k + 1) % 3]) for k in range(3))
            inside = all(cross(tri[(k + 1) % 3] - tri[k], p - tri[k]) > 0 for k in range(3))
            d = -d if inside else d
            expected[i, j] = 1 / (1 + math.exp(d / sigma)) if (inside or d < radius) else 0.0
    assert np.abs(alpha.numpy() - expected).max() < 1e-9


def test_gradient_matches_finite_differences():
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float64).requires_grad_()
    f = torch.as_tensor(sphere.faces)
    cam = Camera.orbit(20.0, 10.0, 0.7, fov=30.0, dtype=torch.float64)
    weights = torch.rand(1, 24, 24, dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def loss(vertices):
        return (soft_silhouette(vertices[None], f, cam, 24, sigma=3e-3) * weights).sum()

    assert torch.autograd.gradcheck(loss, (v,), eps=1e-7, atol=1e-5, rtol=1e-3)
    loss(v).backward()
    assert v.grad.abs().sum() > 0


def test_hard_and_soft_silhouettes_agree(standin):
    """The soft silhouette holds the hard one and spills over it only in a thin band.

    Just outside a dense mesh's rim, many faces lie within the blur radius; their small
    probabilities combine (1 - prod (1 - p)) past 0.5, so the 0.5-level of the soft
    silhouette sits a fixed NDC distance outside the hard one: IoU about 0.94 at sigma 1e-4
    on the 37k-face template (the same with PyTorch3D's formula, which this reproduces, see
    the tests above), 0.98 at sigma 1e-5, at any resolution.
    """
    t = prepare_template(standin.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)[None]
    f = torch.as_tensor(t.head.faces)
    cams = Camera.orbit([-30.0, 0.0, 30.0], 0.0, 0.7, fov=30.0)
    size = 128
    hard = rasterize(v, f, cams, size).mask
    for sigma, min_iou in ((1e-4, 0.93), (1e-5, 0.98)):
        soft = soft_silhouette(v, f, cams, size, sigma=sigma, faces_per_pixel=75) > 0.5
        iou = ((hard & soft).sum((1, 2)) / (hard | soft).sum((1, 2))).min().item()
        print(
            f"IoU of hard and soft silhouettes (sigma {sigma:g}, soft > 0.5, {size} px): {iou:.4f}"
        )
        assert iou > min_iou
        assert (hard & ~soft).sum() <= 1e-3 * hard.sum()  # no holes
        # the spill stays within the blur reach of the hard silhouette
        reach_px = int(np.ceil(np.sqrt(blur_radius_for(sigma)) * size / 2))
        grown = (
            torch.nn.functional.max_pool2d(hard[:, None].float(), 2 * reach_px + 1, 1, reach_px)[
                :, 0
            ]
            > 0
        )
        assert not (soft & ~grown).any()


def test_faces_per_pixel_keeps_the_nearest():
    # 100 stacked copies of a triangle: with K = 75, 75 contribute at a pixel just outside it
    v = torch.tensor([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.0, 0.5, 0.0]], dtype=torch.float64)
    stack = torch.cat([v + torch.tensor([0.0, 0.0, 0.001 * k]) for k in range(100)])
    f = torch.arange(300).reshape(100, 3)
    cam = Camera.orbit(0.0, 0.0, 1.0, fov=90.0, dtype=torch.float64)
    a75 = soft_silhouette(stack[None], f, cam, 64, sigma=1e-2, faces_per_pixel=75)
    a10 = soft_silhouette(stack[None], f, cam, 64, sigma=1e-2, faces_per_pixel=10)
    one = soft_silhouette(v[None], f[:1], cam, 64, sigma=1e-2)
    p = one[one < 0.5].max()
    assert torch.isclose(a10[one == p].max(), 1 - (1 - p) ** 10, rtol=1e-2)
    assert a75[one == p].max() > a10[one == p].max()


def test_a_fixed_candidate_budget_gives_the_same_soft_silhouette(standin):
    t = prepare_template(standin.arrays)
    v = (
        torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)[None]
        .expand(2, -1, -1)
        .clone()
        .requires_grad_()
    )
    f = torch.as_tensor(t.head.faces)
    cams = Camera.orbit([-20.0, 10.0], 0.0, 0.7, fov=30.0)
    weights = torch.rand(2, 48, 48, generator=torch.Generator().manual_seed(0))
    exact = soft_silhouette(v, f, cams, 48, max_candidates=40_000)
    budget = CandidateBudget()
    fixed = soft_silhouette(v, f, cams, 48, max_candidates=40_000, budget=budget)
    assert torch.equal(exact, fixed)
    (g_exact,) = torch.autograd.grad((exact * weights).sum(), v)
    (g_fixed,) = torch.autograd.grad((fixed * weights).sum(), v)
    assert torch.isfinite(g_fixed).all()
    assert torch.allclose(g_exact, g_fixed, rtol=1e-5, atol=1e-6 * g_exact.abs().max())
