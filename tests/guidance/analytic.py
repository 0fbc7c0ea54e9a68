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


def gaussian_noise_prediction(
    alphas_cumprod_t: Tensor, x_t: Tensor, mean: Tensor, std: Tensor | float
) -> Tensor:
    """The optimal noise estimate ``E[eps | x_t]`` when the data are ``N(mean, std^2 I)``:
    ``sqrt(1 - a) (x_t - sqrt(a) mean) / (a std^2 + 1 - a)`` (``std = 0``: the point mass's
    ``(x_t - sqrt(a) mean) / sqrt(1 - a)``). ``alphas_cumprod_t`` broadcasts against ``x_t``."""
    a = alphas_cumprod_t
    return (1 - a).sqrt() * (x_t - a.sqrt() * mean) / (a * std**2 + 1 - a)


class GaussianDenoiser:
    """The optimal denoiser of an isotropic Gaussian per text embedding.

    ``targets``: ``(embedding (1, L, D), mean (1, 4, h, w), std)``. With every prompt's
    distribution centred on the same latent ``z*`` and the prompt sharpening it (the
    conditional a point mass, the unconditional and negative broader), the classifier
    directions ``eps_c - eps_u`` and ``eps_u - eps_neg`` are not constant: each of SDS, CSD and
    NFSD has ``z*`` as its fixed point in expectation. Counts calls and rows (one batched UNet
    call per iteration)."""

    def __init__(self, alphas_cumprod: Tensor, targets: list[tuple[Tensor, Tensor, float]]) -> None:
        self.alphas_cumprod = alphas_cumprod
        self.targets = targets
        self.calls = 0
        self.rows = 0

    def __call__(self, x_t: Tensor, t: Tensor, embeddings: Tensor) -> Tensor:
        self.calls += 1
        self.rows += x_t.shape[0]
        a = self.alphas_cumprod.to(x_t.device)[t].to(x_t.dtype)[:, None, None, None]
        out = torch.empty_like(x_t)
        for i, e in enumerate(embeddings):
            matches = [(mean, std) for emb, mean, std in self.targets if torch.equal(e, emb[0])]
            if len(matches) != 1:
                raise ValueError("embedding matches no target")
            mean, std = matches[0]
            out[i] = gaussian_noise_prediction(a[i], x_t[i], mean[0], std)
        return out
