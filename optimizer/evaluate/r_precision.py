"""CLIP R-Precision (Dream Fields, Jain et al. 2022), as the paper's supplement uses it.

For each rendered image, CLIP ranks every candidate prompt by cosine similarity; the image
counts as a hit when its own prompt ranks first (R = 1). R-Precision is the share of hits.
Both embedding sets are L2-normalised here, so callers may pass raw features.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["similarities", "target_ranks", "r_precision"]


def similarities(image_embeddings: Tensor, text_embeddings: Tensor) -> Tensor:
    """Cosine similarities ``(N, D), (P, D) -> (N, P)``."""
    images = torch.nn.functional.normalize(image_embeddings.float(), dim=-1)
    texts = torch.nn.functional.normalize(text_embeddings.float(), dim=-1)
    return images @ texts.T


def target_ranks(image_embeddings: Tensor, text_embeddings: Tensor, targets: Tensor) -> Tensor:
    """``(N,)`` rank of each image's own prompt among the candidates (0 = retrieved first).

    A candidate tied with the target counts as ranked above it: ties never score a hit.
    """
    sim = similarities(image_embeddings, text_embeddings)
    own = sim.gather(1, targets.long()[:, None])
    others = torch.ones_like(sim, dtype=torch.bool).scatter_(1, targets.long()[:, None], False)
    return ((sim >= own) & others).sum(1)


def r_precision(image_embeddings: Tensor, text_embeddings: Tensor, targets: Tensor) -> float:
    """Share of images whose own prompt (index into the candidates) is retrieved first."""
    if len(image_embeddings) == 0:
        raise ValueError("R-Precision of no images is undefined")
    return float((target_ranks(image_embeddings, text_embeddings, targets) == 0).float().mean())
