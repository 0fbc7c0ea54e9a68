"""The presets and the paper's ablations by name: plain settings, torch-free, so that the command
line's parser (its choices, ``diffhead --help``) needs no torch. ``config.build_config`` applies
them (``docs/method.md``, The ``toy`` preset beside the paper's)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

#: the miniature world's shipped Stable Diffusion folder (its CLIP in ``clip/``), the ``toy``
#: preset's model (``optimizer/toy_world``, made by ``diffhead toy-world train``)
TOY_WORLD_MODEL = Path(__file__).resolve().parent.parent / "toy_world" / "weights" / "sd"

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "fast": {
        "schedule": {
            "iterations": 5000,
            "texture_warmup": 1500,
            "dual_block": 1000,
            "texture_block": 500,
            "mask_every": 500,
            "alpha_ramp": 1000,
        },
        "guidance": {
            "anneal": "linear",
            "anneal_max_step_percent": 0.5,
            "weighting": "dreamfusion",
        },
        "run": {
            "shading_encoder": "linear",
            "bake_size": 1024,
            "checkpoint_every": 250,
            "preview_every": 500,
        },
    },
    "quality": {
        "guidance": {
            "method": "nfsd",
            "weighting": "dreamfusion",
            "anneal": "linear",
            "anneal_max_step_percent": 0.5,
        },
        "render": {"silhouette_size": "mask"},
        "run": {
            "azimuth_mode": "full",
            "front_share": 0.5,
            "elevation_range": [-20.0, 25.0],
            "view_prompts": True,
        },
    },
    "toy": {
        # the miniature world (docs/toy_world.md): the paper's schedule shape and
        # settings at the world's sizes. 400 iterations in the paper's proportions (30 %
        # texture warm-up, then dual / texture blocks of 2 : 1, masks refreshed every texture
        # block's length, the alpha ramp as long as a dual block); 128 px renders to 16 x 16
        # latents as the world's models are trained; the silhouette at latent size as the
        # paper's 64 px is SD's; the latent texture 128 px (the paper's 512 is 8 x its latents);
        # the world's shipped models; the world's own segmenter in SAM's part (SAM is not
        # trained for the world, and the background segmenter cannot read its decoded heads)
        "schedule": {
            "iterations": 400,
            "texture_warmup": 120,
            "dual_block": 80,
            "texture_block": 40,
            "mask_every": 40,
            "alpha_ramp": 80,
        },
        "guidance": {"model": str(TOY_WORLD_MODEL)},
        "segment": {"kind": "unet", "model": str(TOY_WORLD_MODEL / "segmenter")},
        # the silhouette at the masks' 128 px, not at latent size: at 16 px the soft silhouette's
        # 0.5 contour stands 0.6 silhouette px (5 mask px) outside the hard outline, the masks
        # follow the decoded avatar's own outline, and every refresh trimmed and moved the head
        # by that much (a ratchet: 7.6 cm down in 400 iterations; at 128 px, 0.6 cm;
        # docs/toy_world.md, "The world's own segmenter")
        "render": {"render_size": 128, "latent_size": 16, "silhouette_size": "mask"},
        "avatar": {"texture_size": 128},
        # the masks' background: cyan, a colour the world never paints (docs/toy_world.md,
        # the masks' background): the world's VAE decodes a uniform grey with a spread of 0.16,
        # so the background segmenter called the whole frame head and every view fell back
        "run": {
            "bake_size": 256,
            "checkpoint_every": 100,
            "preview_every": 100,
            "mask_background": [0.1, 0.8, 0.8],
        },
    },
    "smoke": {
        "schedule": {
            "iterations": 24,
            "texture_warmup": 8,
            "dual_block": 6,
            "texture_block": 2,
            "mask_every": 6,
            "alpha_ramp": 8,
        },
        "render": {"render_size": 128, "latent_size": 16, "silhouette_size": 32},
        "avatar": {"texture_size": 64},
        "run": {
            "mask_views": 5,
            "shading_encoder": "linear",
            "checkpoint_every": 10,
            "preview_every": 12,
            "log_every": 1,
            "bake_size": 128,
            "bake_azimuths": [-45.0, 0.0, 45.0],
            "bake_elevations": [0.0],
        },
    },
}


#: the paper's ablations (Sec. 4.4, Table 2): name -> the setting that removes that part
ABLATIONS: dict[str, tuple[str, Any]] = {
    "seg": ("schedule.geometry", False),  # no geometry optimisation (no L_seg, no regularisers)
    "schedule": (
        "schedule.scheduled",
        False,
    ),  # dual from the first iteration (no texture warm-up or blocks)
    "shading": ("schedule.shading_cue", False),  # no textureless blend (alpha = 1)
}


#: ``diffhead edit`` without ``--iterations``: this fraction of the source run's iterations
EDIT_FRACTION = 0.25
#: an edit's ``--keep``: the settings that freeze one half (geometry: texture iterations only;
#: texture: geometry iterations only)
KEEP_SETTINGS = {
    None: (),
    "geometry": ("schedule.geometry=false",),
    "texture": ("optim.freeze_texture=true", "schedule.scheduled=false"),
}
