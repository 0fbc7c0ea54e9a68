"""The shipped models of the miniature world (issue 25): they load through the real path, the
prior draws what its prompts ask for (classified by the world's trained CLIP), and a short
``diffhead generate`` with the ``toy`` preset moves the baked face colour towards the prompt's.

The weights are in the repository (``optimizer/toy_world/weights/sd``, made by ``diffhead
toy-world train`` with its defaults), so nothing here trains."""

from __future__ import annotations

import json

import pytest
import torch

from optimizer.toy_world.attributes import Attributes
from optimizer.toy_world.fit_models import MARKER, ToyTrainConfig
from optimizer.toy_world.models import folder_megabytes
from optimizer.train.config import TOY_WORLD_MODEL


def test_the_shipped_models_are_the_commands_and_load_through_the_real_path():
    from diffusers import StableDiffusionPipeline

    from optimizer.guidance import GuidanceConfig, StableDiffusionGuidance
    from optimizer.guidance.clip import ClipEmbedder

    summary = json.loads((TOY_WORLD_MODEL / MARKER).read_text())
    # the shipped run is `diffhead toy-world train DIR` with its defaults (so the command remakes it)
    assert summary["settings"] == ToyTrainConfig().settings()
    assert folder_megabytes(TOY_WORLD_MODEL)["total"] < 25
    assert not list(TOY_WORLD_MODEL.rglob("*.bin")) and not list(
        TOY_WORLD_MODEL.rglob("*.pt")
    )  # safetensors only
    guidance = StableDiffusionGuidance(GuidanceConfig(model=str(TOY_WORLD_MODEL)))
    z = torch.randn(1, 4, 16, 16, generator=torch.Generator().manual_seed(0))
    grad = guidance.gradient(
        z, "a blue person wearing a hat", torch.tensor([500]), torch.randn_like(z)
    )
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    pipe = StableDiffusionPipeline.from_pretrained(TOY_WORLD_MODEL)
    assert pipe.vae.config.scaling_factor == pytest.approx(summary["scaling_factor"])
    clip = ClipEmbedder(str(TOY_WORLD_MODEL / "clip"))
    assert (
        clip.texts(["a photo of the face of a blue person"]).shape[1]
        == clip.model.config.projection_dim
    )


def test_the_priors_samples_are_classified_as_their_prompts():
    from optimizer.toy_world.prior import PriorCheckConfig, check_prior

    prompts = [
        Attributes("blue", "hat", "bald"),
        Attributes("red", "none", "bald"),
        Attributes("green", "tall hat", "bald"),
        Attributes("yellow", "hat", "brown"),
        Attributes("purple", "hat", "bald"),
    ]  # the last is held out
    report = check_prior(
        TOY_WORLD_MODEL, prompts, PriorCheckConfig(per_prompt=4, steps=20), progress=False
    )
    samples, renders = report["accuracy"]["samples"]["all"], report["accuracy"]["renders"]["all"]
    assert renders["skin"] >= 0.9 and samples["skin"] >= 0.75, (renders, samples)

    def worn(kind: str) -> float:
        """Headwear or none, right (the world's CLIP tells a hat from a tall hat less well:
        docs/toy_world.md, the prior checked first)."""
        pairs = [
            (row["wanted"]["headwear"] != "none", found["headwear"] != "none")
            for row in report["rows"]
            for found in row[kind]
        ]
        return sum(w == f for w, f in pairs) / len(pairs)

    assert worn("renders") >= 0.9 and worn("samples") >= 0.75, (worn("renders"), worn("samples"))


def test_a_short_toy_generate_moves_the_face_towards_the_prompts_colour(tmp_path):
    from optimizer.cli import main
    from optimizer.toy_world.measure import face_colour

    colours = {}
    for skin in ("blue", "red"):
        out = tmp_path / skin
        assert (
            main(
                [
                    "generate",
                    f"a bald {skin} person",
                    "--preset",
                    "toy",
                    "--iterations",
                    "60",
                    "--out",
                    str(out),
                    "--set",
                    "run.mask_views=9",
                    "--progress",
                    "json",
                ]
            )
            == 0
        )
        colours[skin] = face_colour(out)
    # each run's face is nearer its own colour than the other run's face is
    assert colours["blue"]["distances"]["blue"] < colours["red"]["distances"]["blue"], colours
    assert colours["red"]["distances"]["red"] < colours["blue"]["distances"]["red"], colours


def test_the_prior_check_counts_the_faces_the_detector_finds(face_mesh):
    """``toy-world check --landmarks``: faces counted in the samples, the world's renders and their
    VAE round trips (the figures of docs/toy_world.md, "Landmarks"; here only their bookkeeping
    and that the detector finds faces in the world's own renders of a front-heavy prompt)."""
    from optimizer.toy_world.prior import PriorCheckConfig, check_prior, markdown

    report = check_prior(
        TOY_WORLD_MODEL,
        [Attributes("orange", "none", "bald")],
        PriorCheckConfig(per_prompt=6, steps=10),
        progress=False,
        detect=face_mesh,
    )
    faces = report["rows"][0]["faces"]
    assert faces["images"] == 6 and all(
        0 <= faces[k] <= 6 for k in ("samples", "renders", "vae_round_trip")
    )
    assert faces["renders"] >= 1  # the world's renders show faces the detector finds
    assert report["faces"]["renders"] == faces["renders"] / 6
    assert "Faces found by the detector" in markdown(report)
