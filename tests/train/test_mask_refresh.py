"""The reference masks' refresh: one known background, and fallbacks said where a user sees them.

Every mask view is rendered over ``run.mask_background``, the same at every refresh (it was a
random colour per view, drawn anew each time, so a colour near the skin's could get a view
refused). A view whose mask is refused falls back to the render's own coverage; the count goes
into the progress events and ``avatar.json``, and a refresh where more than half the views fall
back is a warning on the progress line that names the cause.
"""

from __future__ import annotations

import json

import pytest
import torch

import optimizer.train.reference_masks as reference_masks
from diffhead_formats.protocol import NOTE
from optimizer.train.loop import Trainer
from tests.train.helpers import smoke_config


class WholeFrameSegmenter:
    """A segmenter that calls every pixel head: each view's mask is implausible (it covers the
    frame), so every view must fall back."""

    needs_backgrounds = False

    def __call__(self, images, centre, boxes, backgrounds=None):
        n, _, h, w = images.shape
        return torch.ones(n, h, w, dtype=torch.bool), torch.ones(n, dtype=torch.bool)


def test_every_mask_view_and_refresh_uses_the_one_configured_background(
    tmp_path, tiny_guidance, monkeypatch
):
    seen = []
    real = reference_masks.decoded_views

    def recording(avatar, renderer, decode, to_latent, azimuths, background, *args):
        seen.append(background.clone())
        return real(avatar, renderer, decode, to_latent, azimuths, background, *args)

    monkeypatch.setattr(reference_masks, "decoded_views", recording)
    config = smoke_config(tmp_path, **{"run.mask_background": [0.1, 0.8, 0.8]})
    trainer = Trainer(config, tmp_path / "a", guidance=tiny_guidance)
    generator_state = trainer.recipe.state.generator.get_state()
    trainer.recipe.masks.refresh()
    trainer.recipe.masks.refresh()
    assert len(seen) == 2 and all(b.shape[0] == config.run.mask_views for b in seen)
    expected = torch.tensor([0.1, 0.8, 0.8])[None, :, None, None].expand_as(seen[0])
    assert all(torch.equal(b, expected) for b in seen)
    # no random draw for it: the training's random stream is not touched by a refresh
    assert torch.equal(trainer.recipe.state.generator.get_state(), generator_state)


def test_the_paper_preset_renders_its_masks_over_grey():
    from optimizer.train.config import build_config

    assert build_config("x", "paper").run.mask_background == (0.5, 0.5, 0.5)


@pytest.mark.parametrize("colour", [[0.5, 0.5], [0.5, 0.5, 1.5]])
def test_a_mask_background_that_is_not_a_colour_is_refused(colour):
    from optimizer.train.config import build_config

    with pytest.raises(ValueError, match="run.mask_background must be"):
        build_config("x", "smoke", overrides={"run.mask_background": colour})


def test_a_refresh_where_most_views_fall_back_warns_on_the_progress_line_and_in_the_bundle(
    tmp_path, tiny_guidance
):
    events = []
    trainer = Trainer(
        smoke_config(tmp_path), tmp_path / "a", guidance=tiny_guidance, progress=events.append
    )
    trainer.recipe._segmenter = WholeFrameSegmenter()
    bundle = trainer.run()
    notes = [e["message"] for e in events if e.get("event") == NOTE]
    warnings = [n for n in notes if n.startswith("warning:")]
    views = trainer.config.run.mask_views
    assert warnings and all(f"{views} of {views} reference views fell back" in w for w in warnings)
    assert all("covered most of the frame or far more than the render" in w for w in warnings)
    meta = json.loads((bundle / "avatar.json").read_text())
    assert meta["stability"]["mask_fallbacks"] == views * len(warnings)
    assert [n for n in meta["notes"] if n.startswith("warning:")] == warnings
    progress = [e for e in events if e.get("event") == "progress"]
    assert progress[-1]["mask_fallbacks"] == meta["stability"]["mask_fallbacks"]
