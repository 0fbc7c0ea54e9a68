"""Candidate prompts for CLIP R-Precision, as the paper's supplement builds them.

``PAPER_HEAD_PROMPTS``: the head prompts listed in the supplement, verbatim (the text says 60;
the list holds 50, including its typo "a man wearing a wearing a top hat").
``PAPER_EVALUATION_PROMPTS``: the 7 prompts the paper's Table 1 averages over (all in the list).
``gallery_prompts()``: the DreamFusion gallery (``data/dreamfusion_prompts.json``, 415 prompts,
threestudio's copy, Apache 2.0: ``data/DREAMFUSION_PROMPTS_LICENSE.md``), in a fixed random
order: the prompts (stripped of surrounding spaces) that do not repeat a head prompt, sorted,
then permuted by ``numpy.random.default_rng(GALLERY_SEED = 0).permutation``. The paper's "267
randomly scraped prompts" are the first 267 of that order (the paper does not say which 267 it
drew); a permutation, unlike ``choice``, keeps every longer draw an extension of the shorter.

**How many candidates.** The paper has 267 gallery prompts plus 60 head prompts = 327. Of the
60 the supplement lists 50 ("many of which were used to generate results"); the other 10 are
unknown. ``candidate_prompts`` keeps the paper's total, so that chance level stays 1 / 327:

- the head part: the 50 listed prompts, then the evaluated bundles' own prompts and any extra
  prompts (``--prompts``) that are not among them;
- the gallery part: the first 267 gallery prompts, and further ones from the same order while
  the head part holds fewer than 60 (each filling a slot of the paper's unlisted head prompts),
  skipping any that repeat a head-part prompt.

For the paper's 7 evaluation prompts (all listed): 50 + 267 + 10 = 327. With 10 bundle prompts
outside the list it is exactly the paper's 267 + 60 = 327; with more, 267 + the head part.
Duplicates are dropped case-insensitively. The fill-ins are easy negatives where the paper's
10 were (probably) head prompts, so with the listed prompts only the task is a little easier
than the paper's. Every candidate gets the training prefix ``PREFIX`` ("a photo of the face of ").
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

import numpy as np

__all__ = [
    "PAPER_HEAD_PROMPTS",
    "PAPER_EVALUATION_PROMPTS",
    "PREFIX",
    "GALLERY_FILE",
    "GALLERY_SEED",
    "GALLERY_DRAW",
    "PAPER_HEAD_COUNT",
    "gallery_library",
    "gallery_prompts",
    "candidate_prompts",
    "prefixed",
]

PREFIX = "a photo of the face of "
#: the shipped gallery, inside this package
GALLERY_FILE = "data/dreamfusion_prompts.json"
#: the seed of the gallery's order
GALLERY_SEED = 0
#: gallery prompts the paper drew
GALLERY_DRAW = 267
#: head prompts the paper's text counts (its list holds 50)
PAPER_HEAD_COUNT = 60

PAPER_EVALUATION_PROMPTS = (
    "an alien",
    "Elon Musk",
    "a zombie",
    "a sumo wrestler",
    "a construction worker",
    "a graduate student",
    "a man with a large afro",
)

PAPER_HEAD_PROMPTS = (
    "a man with a large afro",
    "a man wearing a wearing a top hat",
    "a man wearing a hat",
    "a wizard wearing a hat",
    "a man with large spiky hair",
    "a zombie",
    "an alien",
    "Batman",
    "Keanu Reeves",
    "Rihanna",
    "Shaq",
    "Jackie Chan",
    "a senior citizen",
    "a doctor",
    "a graduate student",
    "a sumo wrestler",
    "a construction worker",
    "Leonardo DiCaprio",
    "Cristiano Ronaldo",
    "Ryan Gosling",
    "Margot Robbie",
    "Elon Musk",
    "Dwayne Johnson",
    "Shrek",
    "a lawyer",
    "a teenager",
    "a gardener",
    "a pilot",
    "a firefighter",
    "a soldier",
    "a scientist",
    "a police officer",
    "a Jedi",
    "Godzilla",
    "James Bond",
    "Bill Gates",
    "Lionel Messi",
    "LeBron James",
    "Roger Federer",
    "an astronaut",
    "a man with a large chin",
    "a man wearing a baseball hat",
    "a female scientist",
    "Santa Claus",
    "Hulk",
    "an anime character",
    "Cloud Strife",
    "a man with a swollen face",
    "Jeff Bezos",
    "Mark Zuckerberg",
)


def _key(prompt: str) -> str:
    return prompt.strip().lower()


@lru_cache(maxsize=1)
def gallery_library() -> tuple[str, ...]:
    """The shipped DreamFusion gallery (key ``"dreamfusion"``), as in the file."""
    path = resources.files(__package__).joinpath(GALLERY_FILE)
    try:
        prompts = json.loads(path.read_text(encoding="utf-8"))["dreamfusion"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not the DreamFusion prompt library ({exc!r})") from None
    if not prompts or not all(isinstance(p, str) and p.strip() for p in prompts):
        raise ValueError(f"{path}: 'dreamfusion' must be a list of non-empty strings")
    return tuple(prompts)


@lru_cache(maxsize=1)
def _gallery_order() -> tuple[str, ...]:
    heads = {_key(p) for p in PAPER_HEAD_PROMPTS}
    unique: dict[str, str] = {}
    for p in gallery_library():
        if _key(p) not in heads:
            unique.setdefault(_key(p), p.strip())
    ordered = sorted(unique.values())  # the file's order does not matter, only its content
    permutation = np.random.default_rng(GALLERY_SEED).permutation(len(ordered))
    return tuple(ordered[i] for i in permutation)


def gallery_prompts(count: int | None = GALLERY_DRAW) -> list[str]:
    """The first ``count`` gallery prompts of the seeded order (module docstring); all if None."""
    order = _gallery_order()
    if count is not None and not 0 <= count <= len(order):
        raise ValueError(
            f"{GALLERY_FILE}: asked for {count} gallery prompts, it holds {len(order)}"
        )
    return list(order if count is None else order[:count])


def candidate_prompts(extra: tuple[str, ...] | list[str] = ()) -> list[str]:
    """The head part (listed head prompts, then ``extra``: the bundles' own prompts and any
    others), then the gallery part, without duplicates (case-insensitive), unprefixed; 327
    in all while the head part holds at most 60 (module docstring)."""
    seen: set[str] = set()
    out: list[str] = []

    def add(prompt: str) -> bool:
        key = _key(prompt)
        if not key or key in seen:
            return False
        seen.add(key)
        out.append(prompt.strip())
        return True

    for p in (*PAPER_HEAD_PROMPTS, *extra):
        add(p)
    wanted = GALLERY_DRAW + max(0, PAPER_HEAD_COUNT - len(out))
    drawn = 0
    for p in _gallery_order():
        if drawn == wanted:
            break
        drawn += add(p)
    return out


def prefixed(candidates: list[str]) -> list[str]:
    """The texts CLIP sees: ``PREFIX`` + each candidate."""
    return [PREFIX + c for c in candidates]
