import numpy as np
import torch

from optimizer.head import prepare_template
from optimizer.head.mesh import uniform_laplacian
from optimizer.train.losses import laplacian_loss, laplacian_matrix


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
    grad, = torch.autograd.grad(((L64 @ x) * g).sum(), x)
    assert np.allclose(grad.numpy(), reference.T @ g.numpy(), atol=1e-6)  # the backward is L^T g
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)
    assert torch.isclose(laplacian_loss(L, v), torch.as_tensor(np.linalg.norm(reference @ v.numpy(), axis=1).mean(),
                                                               dtype=torch.float32), rtol=1e-5)
