"""A run's last step: bake the texture, assemble the metadata and write the avatar bundle
(``optimizer/bundle/writer.py``)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from diffhead_formats.protocol import NOTE

from ..bundle.avatar_state import avatar_state
from ..bundle.bake import bake_agreement, bake_texture
from ..bundle.writer import bundle_metadata, write_bundle
from .plot import loss_plot

if TYPE_CHECKING:
    from .recipe import Recipe

__all__ = ["write_final_bundle"]


def write_final_bundle(recipe: Recipe, out: Path) -> Path:
    """Write ``recipe``'s avatar as the bundle ``out`` (atomically); returns the folder.

    Args:
        recipe: the run's recipe, its avatar trained.
        out: the bundle folder.

    Returns:
        The bundle folder written.
    """
    c, avatar, decode = recipe.config.run, recipe.avatar, recipe.guidance.decode
    recipe.announce_stage(
        f"baking the texture ({c.bake_size} px from "
        f"{len(c.bake_azimuths) * len(c.bake_elevations)} views) and writing the bundle"
    )
    views = (c.bake_azimuths, c.bake_elevations)
    texture_rgb = bake_texture(avatar, recipe.renderer, decode, c.bake_size, *views)
    psnr = bake_agreement(avatar, recipe.renderer, decode, texture_rgb, *views)
    rig = avatar.export_rig()
    latent = avatar.texture.detach()[0].cpu().numpy()
    bake = {
        "size": c.bake_size,
        "psnr_vs_decoded_renders_db": round(psnr, 2),
        "azimuths": list(c.bake_azimuths),
        "elevations": list(c.bake_elevations),
    }
    state = recipe.state
    meta = bundle_metadata(
        recipe.config,
        rig,
        avatar.head.joint_names,
        state.iteration,
        bake,
        state.stability(),
        state.notes,
        recipe.landmarks,
        expression_names=recipe.template.head.expression_names,
    )
    previews = {"final": recipe.preview_grid(), "losses": loss_plot(state.history)}
    notes: list[str] = []
    folder = write_bundle(
        out, meta, rig, texture_rgb, latent, previews, avatar_state(avatar), notes
    )
    for note in notes:
        recipe.progress({"event": NOTE, "message": note})
    return folder
