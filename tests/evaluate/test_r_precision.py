import pytest
import torch

from optimizer.evaluate.prompts import (GENERIC_PROMPTS, PAPER_EVALUATION_PROMPTS, PAPER_HEAD_PROMPTS,
                                        candidate_prompts)
from optimizer.evaluate.r_precision import r_precision, target_ranks


def _orthonormal(n, d, seed=0):
    q, _ = torch.linalg.qr(torch.randn(d, n, generator=torch.Generator().manual_seed(seed)))
    return q.T  # (n, d) orthonormal rows


def test_every_image_near_its_own_prompt_scores_one_and_near_another_scores_zero():
    texts = _orthonormal(6, 16)
    targets = torch.tensor([0, 1, 2, 3, 4, 5, 0, 3])
    noise = 0.1 * torch.randn(len(targets), 16, generator=torch.Generator().manual_seed(1))
    assert r_precision(texts[targets] + noise, texts, targets) == 1.0
    assert r_precision(texts[(targets + 1) % 6] + noise, texts, targets) == 0.0


def test_known_mixture_and_ranks():
    texts = _orthonormal(4, 8)
    # image i is a blend: weights on the candidates decide the order, so ranks are known
    weights = torch.tensor([[0.9, 0.3, 0.2, 0.1],    # target 0 first   -> rank 0
                            [0.9, 0.3, 0.2, 0.1],    # target 1 second  -> rank 1
                            [0.1, 0.2, 0.3, 0.9],    # target 2 second  -> rank 1
                            [0.4, 0.3, 0.2, 0.1]])   # target 3 last    -> rank 3
    images = weights @ texts
    targets = torch.tensor([0, 1, 2, 3])
    assert target_ranks(images, texts, targets).tolist() == [0, 1, 1, 3]
    assert r_precision(images, texts, targets) == 0.25
    # cosine similarity: the scale of either embedding does not matter
    assert r_precision(10 * images, 0.1 * texts, targets) == 0.25


def test_a_tie_is_not_a_hit():
    texts = torch.eye(3)
    images = torch.tensor([[1.0, 1.0, 0.0]])
    assert r_precision(images, texts, torch.tensor([0])) == 0.0
    with pytest.raises(ValueError, match="no images"):
        r_precision(images[:0], texts, torch.tensor([], dtype=torch.long))


def test_candidate_prompts_hold_the_papers_lists_and_ours_once():
    assert len(PAPER_HEAD_PROMPTS) == 50 and set(PAPER_EVALUATION_PROMPTS) <= set(PAPER_HEAD_PROMPTS)
    candidates = candidate_prompts(["A Zombie", "a zebra made of glass"])
    assert len(candidates) == len(PAPER_HEAD_PROMPTS) + len(GENERIC_PROMPTS) + 1
    assert candidates[-1] == "a zebra made of glass" and len({c.lower() for c in candidates}) == len(candidates)
    heads = ("face", "man ", "woman", "head", "person")
    assert not [p for p in GENERIC_PROMPTS if any(h in p.lower() for h in heads)]
