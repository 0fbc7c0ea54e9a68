import numpy as np
import pytest
import torch

from optimizer.head import prepare_template
from optimizer.render import Camera, rasterize
from optimizer.render.rasterize import CandidateBudget
from tests.render.raycast import ray_cast


def _check_against_ray_casting(vertices, faces, azimuths, size=128, elevation=0.0, fov=30.0):
    v = torch.as_tensor(vertices, dtype=torch.float64)
    f = torch.as_tensor(faces)
    cams = Camera.orbit(azimuths, elevation, 0.7, fov=fov, dtype=torch.float64)
    frags = rasterize(v[None], f, cams, size)
    results = []
    for k in range(len(azimuths)):
        ref_face, ref_points = ray_cast(vertices, faces, cams[k], size)
        ours = frags.face_id[k].numpy()
        covered = (ours >= 0) | (ref_face >= 0)
        agree = (ours == ref_face)[covered].mean()
        # where both hit the same face: the interpolated point is the ray's hit point
        same = (ours == ref_face) & (ours >= 0)
        tri = vertices[faces[ours[same]]]
        point = (frags.barycentric[k].numpy()[same][..., None] * tri).sum(1)
        point_error = np.abs(point - ref_points[same]).max()
        # depth along the view axis of the hit point
        eye = np.c_[ref_points[same], np.ones(same.sum())] @ cams[k].view[0].numpy().T
        depth_error = np.abs(frags.depth[k].numpy()[same] + eye[:, 2]).max()
        results.append((agree, point_error, depth_error, covered.sum()))
    return results


def test_standin_template_against_ray_casting(standin):
    t = prepare_template(standin.arrays)
    results = _check_against_ray_casting(t.enlarged_vertices, t.head.faces, [-30.0, 20.0, 180.0])
    for agree, point_error, depth_error, n in results:
        print(
            f"stand-in template: {100 * agree:.2f} % of {n} covered pixels agree with ray casting; "
            f"hit point error {point_error:.2g} m, depth error {depth_error:.2g} m"
        )
        assert agree >= 0.99 and point_error < 1e-6 and depth_error < 1e-6


def test_real_flame_against_ray_casting(flame_partial):
    v = flame_partial["v_template"].astype(np.float64)
    f = flame_partial["faces"].astype(np.int64)
    for agree, point_error, depth_error, n in _check_against_ray_casting(
        v, f, [-30.0, 30.0, 90.0], elevation=15.0
    ):
        print(
            f"real FLAME: {100 * agree:.2f} % of {n} covered pixels agree; point error {point_error:.2g} m"
        )
        assert agree >= 0.99 and point_error < 1e-6 and depth_error < 1e-6


def test_batched_meshes_chunking_and_background():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float32)
    f = torch.as_tensor(sphere.faces)
    verts = torch.stack([v, v + torch.tensor([0.05, 0.0, 0.0])])  # two meshes, two cameras
    cams = Camera.orbit([0.0, 10.0], 0.0, 0.7)
    full = rasterize(verts, f, cams, 64)
    tiny = rasterize(verts, f, cams, 64, max_candidates=500)  # many chunks: same result
    assert torch.equal(full.face_id, tiny.face_id)
    assert torch.allclose(full.barycentric, tiny.barycentric)
    assert not torch.equal(full.face_id[0], full.face_id[1])
    bg = ~full.mask
    assert bg.any() and (full.depth[bg] == -1).all() and (full.barycentric[bg] == 0).all()
    assert torch.allclose(
        full.barycentric[full.mask].sum(-1), torch.ones(int(full.mask.sum())), atol=1e-5
    )
    # behind the camera: culled, nothing drawn
    behind = rasterize(v + torch.tensor([0.0, 0.0, 2.0]), f, Camera.orbit(0.0, 0.0, 0.7), 32)
    assert not behind.mask.any()


def test_barycentrics_are_differentiable_in_the_vertices():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float64).requires_grad_()
    frags = rasterize(
        v[None], torch.as_tensor(sphere.faces), Camera.orbit(0.0, dtype=torch.float64), 32
    )
    (frags.barycentric[..., 0] * torch.rand(1, 32, 32, dtype=torch.float64)).sum().backward()
    assert torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(standin):
    t = prepare_template(standin.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)
    f = torch.as_tensor(t.head.faces)
    cams = Camera.orbit([-20.0, 0.0, 20.0], 0.0, 0.7, fov=30.0)
    cpu = rasterize(v[None], f, cams, 256)
    gpu = rasterize(v[None].cuda(), f.cuda(), cams.to("cuda"), 256)
    assert (gpu.face_id.cpu() == cpu.face_id).float().mean() > 0.999


def _template_views(standin, azimuths):
    t = prepare_template(standin.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)
    cams = Camera.orbit(azimuths, 0.0, 0.7, fov=30.0)
    return (
        v[None].expand(len(azimuths), -1, -1).clone().requires_grad_(),
        torch.as_tensor(t.head.faces),
        cams,
    )


@pytest.mark.parametrize("max_candidates", [1 << 22, 30_000])
def test_a_fixed_candidate_budget_renders_what_exact_sizes_do(standin, max_candidates):
    v, f, cams = _template_views(standin, [-30.0, 25.0])
    exact = rasterize(v, f, cams, 128, max_candidates=max_candidates)
    budget = CandidateBudget(headroom=1.5)
    fixed = rasterize(v, f, cams, 128, max_candidates=max_candidates, budget=budget)
    # the same fragments, bit for bit; only the order of the gradient's sums differs
    assert torch.equal(exact.face_id, fixed.face_id) and torch.equal(
        exact.barycentric, fixed.barycentric
    )
    assert torch.equal(exact.depth, fixed.depth)
    (g_exact,) = torch.autograd.grad((exact.barycentric**2).sum() + exact.depth.sum(), v)
    (g_fixed,) = torch.autograd.grad((fixed.barycentric**2).sum() + fixed.depth.sum(), v)
    assert torch.allclose(g_exact, g_fixed, rtol=1e-5, atol=1e-6 * g_exact.abs().max())
    needed = int(budget.needed)
    assert (
        needed <= budget.pairs < 1.5 * needed + budget.granule
        and budget.pairs % budget.granule == 0
    )


def test_an_overflowed_budget_says_so_and_drops_only_faces(standin):
    v, f, cams = _template_views(standin, [0.0])
    exact = rasterize(v, f, cams, 128)
    budget = CandidateBudget()
    rasterize(v, f, cams, 128, budget=budget)
    budget.pairs = budget.granule  # far too small
    short = rasterize(v, f, cams, 128, budget=budget)
    assert int(budget.needed) > budget.pairs
    assert (short.mask & ~exact.mask).sum() == 0 and (exact.mask & ~short.mask).sum() > 0
    budget.grow(int(budget.needed))
    assert torch.equal(rasterize(v, f, cams, 128, budget=budget).face_id, exact.face_id)
    assert int(budget.needed) <= budget.pairs
