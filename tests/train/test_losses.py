import numpy as np
import pytest
import torch

from optimizer.head import prepare_template
from optimizer.head.mesh import uniform_laplacian
from optimizer.train.losses import (
    laplacian_loss,
    laplacian_matrix,
    offset_loss,
    prior_loss,
    segmentation_loss,
)


def test_the_edge_laplacian_is_the_sparse_matrix_product_both_ways(standin):
    t = prepare_template(standin.arrays)
    faces, n = t.head.faces, t.head.num_vertices
    L = laplacian_matrix(faces, n)
    reference = uniform_laplacian(faces, n)  # scipy, an independent product
    x = torch.randn(n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    L64 = type(L)(L.row, L.col, L.value.double(), n)  # its float32 weights 1/degree, in float64
    assert np.allclose((L64 @ x).numpy(), reference @ x.numpy(), atol=1e-6)
    g = torch.randn(n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    x.requires_grad_()
    (grad,) = torch.autograd.grad(((L64 @ x) * g).sum(), x)
    assert np.allclose(grad.numpy(), reference.T @ g.numpy(), atol=1e-6)  # the backward is L^T g
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)
    assert torch.isclose(
        laplacian_loss(L, v),
        torch.as_tensor(np.linalg.norm(reference @ v.numpy(), axis=1).mean(), dtype=torch.float32),
        rtol=1e-5,
    )


def test_the_losses_are_means_as_pytorch3d_reduces_them():
    g = torch.Generator().manual_seed(2)
    offsets = torch.randn(50, 3, generator=g) * 0.01
    # eq. 8: the mean over vertices of each offset's L1 norm (metres), not a sum over vertices
    assert torch.isclose(
        offset_loss(offsets), torch.as_tensor(np.abs(offsets.numpy()).sum(1).mean()), rtol=1e-6
    )
    assert torch.isclose(
        offset_loss(torch.cat([offsets, offsets])), offset_loss(offsets)
    )  # independent of V
    # a uniform 1 cm offset along one axis: 0.01 whatever the vertex count
    assert torch.isclose(
        offset_loss(torch.tensor([[0.01, 0.0, 0.0]]).expand(1000, 3)), torch.tensor(0.01)
    )
    # eq. 6: the mean over views and pixels; a fully wrong quarter of the mask is 0.25
    ref = torch.zeros(2, 8, 8)
    ref[:, :4, :4] = 1
    assert torch.isclose(segmentation_loss(ref, torch.zeros(2, 1, 8, 8)), torch.tensor(0.25))
    # eq. 10: the weighted mean per-vertex Euclidean norm of L V - L T
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    L = laplacian_matrix(faces, 4)
    v, t = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    w = torch.tensor([1.0, 0.1, 0.5, 0.5])
    dense = torch.eye(4) - (torch.ones(4, 4) - torch.eye(4)) / 3  # the tetrahedron's I - D^-1 A
    expected = (w * (dense @ v - dense @ t).norm(dim=1)).mean()
    assert torch.isclose(prior_loss(L, v, L @ t, w), expected, rtol=1e-5)
    assert torch.isclose(prior_loss(L, v, L @ t, w, form="norm"), expected, rtol=1e-5)


def test_the_squared_prior_is_the_weighted_mean_squared_norm():
    """``loss.prior_form = "squared"``: ``(1/V) sum_i w_i |(L V - L T)_i|^2`` (square metres), the
    other reading of "a weighted L2 difference"; at a difference of 0.1 mm per vertex it is
    1e-4 times the norm's value, which is why the paper's lambda_3 = 5000 cannot be its weight
    (docs/method.md, Loss reductions)."""
    g = torch.Generator().manual_seed(3)
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    L = laplacian_matrix(faces, 4)
    v, t = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    w = torch.tensor([1.0, 0.1, 0.5, 0.5])
    dense = torch.eye(4) - (torch.ones(4, 4) - torch.eye(4)) / 3
    d = (dense @ v - dense @ t).double().numpy()
    expected = float((w.double().numpy() * (d**2).sum(1)).mean())
    assert np.isclose(float(prior_loss(L, v, L @ t, w, form="squared")), expected, rtol=1e-5)
    # a uniform 0.1 mm difference at every vertex: the norm 1e-4 m, the squared form 1e-8 m^2
    base = L @ t
    shifted = base - torch.tensor([1e-4, 0.0, 0.0])  # L V - L T = (1e-4, 0, 0) at every vertex
    ones = torch.ones(4)
    assert torch.isclose(prior_loss(L, t, shifted, ones), torch.tensor(1e-4), rtol=1e-4)
    assert torch.isclose(
        prior_loss(L, t, shifted, ones, form="squared"), torch.tensor(1e-8), rtol=1e-3
    )


def test_the_anchor_is_opt_in_and_costs_the_eyes_centre_shift(tmp_path, tiny_guidance):
    """``loss.anchor`` (beyond the paper): 0 in the paper's presets, and when set the squared
    distance (m^2) of the eyeballs' centre at rest from the template's, in the geometry loss."""
    import torch

    from optimizer.train.config import build_config
    from optimizer.train.loop import Trainer
    from tests.train.helpers import smoke_config

    for preset in ("paper", "fast", "quality", "toy", "smoke"):
        assert build_config("x", preset).loss.anchor == 0.0
    with pytest.raises(ValueError, match="loss.anchor must be 0 or a positive weight"):
        build_config("x", "smoke", overrides={"loss.anchor": -1.0})
    plain = Trainer(smoke_config(tmp_path), tmp_path / "a", guidance=tiny_guidance)
    assert "anchor" not in plain.recipe.geometry_losses(0, 1)
    trainer = Trainer(
        smoke_config(tmp_path, **{"loss.anchor": 1e5}), tmp_path / "b", guidance=tiny_guidance
    )
    eyes = trainer.recipe.template.head.regions["eyeballs"]
    index, centre = trainer.recipe.objective.anchor
    assert eyes.sum() == len(index) > 0
    with torch.no_grad():
        rest = trainer.recipe.avatar.vertices()[0]
    start = float((rest[index].mean(0) - centre).square().sum())
    losses = trainer.recipe.geometry_losses(0, 1)
    assert float(losses["anchor"]) == pytest.approx(start, rel=1e-5, abs=1e-12)
    # eyes 1 cm above where the anchor holds them: L_anchor is (1 cm)^2, and 1e5 x that is 10
    trainer.recipe.objective.anchor = (index, rest[index].mean(0) - torch.tensor([0.0, 0.01, 0.0]))
    assert 1e5 * float(trainer.recipe.geometry_losses(0, 1)["anchor"]) == pytest.approx(
        10.0, rel=1e-4
    )
