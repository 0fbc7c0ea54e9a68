"""A miniature world for measuring the method end to end: the stand-in head
rendered by our renderer with named attributes (skin colour, a hat that is geometry, hair
colour), captions, and small Stable Diffusion-architecture models trained on it."""

from .attributes import (
    HAIR_COLOURS,
    HELD_OUT,
    SKIN_COLOURS,
    Attributes,
    caption,
    caption_words,
    draw_attributes,
    is_held_out,
)
from .world import Sample, ToyWorld, WorldConfig, standin_arrays

__all__ = [
    "Attributes",
    "HAIR_COLOURS",
    "HELD_OUT",
    "SKIN_COLOURS",
    "Sample",
    "ToyWorld",
    "WorldConfig",
    "caption",
    "caption_words",
    "draw_attributes",
    "is_held_out",
    "standin_arrays",
]
