"""Our linear blend skinning against the independent reference ``smplx.lbs.lbs``."""

import numpy as np
import pytest
import torch

from optimizer import load_head_model
from optimizer.head.lbs import axis_angle_to_matrix
from tests.flame_files import random_flame, write_flame2020, write_flame2023, write_npz


def _smplx_vertices(model: dict, shape, expression, pose) -> torch.Tensor:
    import smplx.lbs

    V = len(model["v_template"])
    dirs = torch.as_tensor(model["shapedirs"], dtype=torch.float64)
    K = dirs.shape[2]
    num_shape = K - expression.shape[1] if "num_shape" not in model else int(model["num_shape"])
    betas = torch.zeros(shape.shape[0], K, dtype=torch.float64)
    betas[:, : shape.shape[1]] = shape
    betas[:, num_shape : num_shape + expression.shape[1]] = expression
    posedirs = torch.as_tensor(
        np.asarray(model["posedirs"]).reshape(V * 3, -1).T, dtype=torch.float64
    )
    J = model["J_regressor"]
    J = J.toarray() if hasattr(J, "toarray") else J
    parents = torch.as_tensor(model["kintree_table"][0].astype(np.int64))
    parents[0] = -1
    verts, _ = smplx.lbs.lbs(
        betas,
        pose.reshape(pose.shape[0], -1),
        torch.as_tensor(model["v_template"], dtype=torch.float64),
        dirs,
        posedirs,
        torch.as_tensor(J, dtype=torch.float64),
        parents,
        torch.as_tensor(model["weights"], dtype=torch.float64),
    )
    return verts


def _random_inputs(rng, batch, num_shape, num_expression, max_angle):
    shape = torch.as_tensor(rng.normal(size=(batch, num_shape)) * 2, dtype=torch.float64)
    expression = torch.as_tensor(rng.normal(size=(batch, num_expression)) * 2, dtype=torch.float64)
    axis = rng.normal(size=(batch, 5, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = rng.uniform(0, max_angle, size=(batch, 5, 1))
    angle[0] = 0.0  # the rest pose, where Rodrigues needs its series branch
    angle[1, 2] = 1e-5  # tiny rotations
    return shape, expression, torch.as_tensor(axis * angle, dtype=torch.float64)


@pytest.mark.parametrize("writer", [write_flame2020, write_flame2023, write_npz])
def test_matches_smplx_on_generated_flame_files(tmp_path, writer):
    model = random_flame(seed=1)
    path = writer(tmp_path / ("m.npz" if writer is write_npz else "m.pkl"), model)
    head = load_head_model(path, dtype=torch.float64)
    rng = np.random.default_rng(0)
    shape, expression, pose = _random_inputs(rng, 8, 300, 100, max_angle=np.pi)
    ours = head.vertices(shape, expression, pose)
    ref = _smplx_vertices(model, shape, expression, pose)
    error = (ours - ref).abs().max().item()
    print(f"max |ours - smplx| = {error:.3g} m ({path.name}, float64, rotations up to pi)")
    assert error < 1e-6


def test_matches_smplx_on_the_standin(standin_path):
    import pickle

    with open(standin_path, "rb") as fh:
        model = pickle.load(fh)
    head = load_head_model(standin_path, dtype=torch.float64)
    rng = np.random.default_rng(1)
    shape, expression, pose = _random_inputs(
        rng, 6, head.num_shape, head.num_expression, max_angle=2.5
    )
    error = (
        (head.vertices(shape, expression, pose) - _smplx_vertices(model, shape, expression, pose))
        .abs()
        .max()
        .item()
    )
    print(f"max |ours - smplx| = {error:.3g} m (stand-in head, float64)")
    assert error < 1e-6


def test_float32_and_double_and_leading_components(tmp_path):
    model = random_flame(seed=2)
    path = write_flame2023(tmp_path / "m.pkl", model)
    head32 = load_head_model(path)
    head64 = load_head_model(path).double()
    assert head32.v_template.dtype == torch.float32 and head64.v_template.dtype == torch.float64
    rng = np.random.default_rng(3)
    shape, expression, pose = _random_inputs(rng, 3, 10, 5, max_angle=1.0)
    v64 = head64.vertices(shape, expression, pose)
    v32 = head32.vertices(shape.float(), expression.float(), pose.float())
    assert v32.dtype == torch.float32 and v32.shape == (3, head32.num_vertices, 3)
    assert (v32.double() - v64).abs().max() < 1e-5
    # leading components only: the rest are zero
    full = torch.zeros(3, 300, dtype=torch.float64)
    full[:, :10] = shape
    assert torch.equal(head64.vertices(full, expression, pose), v64)
    # unbatched inputs broadcast; no inputs = the template
    np.testing.assert_allclose(head64.vertices()[0].numpy(), model["v_template"])
    assert head64.vertices(pose=pose[1].reshape(-1)).shape == (1, head64.num_vertices, 3)
    with pytest.raises(ValueError, match="batch size"):
        head64.vertices(shape[:2], expression, pose)
    with pytest.raises(ValueError, match="coefficients"):
        head64.vertices(expression=torch.zeros(1, 101))


def test_differentiable_in_every_input(tmp_path):
    head = load_head_model(write_npz(tmp_path / "m.npz", random_flame(seed=4)), dtype=torch.float64)
    rng = np.random.default_rng(5)
    inputs = [t.requires_grad_() for t in _random_inputs(rng, 2, 4, 3, max_angle=2.0)]
    inputs[2].data[0] = 0.0  # the gradient at the rest pose must be finite too
    offsets = torch.zeros(head.num_vertices, 3, dtype=torch.float64, requires_grad=True)

    def f(shape, expression, pose, offsets):
        return head.vertices(shape, expression, pose, rest_offsets=offsets)[:, ::37]

    assert torch.autograd.gradcheck(f, (*inputs, offsets), eps=1e-6, atol=1e-5)


def testaxis_angle_to_matrix_is_a_rotation_and_smooth_at_zero():
    rng = np.random.default_rng(6)
    r = torch.as_tensor(rng.normal(size=(100, 3)) * 2, dtype=torch.float64)
    R = axis_angle_to_matrix(r)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(100, dtype=torch.float64))
    # the axis is the fixed direction
    assert torch.allclose((R @ r[..., None])[..., 0], r, atol=1e-12)
    zero = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    axis_angle_to_matrix(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(tmp_path):
    head = load_head_model(write_npz(tmp_path / "m.npz", random_flame(seed=7)), dtype=torch.float64)
    rng = np.random.default_rng(8)
    shape, expression, pose = _random_inputs(rng, 4, 20, 10, max_angle=2.0)
    cpu = head.vertices(shape, expression, pose)
    gpu = head.to("cuda").vertices(shape.cuda(), expression.cuda(), pose.cuda())
    assert (gpu.cpu() - cpu).abs().max() < 1e-9
