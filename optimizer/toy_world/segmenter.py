"""The world's own segmenter: a small U-Net that plays Segment Anything's part in the world.

The paper segments each decoded reference view with SAM, which cuts what looks like background
and keeps "the entire head, including accessories". SAM is not trained for the world, and the
background segmenter (``guidance/segment.py``), which calls any pixel that differs from the
decoded background head, cannot give the world masks at all: its decoder spreads a painted
head's colours over the whole frame, so every view fell back (``docs/toy_world.md``). This
segmenter judges what it sees instead: it is trained on the world's renders as the avatar's
mask views look, and labelled with what the world knows is there.

- **Inputs**: world draws (indices from :data:`FIRST_INDEX` of the seed, never the prior's
  images) rendered over the backgrounds a run uses: the world's own training backgrounds
  (uniform colours and checkerboards), the ``toy`` preset's mask background (cyan) and the
  ``paper`` preset's neutral grey. A share of the heads wear a skin colour no caption names
  (uniform RGB): SDS paints what the prior draws, not only the six named colours, and the
  segmenter must know a head by its shape and shading, not its colour. A share are the
  background alone (no head: an empty label).
- **The round trip**: each image is encoded by the world's VAE (the posterior mean) and decoded,
  as the avatar's views are; half are composited in latent space first, as the mask views are
  (``reference_views.decoded_views``: the head's latents over the background's latents at the
  render's coverage, downsampled to latent size).
- **Reframed heads**: half the heads are zoomed out (by up to a quarter) and shifted (by up
  to 15 % of the frame, upwards): the world's camera puts the neck's cut end at the frame's
  bottom edge, and a segmenter trained only on such views learned that a neck runs to the edge.
  On an avatar's views that put its mask 3 px below the neck's end at every refresh, and L_seg
  followed: a ratchet that moved two avatars 7.7 cm down in 400 iterations.
- **Labels**: the world's own coverage (head plus hat or tall hat) at image size, above 0.5.
- **The model**: ``diffusers.UNet2DModel`` (four levels, 8-16-32-64 channels), its time input
  fixed at 0, one output channel of logits, at the images' size or (``input_size``, the finer
  world's) at a smaller one, its logits upsampled back (``guidance.segment.unet_logits``); binary cross-entropy, AdamW. Saved with
  ``save_pretrained`` into ``segmenter/`` of the world's model folder, beside
  ``segmenter.json`` (settings, loss curve, held-out IoU), and loaded by
  ``segment.kind = "unet"`` (``guidance/segment.py``, ``UNetSegmenter``).

Every draw comes from generators seeded from the seed, one CPU thread: the same VAE and
settings give the same segmenter, whether trained at the end of ``toy-world train`` or by
``toy-world segmenter DIR`` on a finished model folder.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..guidance.segment import unet_logits
from .world import ToyWorld, WorldConfig

__all__ = [
    "SegmenterTrainConfig",
    "build_segmenter_unet",
    "segmenter_pool",
    "train_segmenter",
    "save_segmenter",
    "SEGMENTER_FOLDER",
    "MASK_BACKGROUNDS",
]

#: the subfolder of the world's model folder that holds the segmenter
SEGMENTER_FOLDER = "segmenter"
#: the first world index the segmenter's images use (the prior's pool is 0..images-1)
FIRST_INDEX = 1_000_000
#: uniform mask backgrounds a run renders its reference views over: the toy preset's cyan
#: and the paper preset's neutral grey (``run.mask_background``)
MASK_BACKGROUNDS = ((0.1, 0.8, 0.8), (0.5, 0.5, 0.5))


@dataclasses.dataclass
class SegmenterTrainConfig:
    seed: int = 0
    images: int = 1024
    validation_images: int = 128
    steps: int = 1000
    batch: int = 16
    lr: float = 1e-3
    #: shares of the images over a mask background (the rest over the world's training ones)
    mask_background_share: float = 0.5
    #: shares of heads in an unnamed uniform-RGB skin colour, and of background-only images
    unnamed_skin_share: float = 0.35
    empty_share: float = 0.05
    #: share of images composited in latent space (as the mask views are) before decoding
    latent_composite_share: float = 0.5
    #: share of heads moved in the frame (zoomed out by up to ``reframe_scale`` and shifted by
    #: up to ``reframe_shift`` of the frame): the world's cameras put the neck's cut end at the
    #: frame's bottom edge, and a segmenter that never saw it there learns that a neck runs to
    #: the edge (measured: 3 px below an avatar's own neck at every refresh, a ratchet that
    #: moved two avatars 7.7 cm down)
    reframe_share: float = 0.5
    reframe_scale: float = 0.25
    reframe_shift: float = 0.15
    channels: tuple[int, ...] = (8, 16, 32, 64)
    #: the side the model sees (None: the world's image size). The finer world's segmenter sees
    #: its 256 px images at 128 and its logits are upsampled back (``unet_logits``): at 256 px a
    #: training step took 10 s on one thread against 1.3 s at 128 (measured 2026-12-25)
    input_size: int | None = None
    log_every: int = 50
    threads: int = 1

    def __post_init__(self) -> None:
        for name in ("images", "validation_images", "batch", "log_every", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"toy-world segmenter: {name} must be at least 1, got {getattr(self, name)}"
                )
        if self.steps < 0:
            raise ValueError(f"toy-world segmenter: steps must not be negative, got {self.steps}")
        if self.input_size is not None and (self.input_size < 16 or self.input_size % 8):
            raise ValueError(
                f"toy-world segmenter: input_size must be a multiple of 8 of at least 16, got "
                f"{self.input_size}"
            )
        for name in (
            "mask_background_share",
            "unnamed_skin_share",
            "empty_share",
            "latent_composite_share",
            "reframe_share",
            "reframe_scale",
            "reframe_shift",
        ):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(
                    f"toy-world segmenter: {name} must lie in [0, 1], got {getattr(self, name)}"
                )

    def settings(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("log_every")
        return json.loads(json.dumps(d))


def build_segmenter_unet(channels=(8, 16, 32, 64), image_size: int = 128):
    """The segmenter: ``UNet2DModel`` from RGB to one channel of logits."""
    from diffusers import UNet2DModel

    return UNet2DModel(
        sample_size=image_size,
        in_channels=3,
        out_channels=1,
        layers_per_block=1,
        block_out_channels=tuple(channels),
        down_block_types=("DownBlock2D",) * len(channels),
        up_block_types=("UpBlock2D",) * len(channels),
        norm_num_groups=8,
    )


@torch.no_grad()
def _round_trip(
    vae, images: torch.Tensor, backgrounds: torch.Tensor, alpha: torch.Tensor, latent: torch.Tensor
) -> torch.Tensor:
    """Decoded ``(N, 3, S, S)`` in [0, 1]: each image encoded (posterior mean) and decoded; where
    ``latent`` is True its latents are composited over the background's at the coverage
    ``alpha`` downsampled to latent size first (``decoded_views``' way)."""
    z = vae.encode(images * 2 - 1).latent_dist.mean
    if bool(latent.any()):
        z_bg = vae.encode(backgrounds * 2 - 1).latent_dist.mean
        a = F.interpolate(alpha, size=z.shape[-2:], mode="area")
        z = torch.where(latent[:, None, None, None], a * z + (1 - a) * z_bg, z)
    return ((vae.decode(z).sample + 1) / 2).clamp(0, 1)


def _reframe(
    image: torch.Tensor, backgrounds: torch.Tensor, alpha: torch.Tensor, moves: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The heads of ``image`` (composited over ``backgrounds`` with coverage ``alpha``, all
    ``(N, C, S, S)``) scaled by ``moves[:, 0]`` about the centre and shifted by ``moves[:, 1:]``
    (x, y in [-1, 1] units), composited again over the same backgrounds: the premultiplied head
    is ``image - (1 - alpha) background`` (compositing is linear)."""
    head = image - (1 - alpha) * backgrounds
    scale, shift = moves[:, 0], moves[:, 1:]
    theta = torch.zeros(len(image), 2, 3)
    theta[:, 0, 0] = theta[:, 1, 1] = 1 / scale
    theta[:, :, 2] = -shift / scale[:, None]
    grid = F.affine_grid(theta, list(image.shape), align_corners=False)
    head = F.grid_sample(head, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    moved = F.grid_sample(alpha, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return head + (1 - moved) * backgrounds, moved


def segmenter_pool(
    world: ToyWorld,
    vae,
    config: SegmenterTrainConfig,
    first: int,
    count: int,
    report: Callable[[str], None] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` decoded images ``(N, 3, S, S)`` (uint8) and labels ``(N, 1, S, S)`` (bool) from
    world indices ``first..first+count-1`` of ``config.seed`` (module docstring)."""
    from ..render import draw_backgrounds, render_backgrounds

    S = world.config.image_size
    images, labels = [], []
    start = time.perf_counter()
    for s in range(0, count, 16):
        indices = range(first + s, first + min(s + 16, count))
        samples = [world.sample(config.seed, i) for i in indices]
        rngs = [np.random.default_rng([config.seed, i, 7]) for i in indices]
        backgrounds = []
        for rng in rngs:
            if rng.random() < config.mask_background_share:
                rgb = MASK_BACKGROUNDS[int(rng.integers(len(MASK_BACKGROUNDS)))]
                backgrounds.append(
                    torch.tensor(rgb, dtype=torch.float32)[:, None, None].expand(3, S, S)
                )
            else:
                g = torch.Generator().manual_seed(int(rng.integers(2**62)))
                backgrounds.append(render_backgrounds(draw_backgrounds(1, g), S, S)[0])
        backgrounds = torch.stack(backgrounds)
        skins = [
            tuple(rng.uniform(0, 1, 3)) if rng.random() < config.unnamed_skin_share else None
            for rng in rngs
        ]
        empty = torch.tensor([rng.random() < config.empty_share for rng in rngs])
        latent = torch.tensor([rng.random() < config.latent_composite_share for rng in rngs])
        moves = torch.tensor(
            [
                [
                    1 - config.reframe_scale * rng.random(),
                    config.reframe_shift * rng.uniform(-1, 1),
                    -config.reframe_shift * rng.random(),  # up: the neck's end comes into view
                ]
                if rng.random() < config.reframe_share
                else [1.0, 0.0, 0.0]
                for rng in rngs
            ],
            dtype=torch.float32,
        )
        out = world.render(samples, backgrounds=backgrounds, skin_rgb=skins)
        image, alpha = _reframe(out["image"], backgrounds, out["alpha"], moves)
        alpha = torch.where(empty[:, None, None, None], 0.0, alpha)
        image = torch.where(empty[:, None, None, None], backgrounds, image)
        decoded = _round_trip(vae, image, backgrounds, alpha, latent)
        images.append((decoded * 255 + 0.5).to(torch.uint8))
        labels.append(alpha > 0.5)
        if report is not None and (s + 16) % 256 == 0:
            done = min(s + 16, count)
            report(
                f"segmenter images {done}/{count} ({(time.perf_counter() - start) / done:.3f} s/image)"
            )
    return torch.cat(images), torch.cat(labels)


def iou(predicted: torch.Tensor, labels: torch.Tensor) -> float:
    """Intersection over union of two bool masks, pooled over the batch (1 when both empty)."""
    union = (predicted | labels).sum()
    return float((predicted & labels).sum() / union) if union > 0 else 1.0


@torch.no_grad()
def validate(model, images: torch.Tensor, labels: torch.Tensor, batch: int = 32) -> dict:
    """Held-out IoU at probability 0.5, and the share of background-only images left empty."""
    model.eval()
    predicted = torch.cat(
        [
            unet_logits(model, images[s : s + batch].float() / 255) > 0
            for s in range(0, len(images), batch)
        ]
    )
    model.train()
    empty = ~labels.flatten(1).any(1)
    return {
        "iou": iou(predicted, labels),
        "background_only_images": int(empty.sum()),
        "background_only_left_empty": float((~predicted[empty].flatten(1).any(1)).float().mean())
        if bool(empty.any())
        else None,
    }


def train_segmenter(
    vae,
    config: SegmenterTrainConfig | None = None,
    world_config: WorldConfig | None = None,
    report: Callable[[str], None] = print,
) -> tuple[torch.nn.Module, dict]:
    """Train the segmenter against the world's ``vae`` (module docstring); returns the model
    and its summary (settings, losses, held-out IoU, wall time)."""
    config = config or SegmenterTrainConfig()
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        started = time.perf_counter()
        world = ToyWorld(world_config or WorldConfig())
        vae = vae.eval().requires_grad_(False)
        images, labels = segmenter_pool(world, vae, config, FIRST_INDEX, config.images, report)
        held_images, held_labels = segmenter_pool(
            world, vae, config, FIRST_INDEX + config.images, config.validation_images
        )
        torch.manual_seed(config.seed + 2)
        model = build_segmenter_unet(config.channels, config.input_size or world.config.image_size)
        optim = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=0.0)
        g = torch.Generator().manual_seed(config.seed + 3)
        losses = []
        model.train()
        for step in range(1, config.steps + 1):
            idx = torch.randint(len(images), (config.batch,), generator=g)
            x, y = images[idx].float() / 255, labels[idx].float()
            flip = torch.rand(config.batch, generator=g) < 0.5
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
            y = torch.where(flip[:, None, None, None], y.flip(-1), y)
            loss = F.binary_cross_entropy_with_logits(unet_logits(model, x), y)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            losses.append(loss.item())
            if step % config.log_every == 0 or step == config.steps:
                recent = losses[-config.log_every :]
                report(
                    f"segmenter step {step}/{config.steps} loss {sum(recent) / len(recent):.4f} "
                    f"({time.perf_counter() - started:.0f} s)"
                )
        model.eval().requires_grad_(False)
        summary = {
            "settings": config.settings(),
            "losses": losses,
            "validation": validate(model, held_images, held_labels),
            "wall_seconds": time.perf_counter() - started,
            "parameters": sum(p.numel() for p in model.parameters()),
        }
        report(f"segmenter held-out IoU {summary['validation']['iou']:.3f}")
        return model, summary
    finally:
        torch.set_num_threads(threads)


def save_segmenter(folder: str | Path, model, summary: dict) -> Path:
    """``save_pretrained`` of the segmenter into ``folder/segmenter`` with ``segmenter.json``,
    staged beside it and renamed into place (a reader sees the old one or the new one)."""
    from .models import replace_folder

    target = Path(folder) / SEGMENTER_FOLDER
    staged = Path(tempfile.mkdtemp(dir=folder, prefix=f".{SEGMENTER_FOLDER}.", suffix=".tmp"))
    try:
        model.save_pretrained(staged, safe_serialization=True)
        (staged / "segmenter.json").write_text(json.dumps(summary, indent=1))
        replace_folder(staged, target)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return target
