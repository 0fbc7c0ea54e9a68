import torch

from optimizer.head import prepare_template
from optimizer.render import RenderConfig, Renderer
from optimizer.render.rasterize import CandidateBudget


def test_compiled_fixed_budget_renders_match_eager(standin):
    t = prepare_template(standin.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)[None]
    f = torch.as_tensor(t.head.faces)
    eager, compiled = Renderer(RenderConfig()), Renderer(RenderConfig(compile=True))
    budgets = {name: (CandidateBudget(), CandidateBudget()) for name in ("rasterize", "silhouette")}
    for azimuth in (-20.0, 0.0, 15.0):  # new cameras are new inputs, not new graphs
        cam = eager.camera(azimuth)
        a = eager.rasterize(v, f, cam, 96, budget=budgets["rasterize"][0])
        b = compiled.rasterize(v, f, cam, 96, budget=budgets["rasterize"][1])
        assert torch.equal(a.face_id, b.face_id)
        assert torch.allclose(a.barycentric, b.barycentric, atol=1e-6) and torch.allclose(
            a.depth, b.depth, atol=1e-6
        )
        va, vb = v.clone().requires_grad_(), v.clone().requires_grad_()
        sa = eager.silhouette(va, f, cam, 32, budget=budgets["silhouette"][0])
        sb = compiled.silhouette(vb, f, cam, 32, budget=budgets["silhouette"][1])
        assert torch.allclose(sa, sb, atol=1e-5)
        (ga,) = torch.autograd.grad(sa.sum(), va)
        (gb,) = torch.autograd.grad(sb.sum(), vb)
        assert torch.allclose(ga, gb, rtol=1e-4, atol=1e-4 * ga.abs().max())
    assert set(compiled._compiled) == {"rasterize", "silhouette"}
    # the compiled calls still record what they needed, for the loop's overflow check
    for e, c in budgets.values():
        assert int(e.needed) == int(c.needed) and e.pairs == c.pairs
