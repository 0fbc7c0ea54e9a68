"""``diffhead toy-world train DIR``: the world's VAE, then its CLIP, then its UNet, then its
segmenter.

1. **Images.** ``images`` draws of the world (indices ``0..images-1`` of the seed), rendered
   once and kept in memory as bytes, with their captions.
2. **VAE** (``vae_steps``): L1 reconstruction of a sampled posterior's decoding plus
   ``kl_weight`` times the KL term (SD's VAE has a KL weight of 1e-6 too; it has LPIPS and a
   GAN term as well, which this one has not), on random ``vae_crop`` px crops (SD's VAE was
   trained on 256 px crops of larger images; the model is convolutional, so it encodes the
   whole 128 px image as well). Why crops: a step costs a quarter, and the VAE needs the
   steps: after 300 whole-image steps (batch 8) its decodings had lost the colours (mean
   absolute error 0.19 of the [0, 1] range, the per-pixel chroma a fifth of the images'). Then SD's latent scaling: ``scaling_factor`` =
   1 / std of the posterior means over all the images.
3. **CLIP** (``clip_steps``): a ``CLIPModel``, contrastively on (render, caption) pairs,
   colour and textureless. The targets are supervised-contrastive: an image's positives are
   every caption in the batch that names the same attributes (the world has few
   combinations, so a batch holds many paraphrases of one; CLIP's one-hot targets would push
   them apart). With probability ``clip_noise_share`` the background is replaced by
   per-pixel uniform noise, the evaluation protocol's (the renders' coverage is kept with
   them); the images pass through the model's own ``CLIPProcessor`` as at evaluation. It
   scores ``diffhead evaluate``, and its text tower is the pipeline's text encoder.
4. **UNet** (``unet_steps``), from scratch, conditioned on the CLIP text tower's last hidden
   states, frozen: SD's own design (its text encoder is OpenAI CLIP's, never trained with
   the UNet). SD's epsilon loss at timesteps uniform in ``0..999`` on the scaled latents (a
   posterior sample per step), the caption dropped to the empty prompt with probability
   ``caption_dropout`` (classifier-free guidance). Why frozen CLIP and not a text encoder
   trained with the UNet from scratch (the first version): after 1,800 steps that one had
   learned the hat but not the colours. Its hidden states for "red" and "blue" captions
   differed by 13 % of their norm, the UNet's predictions did not differ at all, and the
   samples' colour followed the initial noise whatever the prompt (18 % skin accuracy, chance
   17 %); the contrastive CLIP's differ by 150 %.
5. **Segmenter** (``segmenter.steps``): the world's own, which plays SAM's part
   (``segmenter.py``), trained on the trained VAE's decodings of fresh world draws. It is not
   in the checkpoint: a run resumed after the UNet trains it again from its own seed (a few
   minutes), to the same weights.

Every random draw comes from generators seeded from ``seed``; the step counts are fixed
numbers (``--minutes`` chooses them from the rates measured on a 2-core CPU, see
:data:`STEP_SECONDS`), so a seed and a length give the same models on any machine of the
same arithmetic. A checkpoint (``DIR.train/checkpoint.pt``, written atomically) is saved
every ``checkpoint_every`` steps and at the end of the VAE phase; ``--resume`` continues from
it bit for bit. The models are written at the end, all at once (``models.save_pipeline``),
with ``toy_world.json`` (settings, loss curves, wall time).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F

from ..outputs import check_folder_target, claim_folder
from ..torch_files import load_failure, load_plain, save_checkpoint_file
from .attributes import caption_words
from .models import (
    ModelsConfig,
    build_clip,
    build_scheduler,
    build_tokenizer,
    build_unet,
    build_vae,
    folder_megabytes,
    parameter_count,
    save_pipeline,
    text_encoder_of,
)
from .segmenter import SegmenterTrainConfig, save_segmenter, train_segmenter
from .world import ToyWorld, WorldConfig

__all__ = [
    "ToyTrainConfig",
    "WORLD_SIZES",
    "folder_world",
    "train",
    "MARKER",
    "WORK_MARKER",
    "STEP_SECONDS",
    "check_output",
]

#: the file that marks a folder as this command's output (it may be replaced)
MARKER = "toy_world.json"
#: the world's candidate prompts for ``diffhead evaluate``, one per line, in the model folder
CANDIDATES_FILE = "candidates.txt"
#: the file that marks ``OUT.train/`` as this command's work folder (its checkpoint and the
#: tokenizer it builds); nothing else in it is ever deleted
WORK_MARKER = ".diffhead-toy-train"
#: what this command writes into ``OUT.train/``: its checkpoint and the tokenizer's files
#: (``models.build_tokenizer``: its vocabulary and merges, and what ``save_pretrained`` adds)
TOKENIZER_FILES = (
    "vocab.json",
    "merges.txt",
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
)
WORK_FILES = ("checkpoint.pt", *(f"tokenizer/{name}" for name in TOKENIZER_FILES), "tokenizer")
#: seconds per image rendered and per VAE, UNet and CLIP step at the default sizes and batches,
#: one thread. Estimates for ``--minutes`` (nothing else reads them), measured on a 2-core CPU
#: shared with other jobs: the image rate is the shipped run's (``toy_world.json``'s
#: ``seconds_per_image``, 2026-12-24); the step rates date from the world's first training
#: (2026-12-20) and ran 1.5 to 3 x faster when the CPU was not shared
STEP_SECONDS = {"image": 0.032, "vae": 0.15, "unet": 0.65, "clip": 0.25}


#: the world's sizes (``toy-world train --world``): ``coarse``, the shipped world (128 px
#: images, 16 x 16 latents: a latent pixel is about 23 mm on the head, the 3 cm hat 1.3 of
#: them); ``fine``, the same world at twice the resolution (256 px, 32 x 32 latents: 11.7 mm,
#: the hat 2.5 latent pixels and the tall hat 5), the same camera, with a UNet of four levels
#: (attention at 16 and 8 px only, 3.6 M parameters; 0.74 s a training step at batch 16 on
#: one thread against 0.48 s for the coarse UNet at 16 x 16, measured 2026-12-25)
WORLD_SIZES: dict[str, dict] = {
    "coarse": {},
    "fine": {
        "world": {"image_size": 256},
        "models": {
            "image_size": 256,
            "unet_channels": (32, 64, 96, 96),
            "unet_attention": (False, True, True, False),
        },
        "segmenter": {"input_size": 128},
    },
}


@dataclasses.dataclass
class ToyTrainConfig:
    seed: int = 0
    # the defaults are the shipped models' run (about 30 minutes on a 2-core CPU, one thread)
    images: int = 2048
    vae_steps: int = 3000
    unet_steps: int = 1800
    clip_steps: int = 600
    vae_batch: int = 8
    vae_crop: int = 64
    unet_batch: int = 16
    clip_batch: int = 64
    vae_lr: float = 1e-3
    unet_lr: float = 1e-3
    clip_lr: float = 1e-3
    clip_noise_share: float = 0.5
    kl_weight: float = 1e-6
    caption_dropout: float = 0.1
    checkpoint_every: int = 50
    log_every: int = 10
    #: torch's CPU threads while training. One: on a shared 2-core CPU two threads made
    #: a step 5 to 10 times slower (they wait on each other), and one thread also fixes the
    #: order of every reduction
    threads: int = 1
    models: ModelsConfig = dataclasses.field(default_factory=ModelsConfig)
    world: WorldConfig = dataclasses.field(default_factory=WorldConfig)
    #: the segmenter's phase (its seed is the run's)
    segmenter: SegmenterTrainConfig = dataclasses.field(default_factory=SegmenterTrainConfig)

    def __post_init__(self) -> None:
        if isinstance(self.models, dict):
            self.models = ModelsConfig(**self.models)
        if isinstance(self.world, dict):
            self.world = WorldConfig(**self.world)
        if isinstance(self.segmenter, dict):
            self.segmenter = SegmenterTrainConfig(**self.segmenter)
        self.segmenter.seed = self.seed
        for name in (
            "images",
            "vae_batch",
            "unet_batch",
            "clip_batch",
            "checkpoint_every",
            "log_every",
            "threads",
        ):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"toy-world train: {name} must be at least 1, got {getattr(self, name)}"
                )
        for name in ("vae_steps", "unet_steps", "clip_steps"):
            if getattr(self, name) < 0:
                raise ValueError(
                    f"toy-world train: {name} must not be negative, got {getattr(self, name)}"
                )
        if self.vae_crop < 8 or self.vae_crop % 8:
            raise ValueError(
                f"toy-world train: vae_crop must be a positive multiple of 8, got {self.vae_crop}"
            )
        if self.models.image_size != self.world.image_size:
            raise ValueError(
                f"toy-world train: the models' image size {self.models.image_size} is not the world's "
                f"{self.world.image_size}"
            )

    @classmethod
    def for_minutes(cls, minutes: float, **changes) -> ToyTrainConfig:
        """Step counts that take about ``minutes`` at :data:`STEP_SECONDS`: the images first,
        then a tenth of the rest for CLIP, and of what is left a quarter for the VAE and
        three quarters for the UNet."""
        if not minutes > 0:
            raise ValueError(f"toy-world train: --minutes must be positive, got {minutes}")
        config = cls(**changes)
        left = max(minutes * 60.0 - config.images * STEP_SECONDS["image"], 0.0)
        config.clip_steps = max(1, int(left / 10 / STEP_SECONDS["clip"]))
        left *= 0.9
        config.vae_steps = max(1, int(left / 4 / STEP_SECONDS["vae"]))
        config.unet_steps = max(1, int(3 * left / 4 / STEP_SECONDS["unet"]))
        return config

    def settings(self) -> dict:
        """The run's settings (all but the logging), as ``toy_world.json`` records them."""
        d = dataclasses.asdict(self)
        d.pop("log_every")
        d.pop("checkpoint_every")
        d["segmenter"].pop("log_every")
        return json.loads(json.dumps(d))

    def checkpoint_settings(self) -> dict:
        """The settings a checkpoint must share to be resumed: :meth:`settings` but the
        segmenter's, whose phase is never in a checkpoint (a resumed run trains it whole)."""
        d = self.settings()
        d.pop("segmenter")
        return d


def check_output(out: Path, overwrite: bool = False) -> None:
    """``out`` must be new, empty, or an earlier output of this command (marked by
    :data:`MARKER`), which is replaced at the end only with ``overwrite`` (what else the user
    keeps in it stays: ``models.replace_folder``)."""
    check_folder_target(out, MARKER, "toy-world models", overwrite=overwrite)


def _report_default(line: str) -> None:
    print(line, flush=True)


def _to_bytes(x: torch.Tensor) -> torch.Tensor:
    return (x * 255 + 0.5).clamp(0, 255).to(torch.uint8)


def _render_pool(
    world: ToyWorld, config: ToyTrainConfig, report
) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """Images ``(N, 3, S, S)`` and coverages ``(N, 1, S, S)`` as bytes, and the captions."""
    images, alphas, captions = [], [], []
    start = time.perf_counter()
    for start_index in range(0, config.images, 16):
        samples = [
            world.sample(config.seed, i)
            for i in range(start_index, min(start_index + 16, config.images))
        ]
        rendered = world.render(samples)
        images.append(_to_bytes(rendered["image"]))
        alphas.append(_to_bytes(rendered["alpha"]))
        captions += [s.caption for s in samples]
        done = len(captions)
        if done % 256 == 0 or done == config.images:
            report(
                f"images {done}/{config.images} ({(time.perf_counter() - start) / done:.3f} s/image)"
            )
    return torch.cat(images), torch.cat(alphas), captions


class _Run:
    """The models, optimisers, generators and loss curves of one training run."""

    def __init__(self, config: ToyTrainConfig, work: Path) -> None:
        torch.manual_seed(config.seed)
        self.config = config
        self.tokenizer = build_tokenizer(work / "tokenizer", config.models.max_tokens)
        self.vae = build_vae(config.models)
        self.unet = build_unet(config.models)
        self.clip, self.clip_processor = build_clip(config.models, self.tokenizer)
        self.vae_optim = torch.optim.AdamW(
            self.vae.parameters(), lr=config.vae_lr, weight_decay=0.0
        )
        self.unet_optim = torch.optim.AdamW(
            self.unet.parameters(), lr=config.unet_lr, weight_decay=0.0
        )
        self.clip_optim = torch.optim.AdamW(
            self.clip.parameters(), lr=config.clip_lr, weight_decay=0.0
        )
        self.generator = torch.Generator().manual_seed(config.seed + 1)
        self.losses = {"vae": [], "unet": [], "clip": []}
        self.elapsed = 0.0  # seconds of training before this process (a resumed run)

    def state(self) -> dict:
        return {
            "settings": self.config.settings(),
            "vae": self.vae.state_dict(),
            "unet": self.unet.state_dict(),
            "vae_optim": self.vae_optim.state_dict(),
            "unet_optim": self.unet_optim.state_dict(),
            "clip": self.clip.state_dict(),
            "clip_optim": self.clip_optim.state_dict(),
            "generator": self.generator.get_state(),
            "losses": self.losses,
            "scaling_factor": float(self.vae.config.scaling_factor),
            "elapsed": self.elapsed,
        }

    def load(self, state: dict) -> None:
        self.vae.load_state_dict(state["vae"])
        self.unet.load_state_dict(state["unet"])
        self.vae_optim.load_state_dict(state["vae_optim"])
        self.unet_optim.load_state_dict(state["unet_optim"])
        self.clip.load_state_dict(state["clip"])
        self.clip_optim.load_state_dict(state["clip_optim"])
        self.generator.set_state(state["generator"])
        self.losses = state["losses"]
        self.vae.register_to_config(scaling_factor=state["scaling_factor"])
        self.elapsed = float(state["elapsed"])


def _save_checkpoint(path: Path, run: _Run, started: float) -> None:
    state = run.state()
    state["elapsed"] = run.elapsed + time.perf_counter() - started
    save_checkpoint_file(path, state)


def _vae_step(run: _Run, pool: torch.Tensor) -> float:
    c, g = run.config, run.generator
    idx = torch.randint(len(pool), (c.vae_batch,), generator=g)
    size = pool.shape[-1]
    crop = min(c.vae_crop, size)
    i, j = torch.randint(0, size - crop + 1, (2,), generator=g).tolist()
    x = pool[idx, :, i : i + crop, j : j + crop].float() / 127.5 - 1
    posterior = run.vae.encode(x).latent_dist
    z = posterior.mean + posterior.std * torch.randn(posterior.mean.shape, generator=g)
    reconstruction = run.vae.decode(z).sample
    loss = F.l1_loss(reconstruction, x) + c.kl_weight * posterior.kl().mean()
    run.vae_optim.zero_grad(set_to_none=True)
    loss.backward()
    run.vae_optim.step()
    return loss.item()


@torch.no_grad()
def _encode_pool(vae, pool: torch.Tensor, batch: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """Posterior means and stds ``(N, 4, h, w)`` of every image."""
    means, stds = [], []
    for start in range(0, len(pool), batch):
        posterior = vae.encode(pool[start : start + batch].float() / 127.5 - 1).latent_dist
        means.append(posterior.mean)
        stds.append(posterior.std)
    return torch.cat(means), torch.cat(stds)


def _unet_step(run: _Run, means, stds, hidden, empty, noise_scheduler) -> float:
    c, g = run.config, run.generator
    idx = torch.randint(len(means), (c.unet_batch,), generator=g)
    scale = float(run.vae.config.scaling_factor)
    latents = (means[idx] + stds[idx] * torch.randn(means[idx].shape, generator=g)) * scale
    noise = torch.randn(latents.shape, generator=g)
    t = torch.randint(0, noise_scheduler.config.num_train_timesteps, (c.unet_batch,), generator=g)
    noisy = noise_scheduler.add_noise(latents, noise, t)
    drop = torch.rand(c.unet_batch, generator=g) < c.caption_dropout
    embedding = torch.where(drop[:, None, None], empty, hidden[idx])
    prediction = run.unet(noisy, t, embedding).sample
    loss = F.mse_loss(prediction, noise)
    run.unet_optim.zero_grad(set_to_none=True)
    loss.backward()
    run.unet_optim.step()
    return loss.item()


def attribute_keys(captions: list[str]) -> torch.Tensor:
    """``(N,)`` one integer per distinct set of attributes the captions name (paraphrases of
    one set share it)."""
    seen: dict[tuple, int] = {}
    return torch.tensor(
        [seen.setdefault(tuple(sorted(caption_words(c).items())), len(seen)) for c in captions]
    )


def _soft_cross_entropy(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return -(targets * logits.log_softmax(-1)).sum(-1).mean()


def _clip_step(run: _Run, pool, alphas, ids, attention, keys) -> float:
    c, g = run.config, run.generator
    idx = torch.randint(len(pool), (c.clip_batch,), generator=g)
    x = pool[idx].float() / 255
    alpha = alphas[idx].float() / 255
    noise = torch.rand(x.shape, generator=g)
    noisy = torch.rand(c.clip_batch, generator=g) < c.clip_noise_share
    x = torch.where(noisy[:, None, None, None], x * alpha + noise * (1 - alpha), x)
    pixels = run.clip_processor.image_processor(
        images=list(x.permute(0, 2, 3, 1).numpy()), return_tensors="pt", do_rescale=False
    )["pixel_values"]
    logits = run.clip(
        input_ids=ids[idx], attention_mask=attention[idx], pixel_values=pixels
    ).logits_per_image
    same = (keys[idx][:, None] == keys[idx][None, :]).float()
    targets = same / same.sum(1, keepdim=True)
    loss = 0.5 * (_soft_cross_entropy(logits, targets) + _soft_cross_entropy(logits.T, targets.T))
    run.clip_optim.zero_grad(set_to_none=True)
    loss.backward()
    run.clip_optim.step()
    return loss.item()


def train(
    out: str | Path,
    config: ToyTrainConfig | None = None,
    resume: bool = False,
    report: Callable[[str], None] = _report_default,
    overwrite: bool = False,
) -> dict:
    """Train the world's models into the pipeline folder ``out`` (module docstring); returns
    the summary written to ``out/toy_world.json``."""
    config = config or ToyTrainConfig()
    out = Path(out)
    check_output(out, overwrite=overwrite or resume)  # a resumed run replaces its own output
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(out, config, resume, report)
    finally:
        torch.set_num_threads(threads)


def _clean_work_folder(work: Path) -> None:
    """Remove what this command wrote into ``work`` (:data:`WORK_FILES`), then its marker and
    the folder if nothing else is left: what the user put there stays."""
    for name in WORK_FILES:
        entry = work / name
        if entry.is_file() and not entry.is_symlink():
            entry.unlink()
        elif entry.is_dir() and not entry.is_symlink() and not any(entry.iterdir()):
            entry.rmdir()
    if set(os.listdir(work)) <= {WORK_MARKER}:
        (work / WORK_MARKER).unlink(missing_ok=True)
        work.rmdir()


def _work_folder(out: Path, resume: bool) -> tuple[Path, Path]:
    """``OUT.train/`` (where the run keeps its checkpoint) and the checkpoint's path: refused
    when it is not this command's (unmarked and not empty), emptied of this command's files
    when not resuming, made and marked."""
    work = out.with_name(out.name + ".train")
    checkpoint = work / "checkpoint.pt"
    check_folder_target(work, WORK_MARKER, "toy-world checkpoint")  # the one output rule
    if resume and not checkpoint.is_file():
        raise ValueError(f"toy-world train: --resume, but there is no checkpoint at {checkpoint}")
    if not resume and work.exists():
        _clean_work_folder(work)  # an earlier run's checkpoint of this output: starting again
    claim_folder(work, WORK_MARKER)
    return work, checkpoint


def _read_checkpoint(checkpoint: Path, config: ToyTrainConfig) -> dict:
    """The checkpoint's state, read with weights only (tensors and plain data: a file holding
    anything else is refused, nothing in it run), and refused when its settings differ."""
    try:
        state = load_plain(checkpoint)
    except Exception as exc:
        raise ValueError(f"toy-world train: {checkpoint}: {load_failure(exc)}") from None
    stored = state.get("settings") if isinstance(state, dict) else None
    if isinstance(stored, dict):
        stored = {k: v for k, v in stored.items() if k != "segmenter"}
    if stored != config.checkpoint_settings():
        raise ValueError(
            f"toy-world train: {checkpoint} was written with other settings (seed, sizes or steps); "
            "rerun without --resume to start again"
        )
    return state


def _train(out: Path, config: ToyTrainConfig, resume: bool, report: Callable[[str], None]) -> dict:
    from diffusers import DDPMScheduler

    work, checkpoint = _work_folder(out, resume)
    started = time.perf_counter()
    run = _Run(config, work)
    if resume:
        run.load(_read_checkpoint(checkpoint, config))
        report(
            f"resumed at VAE step {len(run.losses['vae'])}, CLIP step {len(run.losses['clip'])}, "
            f"UNet step {len(run.losses['unet'])}"
        )
    world = ToyWorld(config.world)
    report(
        f"world: crown margin {world.margin * 100:.2f} cm (the hat's thickness); rendering {config.images} images"
    )
    t0 = time.perf_counter()
    pool, alphas, captions = _render_pool(world, config, report)
    image_seconds = (time.perf_counter() - t0) / len(pool)

    def phase(name: str, total: int, step: Callable[[], float]) -> None:
        """Steps of one phase from where its losses end to ``total``: logged, checkpointed."""
        for done in range(len(run.losses[name]) + 1, total + 1):
            run.losses[name].append(step())
            if done % config.log_every == 0 or done == total:
                recent = run.losses[name][-config.log_every :]
                report(
                    f"{name} step {done}/{total} loss {sum(recent) / len(recent):.4f} "
                    f"({run.elapsed + time.perf_counter() - started:.0f} s)"
                )
            if done % config.checkpoint_every == 0:
                _save_checkpoint(checkpoint, run, started)

    run.vae.train()
    phase("vae", config.vae_steps, lambda: _vae_step(run, pool))
    run.vae.eval().requires_grad_(False)
    means, stds = _encode_pool(run.vae, pool)
    if not run.losses["clip"] and not run.losses["unet"]:  # SD's rule, once, from the trained VAE
        run.vae.register_to_config(scaling_factor=float(1.0 / means.std().clamp(min=1e-6)))
        _save_checkpoint(checkpoint, run, started)
    report(f"latent scaling factor {run.vae.config.scaling_factor:.5f} (1 / std of the latents)")

    tok = run.tokenizer
    tokens = tok(
        captions,
        padding="max_length",
        max_length=tok.model_max_length,
        truncation=True,
        return_tensors="pt",
    )
    keys = attribute_keys(captions)
    run.clip.train()
    phase(
        "clip",
        config.clip_steps,
        lambda: _clip_step(run, pool, alphas, tokens.input_ids, tokens.attention_mask, keys),
    )
    run.clip.eval()

    text_encoder = text_encoder_of(run.clip)
    empty_ids = tok(
        [""], padding="max_length", max_length=tok.model_max_length, return_tensors="pt"
    ).input_ids
    with torch.no_grad():  # frozen: every caption's hidden states once
        hidden = torch.cat(
            [text_encoder(tokens.input_ids[i : i + 256])[0] for i in range(0, len(captions), 256)]
        )
        empty = text_encoder(empty_ids)[0]
    scheduler = build_scheduler()
    noise_scheduler = DDPMScheduler.from_config(scheduler.config)
    run.unet.train()
    phase(
        "unet",
        config.unet_steps,
        lambda: _unet_step(run, means, stds, hidden, empty, noise_scheduler),
    )
    run.unet.eval()

    segmenter, segmenter_summary = train_segmenter(run.vae, config.segmenter, config.world, report)

    wall = run.elapsed + time.perf_counter() - started
    summary = {
        "settings": config.settings(),
        "crown_margin_m": world.margin,
        "seconds_per_image": image_seconds,
        "wall_seconds": wall,
        "scaling_factor": float(run.vae.config.scaling_factor),
        "parameters": {
            "vae": parameter_count(run.vae),
            "unet": parameter_count(run.unet),
            "clip": parameter_count(run.clip),
        },
        "losses": run.losses,
        "segmenter": {k: v for k, v in segmenter_summary.items() if k != "losses"},
    }
    save_pipeline(
        out,
        run.vae,
        text_encoder,
        run.tokenizer,
        run.unet,
        scheduler,
        extra_files={MARKER: json.dumps(summary, indent=1), **evaluation_files()},
        clip=(run.clip, run.clip_processor),
    )
    save_segmenter(out, segmenter, segmenter_summary)
    summary["megabytes"] = folder_megabytes(out)
    _clean_work_folder(work)
    report(f"wrote {out} ({summary['megabytes']['total']:.1f} MB, {wall:.0f} s)")
    return summary


def evaluation_files() -> dict[str, str]:
    """The world folder's scoring hint (``guidance.loading.EVALUATION_FILE``: the world's CLIP
    and its candidate prompts, which ``diffhead evaluate`` then finds by itself) and the
    candidate list it names: every colour combination's prompt (``measure.candidates``)."""
    from ..guidance.loading import EVALUATION_FILE
    from .measure import candidates

    hint = {"clip": "clip", "candidates": CANDIDATES_FILE}
    return {
        EVALUATION_FILE: json.dumps(hint, indent=1) + "\n",
        CANDIDATES_FILE: "\n".join(candidates()) + "\n",
    }


def first_last(losses: list[float], n: int = 5) -> tuple[float, float]:
    """Mean of the first and the last ``n`` losses (a curve's start and end)."""
    if not losses:
        return math.nan, math.nan
    n = min(n, len(losses))
    return sum(losses[:n]) / n, sum(losses[-n:]) / n


def main_train(args) -> int:
    """The CLI's ``toy-world train`` (parsed flags in ``args``)."""
    changes = {"seed": args.seed, "threads": args.threads, **WORLD_SIZES[args.world]}
    if args.images is not None:
        changes["images"] = args.images
    config = (
        ToyTrainConfig.for_minutes(args.minutes, **changes)
        if args.minutes is not None
        else ToyTrainConfig(**changes)
    )
    if args.vae_steps is not None:
        config.vae_steps = args.vae_steps
    if args.unet_steps is not None:
        config.unet_steps = args.unet_steps
    if args.clip_steps is not None:
        config.clip_steps = args.clip_steps
    if args.segmenter_steps is not None:
        config.segmenter.steps = args.segmenter_steps
    if args.segmenter_images is not None:
        config.segmenter.images = args.segmenter_images
        config.segmenter.validation_images = min(
            config.segmenter.validation_images, args.segmenter_images
        )
    config.__post_init__()
    summary = train(args.dir, config, resume=args.resume, overwrite=args.overwrite)
    for phase in ("vae", "unet", "clip"):
        first, last = first_last(summary["losses"][phase])
        print(
            f"{phase} loss {first:.4f} -> {last:.4f} over {len(summary['losses'][phase])} steps",
            file=sys.stderr,
        )
    return 0


def folder_world(folder: Path) -> WorldConfig:
    """The world a ``toy-world train`` output was trained on (its ``toy_world.json``)."""
    settings = json.loads((Path(folder) / MARKER).read_text()).get("settings", {})
    world = settings.get("world", {})
    return WorldConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in world.items()})


def main_segmenter(args) -> int:
    """The CLI's ``toy-world segmenter DIR``: the segmenter phase alone, on the VAE of a finished
    model folder ``DIR`` (an earlier ``toy-world train`` output), into ``DIR/segmenter``."""
    from diffusers import AutoencoderKL

    from .segmenter import SEGMENTER_FOLDER

    out = Path(args.dir)
    if not (out / MARKER).is_file() or not (out / "vae").is_dir():
        raise ValueError(
            f"toy-world segmenter: {out} is not a toy-world model folder (no {MARKER} and vae/ in it)"
        )
    if (out / SEGMENTER_FOLDER).exists() and not args.overwrite:
        raise FileExistsError(
            f"toy-world segmenter: {out / SEGMENTER_FOLDER} exists; pass --overwrite to replace it"
        )
    recorded = json.loads((out / MARKER).read_text()).get("settings", {}).get("segmenter", {})
    config = SegmenterTrainConfig(
        seed=args.seed, threads=args.threads, input_size=recorded.get("input_size")
    )
    if args.steps is not None:
        config.steps = args.steps
    if args.images is not None:
        config.images = args.images
    config.__post_init__()
    vae = AutoencoderKL.from_pretrained(out / "vae")
    model, summary = train_segmenter(vae, config, folder_world(out))
    save_segmenter(out, model, summary)
    # the folder's summary then reads as `toy-world train` writes it with this phase at its end
    from ..atomic import atomic_write

    folder_summary = json.loads((out / MARKER).read_text())
    folder_summary["settings"]["segmenter"] = config.settings()
    folder_summary["segmenter"] = {k: v for k, v in summary.items() if k != "losses"}
    with atomic_write(out / MARKER, "w") as fh:
        json.dump(folder_summary, fh, indent=1)
    first, last = first_last(summary["losses"])
    print(
        f"segmenter loss {first:.4f} -> {last:.4f} over {len(summary['losses'])} steps; "
        f"held-out IoU {summary['validation']['iou']:.3f}",
        file=sys.stderr,
    )
    return 0
