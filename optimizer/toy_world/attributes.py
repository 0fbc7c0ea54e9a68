"""The world's attributes, their draws, the held-out combinations and the captions.

An image of the world is one :class:`Attributes` (what a caption may name) and one
:class:`Scene` (what it does not: identity, expression, pose, view, light, background). Both
are drawn from ``numpy.random.default_rng([seed, index])``, so image ``index`` of a seed is
the same whatever else is drawn, in whatever order or batch.

- **skin**: one of :data:`SKIN_COLOURS` (a procedural texture around the named RGB);
- **headwear**: ``"none"``, ``"hat"`` (a black hat that is real geometry, as thick as the
  enlarged template's crown margin, ``hat.py``) or ``"tall hat"`` (the same black shell, its
  crown twice the margin tall: a headwear the enlarged template cannot hold, so the geometry
  must grow to wear it);
- **hair**: one of :data:`HAIR_COLOURS` or ``"bald"`` (texture only: the scalp's colour);
- **textureless**: a grey Lambert render (the shading cue's look); its caption names the
  geometry only (the hat), never a colour.

:data:`HELD_OUT` combinations are never drawn by :func:`draw_attributes`: compositional
prompts are evaluated on them as combinations the prior never saw (each value on its own is
seen often).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "SKIN_COLOURS",
    "HAIR_COLOURS",
    "HEADWEAR",
    "HAIR",
    "HELD_OUT",
    "Attributes",
    "is_held_out",
    "draw_attributes",
    "caption",
    "canonical_caption",
    "all_combinations",
    "geometry_caption",
    "caption_words",
    "WORLD_WORDS",
]

#: named skin colours and the RGB (linear, in [0, 1]) their texture is built around
SKIN_COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.15, 0.70, 0.20),
    "blue": (0.12, 0.28, 0.88),
    "yellow": (0.92, 0.85, 0.12),
    "purple": (0.55, 0.18, 0.72),
    "orange": (0.95, 0.50, 0.08),
}
#: hair colours (the scalp's texture); far from every skin colour and from the black hat
HAIR_COLOURS: dict[str, tuple[float, float, float]] = {
    "white": (0.92, 0.92, 0.90),
    "brown": (0.38, 0.22, 0.10),
}
HEADWEAR = ("none", "hat", "tall hat")
HAIR = ("bald", *HAIR_COLOURS)

#: (skin, headwear, hair) patterns never drawn for training; ``None`` matches any value
HELD_OUT: tuple[tuple[str | None, str | None, str | None], ...] = (
    ("purple", "hat", None),
    ("yellow", None, "white"),
    ("green", "none", "brown"),
)


@dataclasses.dataclass(frozen=True)
class Attributes:
    """What a caption names. ``textureless``: a grey render, ``skin`` and ``hair`` unused."""

    skin: str
    headwear: str
    hair: str
    textureless: bool = False


def is_held_out(skin: str, headwear: str, hair: str) -> bool:
    """True when ``(skin, headwear, hair)`` matches a :data:`HELD_OUT` pattern."""
    return any(
        all(p is None or p == v for p, v in zip(pattern, (skin, headwear, hair)))
        for pattern in HELD_OUT
    )


def draw_attributes(
    rng: np.random.Generator,
    textureless_share: float = 0.2,
    hat_share: float = 0.5,
    tall_hat_share: float = 0.5,
) -> Attributes:
    """One training draw: uniform skin and hair, headwear with ``hat_share`` (of which a tall
    hat with ``tall_hat_share``), grey with ``textureless_share``; a held-out combination
    has its skin and hair drawn again, the headwear kept: each headwear keeps its share, and
    within it every allowed skin and hair is equally likely (so a combination's chance differs
    by headwear: fewer combinations are held out without a hat)."""
    textureless = bool(rng.random() < textureless_share)
    headwear = "hat" if rng.random() < hat_share else "none"
    if headwear == "hat" and rng.random() < tall_hat_share:
        headwear = "tall hat"
    while True:
        skin = str(rng.choice(list(SKIN_COLOURS)))
        hair = str(rng.choice(HAIR))
        # a grey render shows neither skin nor hair: no combination of it is held out
        if textureless or not is_held_out(skin, headwear, hair):
            return Attributes(skin, headwear, hair, textureless)


# Captions: a template with a subject and the attribute phrases. Paraphrase comes from the
# template, the hat's wording and the order of the phrases; every one names exactly the drawn
# attributes (``caption_words`` reads them back).
_TEMPLATES = (
    "a photo of the face of a {subject}{extra}",
    "a {subject}{extra}",
    "a portrait of a {subject}{extra}",
    "a render of the head of a {subject}{extra}",
    "the face of a {subject}{extra}",
)
_GEOMETRY_TEMPLATES = (
    "a textureless render of a head{extra}",
    "a grey shaded model of a head{extra}",
    "a plain grey head{extra}",
)
#: the phrases of each headwear ("none" has none); the first is the canonical one
_HAT_PHRASES = ("wearing a hat", "wearing a black hat", "with a hat")
_TALL_HAT_PHRASES = ("wearing a tall hat", "wearing a tall black hat", "with a tall hat")
_HEADWEAR_PHRASES = {"none": ("",), "hat": _HAT_PHRASES, "tall hat": _TALL_HAT_PHRASES}


def _headwear_phrase(headwear: str, rng: np.random.Generator | None) -> str:
    """One phrase naming ``headwear`` (drawn from ``rng``; the canonical first one without)."""
    phrases = _HEADWEAR_PHRASES[headwear]
    return (
        phrases[int(rng.integers(len(phrases)))]
        if rng is not None and headwear != "none"
        else phrases[0]
    )


def caption(attributes: Attributes, rng: np.random.Generator) -> str:
    """A caption naming exactly ``attributes`` (a geometry-only one when textureless)."""
    if attributes.textureless:
        return geometry_caption(attributes.headwear, rng)
    template = _TEMPLATES[int(rng.integers(len(_TEMPLATES)))]
    hat_phrase = _headwear_phrase(attributes.headwear, rng)
    hair_phrase = f"with {attributes.hair} hair" if attributes.hair != "bald" else ""
    hat_first = bool(hat_phrase and hair_phrase and rng.random() < 0.5)
    return _compose(template, attributes, hat_phrase, hair_phrase, hat_first)


def canonical_caption(attributes: Attributes) -> str:
    """The one caption of ``attributes`` that classification and the demo use: the first
    template and hat phrase, hair before hat ("a photo of the face of a blue person wearing
    a hat")."""
    hat_phrase = _headwear_phrase(attributes.headwear, None)
    if attributes.textureless:
        return _GEOMETRY_TEMPLATES[0].format(extra=f" {hat_phrase}" if hat_phrase else "")
    hair_phrase = f"with {attributes.hair} hair" if attributes.hair != "bald" else ""
    return _compose(_TEMPLATES[0], attributes, hat_phrase, hair_phrase, False)


def _compose(
    template: str, attributes: Attributes, hat_phrase: str, hair_phrase: str, hat_first: bool
) -> str:
    subject = f"{attributes.skin} person"
    if attributes.hair == "bald":
        subject = f"bald {subject}"
    phrases = [
        p for p in ((hat_phrase, hair_phrase) if hat_first else (hair_phrase, hat_phrase)) if p
    ]
    extra = "".join(f" {p}" if i == 0 else f" and {p}" for i, p in enumerate(phrases))
    return _articles(template.format(subject=subject, extra=extra))


def all_combinations(textureless: bool = False) -> list[Attributes]:
    """Every colour combination (skin x headwear x hair), or with ``textureless`` the
    geometry ones (one per headwear)."""
    if textureless:
        return [Attributes("grey", h, "bald", True) for h in HEADWEAR]
    return [Attributes(s, h, hair) for s in SKIN_COLOURS for h in HEADWEAR for hair in HAIR]


def _articles(text: str) -> str:
    """'a' before a vowel becomes 'an' ("an orange person")."""
    words = text.split(" ")
    return " ".join(
        "an" if w == "a" and i + 1 < len(words) and words[i + 1][:1] in "aeiou" else w
        for i, w in enumerate(words)
    )


def geometry_caption(headwear: str, rng: np.random.Generator) -> str:
    """A caption of a textureless render: its headwear, no colour."""
    template = _GEOMETRY_TEMPLATES[int(rng.integers(len(_GEOMETRY_TEMPLATES)))]
    phrase = _headwear_phrase(headwear, rng)
    return template.format(extra=f" {phrase}" if phrase else "")


def caption_words(text: str) -> dict[str, str | bool | None]:
    """The attributes a caption names: skin (or None), hair (``"bald"``, a colour or None),
    headwear (one of :data:`HEADWEAR`), textureless (bool). The inverse of :func:`caption`
    on its own captions."""
    words = text.replace(",", " ").split()
    skins = [w for w in words if w in SKIN_COLOURS]
    hair = "bald" if "bald" in words else None
    for i, w in enumerate(words[:-1]):
        if w in HAIR_COLOURS and words[i + 1] == "hair":
            hair = w
    textureless = any(w in ("textureless", "grey") for w in words)
    return {
        "skin": skins[0] if len(skins) == 1 else (None if not skins else "several"),
        "hair": hair,
        "headwear": (
            "tall hat"
            if "hat" in words and "tall" in words
            else ("hat" if "hat" in words else "none")
        ),
        "textureless": textureless,
    }


#: every word the captions use (the tokenizer makes each one token)
WORLD_WORDS: tuple[str, ...] = tuple(
    sorted(
        {
            w
            for t in (*_TEMPLATES, *_GEOMETRY_TEMPLATES, *_HAT_PHRASES, *_TALL_HAT_PHRASES)
            for w in t.replace("{subject}", " ").replace("{extra}", " ").split()
        }
        | set(SKIN_COLOURS)
        | set(HAIR_COLOURS)
        | {"person", "bald", "with", "hair", "and", "an"}
    )
)
