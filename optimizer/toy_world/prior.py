"""The prior checked first: does the trained diffusion model draw what a
prompt of the world asks for?

``StableDiffusionPipeline.from_pretrained(DIR)`` (the path any SD folder takes) samples
``per_prompt`` images of each prompt; the world's trained CLIP (``DIR/clip``) classifies each
image among every combination of the world (:func:`classify`): the combination whose canonical
caption is nearest in CLIP's space wins, and each attribute (skin, hat, hair) is read from it.
The same classifier is first run on the world's own renders of the same combinations, drawn
fresh (the ceiling the classifier allows, independent of the prior).

Textureless prompts ("a textureless render of a head wearing a hat") are classified among the
two geometry combinations (hat or none), and only the hat is scored.

Given a face detector (``toy-world check --landmarks``: MediaPipe's face mesh), the report also
counts the images in which it finds a face: the prior's samples, the world's renders, and the
renders after a round trip through the world's VAE (encode, decode), which tells whether facial
features survive the latents at all.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .attributes import (
    HAIR,
    HEADWEAR,
    SKIN_COLOURS,
    Attributes,
    all_combinations,
    canonical_caption,
    is_held_out,
)

__all__ = ["PriorCheckConfig", "classify", "check_prior", "default_prompts", "accuracy"]

SCORED = ("skin", "headwear", "hair")


@dataclasses.dataclass
class PriorCheckConfig:
    per_prompt: int = 8
    steps: int = 25
    guidance_scale: float = 7.5
    seed: int = 0
    batch: int = 8


def default_prompts() -> list[Attributes]:
    """Held-in and held-out combinations: every skin colour once with and once without a hat
    (hair varied), every held-out pattern, and the two geometry prompts."""
    prompts = []
    for i, skin in enumerate(SKIN_COLOURS):
        for headwear in HEADWEAR:
            for k in range(len(HAIR)):
                hair = HAIR[(i + k + (headwear == "hat")) % len(HAIR)]
                if not is_held_out(skin, headwear, hair):
                    prompts.append(Attributes(skin, headwear, hair))
                    break
    prompts += [
        Attributes("purple", "hat", "bald"),
        Attributes("purple", "hat", "white"),
        Attributes("yellow", "none", "white"),
        Attributes("yellow", "hat", "white"),
        Attributes("green", "none", "brown"),
    ]
    return prompts + all_combinations(textureless=True)


def classify(clip, images: Tensor, textureless: bool = False) -> list[Attributes]:
    """The nearest combination (canonical caption) of each ``(N, 3, H, W)`` image in [0, 1];
    ``clip`` is a :class:`~optimizer.guidance.clip.ClipEmbedder`."""
    combinations = all_combinations(textureless)
    texts = clip.texts([canonical_caption(a) for a in combinations])
    nearest = (clip.images(images) @ texts.T).argmax(1)
    return [combinations[int(i)] for i in nearest]


def accuracy(wanted: list[Attributes], found: list[Attributes]) -> dict[str, float | None]:
    """Share of ``found`` that matches ``wanted`` per scored attribute (None where no image of
    that kind was scored: colour attributes are not scored on textureless prompts)."""
    out = {}
    for name in SCORED:
        pairs = [(w, f) for w, f in zip(wanted, found) if name == "headwear" or not w.textureless]
        out[name] = (
            None
            if not pairs
            else float(np.mean([getattr(w, name) == getattr(f, name) for w, f in pairs]))
        )
    return out


def _world_renders(prompt: Attributes, count: int, seed: int) -> Tensor:
    from .world import ToyWorld

    world = _world_renders.world = getattr(_world_renders, "world", None) or ToyWorld()
    samples = [world.sample(seed + 1, 10_000 + i, held_out=prompt) for i in range(count)]
    return world.render(samples)["image"]


def faces_found(detect, images: Tensor) -> int:
    """How many of ``(N, 3, H, W)`` images in [0, 1] the detector finds a face in."""
    return sum(
        detect((image.permute(1, 2, 0).clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8))
        is not None
        for image in images
    )


def check_prior(
    model_dir: str | Path,
    prompts: list[Attributes] | None = None,
    config: PriorCheckConfig | None = None,
    progress: bool = True,
    detect=None,
) -> dict:
    """Sample each prompt, classify; the report per prompt and per attribute, held in and held
    out, for the prior's samples and for the world's renders (module docstring); with ``detect``
    the faces found (``"faces"``). Also returns the samples (``"images"``: prompt caption ->
    ``(per_prompt, 3, H, W)``)."""
    from diffusers import StableDiffusionPipeline
    from tqdm import tqdm

    from ..guidance.clip import ClipEmbedder
    from ..guidance.loading import check_model_folder

    config = config or PriorCheckConfig()
    prompts = prompts or default_prompts()
    model_dir = str(model_dir)
    check_model_folder(model_dir, ("model_index.json",), "Stable Diffusion")
    pipe = StableDiffusionPipeline.from_pretrained(model_dir)
    pipe.set_progress_bar_config(disable=True)
    clip = ClipEmbedder(str(Path(model_dir) / "clip"))
    rows, images = [], {}
    for prompt in tqdm(prompts, desc="prior", unit="prompt", disable=not progress):
        text = canonical_caption(prompt)
        generator = torch.Generator().manual_seed(config.seed)
        samples = []
        for start in range(0, config.per_prompt, config.batch):
            n = min(config.batch, config.per_prompt - start)
            out = pipe(
                text,
                num_images_per_prompt=n,
                num_inference_steps=config.steps,
                guidance_scale=config.guidance_scale,
                generator=generator,
                output_type="pt",
            ).images
            samples.append(out.float().clamp(0, 1))
        samples = torch.cat(samples)
        images[text] = samples
        renders = _world_renders(prompt, config.per_prompt, config.seed)
        faces = None
        if detect is not None:
            with torch.no_grad():
                round_trip = pipe.vae.decode(
                    pipe.vae.encode(renders * 2 - 1).latent_dist.mean
                ).sample
            faces = {
                "samples": faces_found(detect, samples),
                "renders": faces_found(detect, renders),
                "vae_round_trip": faces_found(detect, (round_trip.float() + 1) / 2),
                "images": len(samples),
            }
        rows.append(
            {
                "faces": faces,
                "prompt": text,
                "held_out": (not prompt.textureless)
                and is_held_out(prompt.skin, prompt.headwear, prompt.hair),
                "textureless": prompt.textureless,
                "samples": [
                    dataclasses.asdict(a) for a in classify(clip, samples, prompt.textureless)
                ],
                "renders": [
                    dataclasses.asdict(a) for a in classify(clip, renders, prompt.textureless)
                ],
                "wanted": dataclasses.asdict(prompt),
            }
        )

    def summary(which: str, held_out: bool | None) -> dict:
        chosen = [r for r in rows if held_out is None or r["held_out"] == held_out]
        wanted = [Attributes(**r["wanted"]) for r in chosen for _ in r[which]]
        found = [Attributes(**a) for r in chosen for a in r[which]]
        return accuracy(wanted, found)

    counted = [r["faces"] for r in rows if r["faces"] is not None]
    faces = (
        {
            which: sum(c[which] for c in counted) / sum(c["images"] for c in counted)
            for which in ("samples", "renders", "vae_round_trip")
        }
        if counted
        else None
    )
    return {
        "model": model_dir,
        "config": dataclasses.asdict(config),
        "rows": rows,
        "faces": faces,
        "accuracy": {
            which: {
                "all": summary(which, None),
                "held_in": summary(which, False),
                "held_out": summary(which, True),
            }
            for which in ("samples", "renders")
        },
        "images": images,
    }


def markdown(report: dict) -> str:
    """The report's accuracy table in percent."""

    def cell(v):
        return "-" if v is None else f"{100 * v:.0f}"

    lines = ["| Images | Prompts | Skin | Hat | Hair |", "|---|---|---|---|---|"]
    for which, label in (("samples", "prior's samples"), ("renders", "world's renders")):
        for part in ("all", "held_in", "held_out"):
            acc = report["accuracy"][which][part]
            lines.append(
                f"| {label} | {part.replace('_', '-')} | {cell(acc['skin'])} | {cell(acc['headwear'])} | "
                f"{cell(acc['hair'])} |"
            )
    if report.get("faces"):
        f = report["faces"]
        lines.append(
            f"\nFaces found by the detector: prior's samples {cell(f['samples'])} %, world's renders "
            f"{cell(f['renders'])} %, the renders through the VAE and back {cell(f['vae_round_trip'])} %."
        )
    return "\n".join(lines)


def save_grid(report: dict, path: str | Path) -> Path:
    """A PNG of the samples: one row per prompt (at most 8 samples a row)."""
    from PIL import Image

    from ..atomic import atomic_write

    rows = [torch.cat(list(images[:8]), 2) for images in report["images"].values()]
    width = max(r.shape[2] for r in rows)
    rows = [torch.nn.functional.pad(r, (0, width - r.shape[2])) for r in rows]
    grid = (torch.cat(rows, 1).permute(1, 2, 0).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8)
    with atomic_write(path) as fh:
        Image.fromarray(grid).save(fh, format="PNG")
    return Path(path)
