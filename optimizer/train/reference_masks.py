"""The reference masks L_seg compares the silhouette with: the neutral avatar decoded at every
mask azimuth (the paper's 61 views), segmented every ``schedule.mask_every`` iterations."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor

from diffhead_formats.protocol import NOTE

from ..device import upload
from .reference_views import decoded_views, segment_views

if TYPE_CHECKING:
    from .recipe import Recipe

__all__ = ["ReferenceMasks"]


class ReferenceMasks:
    """The masks of one recipe's run: refreshed into ``state.reference_masks`` (host), read
    on the device by :meth:`on_device`, with the fixed cameras of the mask views."""

    def __init__(self, recipe: Recipe) -> None:
        self.recipe = recipe
        self.cameras = recipe.renderer.camera(recipe.mask_azimuths, 0.0, device=recipe.device)
        self._on_device: tuple[Tensor, Tensor] | None = None

    def refresh(self) -> None:
        """Segment the decoded neutral renders at every mask azimuth; views without a
        plausible mask hold the avatar's own silhouette, said in a note."""
        recipe = self.recipe
        config, state = recipe.config, recipe.state
        R, N = recipe.renderer.size, len(recipe.mask_azimuths)
        segmenter = recipe.segmenter  # loaded first (a stage of its own, said before the refresh's)
        recipe.announce_stage(f"iteration {state.iteration}: segmenting the {N} mask views")
        # one known background for every view and refresh (run.mask_background)
        colour = torch.tensor(config.run.mask_background, dtype=torch.float32)
        background = upload(colour, recipe.device)[None, :, None, None].expand(N, 3, R, R)
        views = decoded_views(
            recipe.avatar,
            recipe.renderer,
            recipe.guidance.decode,
            recipe.views.to_latent,
            recipe.mask_azimuths,
            background.contiguous(),
            config.run.decode_batch,
            segmenter.needs_backgrounds,
        )
        masks, missing, implausible, rejected = segment_views(
            segmenter,
            views,
            config.segment,
            fallback=lambda: self.own_silhouettes(views.images.shape[-1]),
        )
        notes = _refresh_notes(
            config.segment.kind, state.iteration, len(masks), missing, implausible, rejected
        )
        state.mask_background_rejections += rejected
        state.mask_fallbacks += missing + implausible
        state.notes += notes
        for note in notes:  # on the progress line as they happen, and in avatar.json's notes
            recipe.progress({"event": NOTE, "message": note})
        state.reference_masks = masks.cpu()

    @torch.no_grad()
    def own_silhouettes(self, size: int) -> Tensor:
        """``(N, size, size)``: the avatar's soft silhouette at every mask view, each made by the
        loss's own call and upsampled as the loss upsamples it: against it L_seg's residual is
        zero at the refresh, so a view that falls back holds the surface where it is (the hard
        coverage did not: the soft silhouette is fatter, and with the render's coverage as the
        mask each refresh pulled the outline in again, a ratchet that shrank a toy head's crown
        below the template's)."""
        recipe = self.recipe
        rest, faces = recipe.avatar.vertices(), recipe.avatar.head.faces
        budget = recipe.state.budgets.get("silhouette")
        views = [
            recipe.renderer.silhouette(rest, faces, self.cameras[k], budget=budget)
            for k in range(len(recipe.mask_azimuths))
        ]
        up = torch.nn.functional.interpolate(
            torch.cat(views), size=(size, size), mode="bilinear", align_corners=False
        )
        return up[:, 0]

    def on_device(self) -> Tensor:
        """The reference masks on the device, copied once per refresh (not every iteration)."""
        masks = self.recipe.state.reference_masks
        if self._on_device is None or self._on_device[0] is not masks:
            self._on_device = (masks, masks.to(self.recipe.device))
        return self._on_device[1]


def _refresh_notes(
    kind: str, iteration: int, views: int, missing: int, implausible: int, rejected: int
) -> list[str]:
    """What a refresh says of the views it could not segment."""
    notes = []
    if rejected:
        notes.append(
            f"iteration {iteration}: of the {views} reference views' candidate masks, {rejected} "
            "were mostly background (segment.max_background_fraction) and not taken"
        )
    if missing or implausible:
        notes.append(
            f"iteration {iteration}: of {views} reference views, {missing} had no mask containing "
            f"the centre pixel and {implausible} an implausible one (segment.max_frame_fraction / "
            "max_coverage_ratio); they hold the avatar's own silhouette"
        )
    if 2 * (missing + implausible) > views:
        cause = (
            f"the {kind} segmenter's masks covered most of the frame or far more "
            "than the render (its decoded images differ from the decoded background where the head is "
            "not)"
            if implausible >= missing
            else f"the {kind} segmenter found no mask at the head's centre pixel"
        )
        notes.append(
            f"warning: iteration {iteration}: {missing + implausible} of {views} reference "
            "views fell back to the avatar's own silhouette, so L_seg holds the surface where it is "
            "there and cannot trim or grow it: " + cause
        )
    return notes
