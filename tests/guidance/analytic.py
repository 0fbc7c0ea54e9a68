"""An analytic noise predictor: the optimal denoiser of a point mass, per text embedding.

If the data were a single latent ``z*``, the best noise estimate from ``x_t`` is exactly
``(x_t - sqrt(a_t) z*) / sqrt(1 - a_t)``. Giving the conditional and unconditional
embeddings different targets makes the whole SDS path (timestep sampling, CFG, weighting,
surrogate loss, optimiser) converge to a known answer: with guidance scale ``s``, to
``z_u + s (z_c - z_u)``.
"""

from __future__ import annotations

import torch
from torch import Tensor


class PointMassDenoiser:
    def __init__(self, alphas_cumprod: Tensor, targets: list[tuple[Tensor, Tensor]]) -> None:
        """``targets``: ``(embedding (1, L, D), latent target (1, 4, h, w))`` pairs."""
        self.alphas_cumprod = alphas_cumprod
        self.targets = targets
        self.calls = 0

    def __call__(self, x_t: Tensor, t: Tensor, embeddings: Tensor) -> Tensor:
        self.calls += 1
        a = self.alphas_cumprod.to(x_t.device)[t].to(x_t.dtype)[:, None, None, None]
        z = torch.empty_like(x_t)
        for i, e in enumerate(embeddings):
            matches = [target for emb, target in self.targets if torch.allclose(e, emb[0])]
            if len(matches) != 1:
                raise ValueError("embedding matches no target")
            z[i] = matches[0][0]
        return (x_t - a.sqrt() * z) / (1 - a).sqrt()
