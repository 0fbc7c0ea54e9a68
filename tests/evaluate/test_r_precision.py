import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from optimizer.evaluate.candidates import (
    GALLERY_DRAW,
    GALLERY_SEED,
    PAPER_EVALUATION_PROMPTS,
    PAPER_HEAD_PROMPTS,
    PREFIX,
    candidate_prompts,
    gallery_library,
    gallery_prompts,
    prefixed,
)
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
    weights = torch.tensor(
        [
            [0.9, 0.3, 0.2, 0.1],  # target 0 first   -> rank 0
            [0.9, 0.3, 0.2, 0.1],  # target 1 second  -> rank 1
            [0.1, 0.2, 0.3, 0.9],  # target 2 second  -> rank 1
            [0.4, 0.3, 0.2, 0.1],
        ]
    )  # target 3 last    -> rank 3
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


PACKAGE = Path(__file__).resolve().parents[2] / "optimizer" / "evaluate"
SHARED_GALLERY = (
    Path(__file__).resolve().parents[3]
    / "shared"
    / "data"
    / "dreamfusion-prompts"
    / "prompt_library.json"
)


def test_the_papers_seven_prompts_have_327_candidates():
    """267 drawn gallery prompts + the 50 listed head prompts + 10 more gallery prompts in the
    slots of the paper's 10 unlisted head prompts = the paper's 267 + 60 = 327."""
    assert len(PAPER_HEAD_PROMPTS) == 50 and set(PAPER_EVALUATION_PROMPTS) <= set(
        PAPER_HEAD_PROMPTS
    )
    candidates = candidate_prompts(PAPER_EVALUATION_PROMPTS)
    assert len(candidates) == 327 and len({c.lower() for c in candidates}) == 327
    assert candidates[:50] == list(PAPER_HEAD_PROMPTS)
    library = {
        p.strip()
        for p in json.loads((PACKAGE / "data" / "dreamfusion_prompts.json").read_text())[
            "dreamfusion"
        ]
    }
    assert (
        set(candidates[50:]) <= library and len(library) == 415
    )  # every distractor from the shipped file
    assert candidates[50 : 50 + GALLERY_DRAW] == gallery_prompts(
        GALLERY_DRAW
    )  # the 267, then the 10 fill-ins
    assert candidates[50:] == gallery_prompts(277)
    texts = prefixed(candidates)
    assert all(t.startswith(PREFIX) and t[len(PREFIX) :] == c for t, c in zip(texts, candidates))


def test_the_gallery_draw_is_the_stated_seeded_one():
    # the statement in prompts.py, redone here: the prompts stripped of surrounding spaces, unique,
    # sorted, then numpy's default_rng(0) permutation
    raw = json.loads((PACKAGE / "data" / "dreamfusion_prompts.json").read_text())["dreamfusion"]
    ordered = sorted({p.strip() for p in raw})
    expected = [ordered[i] for i in np.random.default_rng(0).permutation(len(ordered))][:267]
    assert GALLERY_SEED == 0 and gallery_prompts() == expected == gallery_prompts(267)
    assert len(set(expected)) == 267
    # pinned, so that a change of numpy's stream (or of the file) shows
    assert expected[:3] == [
        "a DSLR photo of a koala wearing a party hat and blowing out birthday candles on a cake",
        "a yellow schoolbus",
        "an iridescent metal scorpion",
    ]
    if SHARED_GALLERY.is_file():  # the shipped copy is the project's reference file, unchanged
        assert (
            PACKAGE / "data" / "dreamfusion_prompts.json"
        ).read_bytes() == SHARED_GALLERY.read_bytes()
        assert gallery_library() == tuple(json.loads(SHARED_GALLERY.read_text())["dreamfusion"])


def test_candidates_keep_327_until_the_head_part_passes_60():
    ten = [f"a knight number {i}" for i in range(10)]
    candidates = candidate_prompts(ten)
    assert (
        len(candidates) == 327
        and candidates[50:60] == ten
        and candidates[60:] == gallery_prompts(267)
    )
    assert len(candidate_prompts(ten + ["a pirate", "a chef"])) == 267 + 62
    # duplicates (any case) once; a bundle prompt that is a gallery prompt moves to the head part
    gallery_one = gallery_prompts(1)[0]
    candidates = candidate_prompts(["A Zombie", gallery_one.upper(), "a zebra made of glass"])
    assert len(candidates) == 327 and len({c.lower() for c in candidates}) == 327
    assert (
        candidates[50:52] == [gallery_one.upper(), "a zebra made of glass"]
        and gallery_one not in candidates
    )
    assert candidates[52:] == gallery_prompts(276)[1:]


def test_the_gallery_and_its_licence_ship_in_the_package():
    data = PACKAGE / "data"
    licence = (data / "DREAMFUSION_PROMPTS_LICENSE.md").read_text()
    assert "Apache License" in licence and "Version 2.0" in licence and "threestudio" in licence
    config = tomllib.loads((PACKAGE.parents[1] / "pyproject.toml").read_text())
    shipped = config["tool"]["setuptools"]["package-data"]["optimizer.evaluate"]
    assert {"data/dreamfusion_prompts.json", "data/DREAMFUSION_PROMPTS_LICENSE.md"} <= set(shipped)
    assert all((PACKAGE / name).is_file() for name in shipped)
