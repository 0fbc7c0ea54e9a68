"""The world's models: Stable Diffusion's classes and layout, sized for 128 px images.

- ``AutoencoderKL`` with four blocks (SD's 8x downsampling: 128 px <-> 16 x 16 x 4 latents);
  its ``scaling_factor`` is SD's rule, 1 / std of the latents over the training images
  (SD's 0.18215 was found the same way), measured after the VAE is trained;
- ``UNet2DConditionModel`` with cross-attention in its two upper levels;
- a ``CLIPModel`` (ViT vision tower, text tower) trained contrastively on the world's renders
  and captions, for ``diffhead evaluate``; its text tower, frozen, is the pipeline's
  ``CLIPTextModel``, as SD's text encoder is OpenAI CLIP's (:func:`text_encoder_of`);
- a real byte-level BPE ``CLIPTokenizer`` in which every word of the world's captions (and
  the view suffixes of the training loop) is one token, built here from the word list (no
  download);
- SD 1.5's scheduler: ``PNDMScheduler`` with SD's config (scaled-linear betas
  0.00085..0.012 over 1,000 steps, ``skip_prk_steps``, ``steps_offset`` 1), the same
  ``alphas_cumprod`` the guidance's ``DDPMScheduler`` reads from it.

:func:`save_pipeline` writes them with ``save_pretrained`` as one Stable Diffusion pipeline
folder (safetensors), which ``--model DIR`` and ``StableDiffusionPipeline.from_pretrained``
load as they load a hub id's download.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path

import torch

from .attributes import WORLD_WORDS

__all__ = [
    "ModelsConfig",
    "build_tokenizer",
    "build_vae",
    "build_unet",
    "text_encoder_of",
    "build_scheduler",
    "build_clip",
    "save_clip",
    "save_pipeline",
    "replace_folder",
    "TOKENIZER_WORDS",
]

#: words the tokenizer keeps whole: the captions' and the training loop's view suffixes (CLIP's
#: pre-tokenizer splits digits from letters, so "3d" is always "3" + "d": letters only here)
TOKENIZER_WORDS: tuple[str, ...] = tuple(
    sorted(w for w in set(WORLD_WORDS) | {"front", "side", "back", "view"} if w.isalpha())
)


@dataclasses.dataclass
class ModelsConfig:
    """Sizes of the world's models (the defaults are the shipped ones)."""

    image_size: int = 128
    vae_channels: tuple[int, ...] = (16, 32, 64, 64)
    vae_groups: int = 8
    unet_channels: tuple[int, ...] = (32, 64, 64)
    #: per UNet level, whether it has (self- and cross-) attention; SD's UNet has it at every
    #: level but the coarsest. The finer world leaves it out at 32 x 32 as well: self-attention
    #: over 1,024 latent pixels made a training step 6 times slower (4.6 s against 0.74 s at
    #: batch 16 on one thread, measured 2026-12-25)
    unet_attention: tuple[bool, ...] = (True, True, False)
    unet_groups: int = 16
    attention_head_dim: int = 8
    #: tokens per caption (the world's longest caption is 19 words)
    max_tokens: int = 32
    #: the CLIPModel: both towers' width and heads (the text tower's width is the UNet's
    #: cross-attention width), its text and vision layers; the vision tower sees
    #: ``clip_image_size`` px (its processor resizes the renders) in patches of ``clip_patch`` px
    clip_width: int = 64
    clip_heads: int = 4
    text_layers: int = 2
    clip_layers: int = 3
    clip_image_size: int = 64
    clip_patch: int = 8
    clip_projection: int = 64

    def __post_init__(self) -> None:
        self.vae_channels = tuple(self.vae_channels)
        self.unet_channels = tuple(self.unet_channels)
        self.unet_attention = tuple(bool(x) for x in self.unet_attention)
        if len(self.unet_attention) != len(self.unet_channels):
            raise ValueError(
                f"toy models: unet_attention needs one flag per UNet level "
                f"({len(self.unet_channels)}), got {self.unet_attention}"
            )
        if len(self.vae_channels) != 4:
            raise ValueError(
                f"toy models: vae_channels needs 4 blocks (SD's 8x downsampling), got {self.vae_channels}"
            )
        if self.image_size % 8:
            raise ValueError(
                f"toy models: image_size must be a multiple of 8, got {self.image_size}"
            )

    @property
    def latent_size(self) -> int:
        return self.image_size // 8


# -- the tokenizer ------------------------------------------------------------------------------
def _bpe_pieces(word: str, ranks: dict[tuple[str, str], int]) -> list[str]:
    """CLIP's BPE of one lower-case word (as ``CLIPTokenizer.bpe``): the lowest-ranked pair first."""
    pieces = list(word[:-1]) + [word[-1] + "</w>"]
    while len(pieces) > 1:
        pairs = [
            (ranks.get((a, b), 1 << 30), i) for i, (a, b) in enumerate(zip(pieces, pieces[1:]))
        ]
        rank, i = min(pairs)
        if rank == 1 << 30:
            break
        pieces = pieces[:i] + [pieces[i] + pieces[i + 1]] + pieces[i + 2 :]
    return pieces


def world_merges(words=TOKENIZER_WORDS) -> list[tuple[str, str]]:
    """BPE merges under which every word of ``words`` is one token.

    Each word gets a left-to-right chain of merges; where another word's merges win first
    and leave it in pieces, merges joining those pieces are appended (a later merge never
    changes a word already whole: its path met a lower-ranked merge at every step)."""
    merges: list[tuple[str, str]] = []
    ranks: dict[tuple[str, str], int] = {}

    def add(pair):
        if pair not in ranks:
            ranks[pair] = len(merges)
            merges.append(pair)

    for word in words:
        pieces = list(word[:-1]) + [word[-1] + "</w>"]
        joined = pieces[0]
        for piece in pieces[1:]:
            add((joined, piece))
            joined += piece
    for _ in range(len(words) + 1):  # each pass makes at least one more word whole
        broken = [w for w in words if len(_bpe_pieces(w, ranks)) > 1]
        if not broken:
            return merges
        for word in broken:
            pieces = _bpe_pieces(word, ranks)
            joined = pieces[0]
            for piece in pieces[1:]:
                add((joined, piece))
                joined += piece
    raise RuntimeError("world_merges: some words stay in pieces")  # not reached: see the docstring


def build_tokenizer(folder: str | os.PathLike, max_tokens: int = 32):
    """A CLIP byte-level BPE tokenizer written to ``folder`` (``vocab.json``, ``merges.txt``):
    the 256 byte symbols (alone and word-final), every merge's result, and the special tokens."""
    from transformers import CLIPTokenizer

    from ..guidance.offline_models import _bytes_to_unicode

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    chars = list(_bytes_to_unicode().values())
    merges = world_merges()
    tokens = (
        chars
        + [c + "</w>" for c in chars]
        + [a + b for a, b in merges]
        + ["<|startoftext|>", "<|endoftext|>"]
    )
    vocab = {tok: i for i, tok in enumerate(dict.fromkeys(tokens))}
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text(
        "#version: 0.2\n" + "\n".join(f"{a} {b}" for a, b in merges) + "\n"
    )
    tokenizer = CLIPTokenizer(
        str(folder / "vocab.json"),
        str(folder / "merges.txt"),
        model_max_length=max_tokens,
        pad_token="<|endoftext|>",
    )
    tokenizer.save_pretrained(folder)
    return tokenizer


# -- the models ---------------------------------------------------------------------------------
def build_vae(config: ModelsConfig, scaling_factor: float = 0.18215):
    from diffusers import AutoencoderKL

    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        layers_per_block=1,
        norm_num_groups=config.vae_groups,
        block_out_channels=config.vae_channels,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        sample_size=config.image_size,
        scaling_factor=scaling_factor,
    )


def build_unet(config: ModelsConfig):
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(
        sample_size=config.latent_size,
        in_channels=4,
        out_channels=4,
        layers_per_block=1,
        block_out_channels=config.unet_channels,
        down_block_types=tuple(
            "CrossAttnDownBlock2D" if a else "DownBlock2D" for a in config.unet_attention
        ),
        up_block_types=tuple(
            "CrossAttnUpBlock2D" if a else "UpBlock2D" for a in reversed(config.unet_attention)
        ),
        cross_attention_dim=config.clip_width,
        attention_head_dim=config.attention_head_dim,
        norm_num_groups=config.unet_groups,
    )


def text_encoder_of(clip):
    """The ``CLIPTextModel`` of a ``CLIPModel``'s text tower (its weights copied; SD reads
    the tower's last hidden states, not the projection), frozen and in eval mode."""
    from transformers import CLIPTextModel

    encoder = CLIPTextModel(clip.config.text_config)
    # transformers 5: CLIPModel.text_model is a CLIPTextModel; 4.x: the CLIPTextTransformer
    # that a CLIPTextModel holds as its own .text_model
    target = encoder.text_model if hasattr(encoder, "text_model") else encoder
    target.load_state_dict(clip.text_model.state_dict())
    return encoder.eval().requires_grad_(False)


def build_clip(config: ModelsConfig, tokenizer):
    """A ``CLIPModel`` (a ViT vision tower and a text tower over the world's tokenizer) and its
    ``CLIPProcessor`` (resize and centre crop to ``clip_image_size``, CLIP's normalisation)."""
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    text = dict(
        vocab_size=len(tokenizer),
        hidden_size=config.clip_width,
        intermediate_size=2 * config.clip_width,
        num_hidden_layers=config.text_layers,
        num_attention_heads=config.clip_heads,
        max_position_embeddings=config.max_tokens,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )
    vision = dict(
        hidden_size=config.clip_width,
        intermediate_size=2 * config.clip_width,
        num_hidden_layers=config.clip_layers,
        num_attention_heads=config.clip_heads,
        image_size=config.clip_image_size,
        patch_size=config.clip_patch,
    )
    model = CLIPModel(
        CLIPConfig(text_config=text, vision_config=vision, projection_dim=config.clip_projection)
    )
    size = config.clip_image_size
    processor = CLIPProcessor(
        image_processor=CLIPImageProcessor(
            size={"shortest_edge": size}, crop_size={"height": size, "width": size}
        ),
        tokenizer=tokenizer,
    )
    return model, processor


def save_clip(folder: str | os.PathLike, model, processor) -> Path:
    """``save_pretrained`` of the CLIP model and its processor into ``folder`` (safetensors)."""
    folder = Path(folder)
    model.save_pretrained(folder, safe_serialization=True)
    processor.save_pretrained(folder)
    return folder


def build_scheduler():
    """SD 1.5's ``scheduler/scheduler_config.json`` (``stable-diffusion-v1-5``)."""
    from diffusers import PNDMScheduler

    return PNDMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        num_train_timesteps=1000,
        skip_prk_steps=True,
        set_alpha_to_one=False,
        steps_offset=1,
        prediction_type="epsilon",
    )


def replace_folder(staged: Path, target: Path) -> None:
    """Move the complete folder ``staged`` to ``target``, replacing what was there in one
    rename each (a reader sees the old folder or the new one, never a half-written one). What
    the old ``target`` holds under a name the new one does not have is the user's: it is moved
    into the new one before the old one is deleted, so only the names this writer writes are
    replaced (a process killed half way leaves the rest in ``.NAME.old-PID``, never deleted)."""
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        os.replace(target, old)
    os.replace(staged, target)
    if old is not None:
        for name in sorted(set(os.listdir(old)) - set(os.listdir(target))):
            os.replace(old / name, target / name)
        shutil.rmtree(old, ignore_errors=True)


def save_pipeline(
    folder: str | os.PathLike,
    vae,
    text_encoder,
    tokenizer,
    unet,
    scheduler=None,
    extra_files: dict[str, str] | None = None,
    clip=None,
) -> Path:
    """Write a Stable Diffusion pipeline folder (safetensors) atomically: staged beside
    ``folder`` and renamed into place. ``extra_files``: name -> text written into it too;
    ``clip``: ``(model, processor)`` written to its ``clip`` subfolder (the pipeline's
    ``model_index.json`` does not name it, so loading the pipeline ignores it)."""
    from diffusers import StableDiffusionPipeline

    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    staged = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}.", suffix=".tmp"))
    try:
        pipe = StableDiffusionPipeline(
            vae=vae,
            text_encoder=text_encoder,
            tokenizer=tokenizer,
            unet=unet,
            scheduler=scheduler or build_scheduler(),
            safety_checker=None,
            feature_extractor=None,
            requires_safety_checker=False,
        )
        pipe.save_pretrained(staged, safe_serialization=True)
        if clip is not None:
            save_clip(staged / "clip", *clip)
        for name, text in (extra_files or {}).items():
            (staged / name).write_text(text)
        os.chmod(staged, 0o777 & ~_umask())
        replace_folder(staged, folder)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return folder


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def folder_megabytes(folder: str | os.PathLike) -> dict[str, float]:
    """MB (10^6 bytes) of each component's weight files in a pipeline folder, and the total."""
    folder = Path(folder)
    sizes = {}
    for sub in ("vae", "unet", "text_encoder", "clip"):
        sizes[sub] = sum(p.stat().st_size for p in (folder / sub).glob("*.safetensors")) / 1e6
    sizes["total"] = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6
    return sizes


def parameter_count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def world_vocabulary(model_dir: str | os.PathLike) -> set[str] | None:
    """The words the world's tokenizer knows as words (one token each), read from a toy-world
    model folder's ``tokenizer/tokenizer.json``; None for a folder that is not the world's (no
    ``toy_world.json``: real models get no check)."""
    folder = Path(model_dir)
    if not (folder / "toy_world.json").is_file():
        return None
    try:
        vocab = json.loads((folder / "tokenizer" / "tokenizer.json").read_text())["model"]["vocab"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # an unreadable tokenizer is the model loader's to name
    words = {token[: -len("</w>")] for token in vocab if token.endswith("</w>")}
    # a byte-level BPE also holds every single letter as a word-final piece: not words
    return {w for w in words if w.isalpha() and w.islower() and (len(w) > 1 or w == "a")}


def unknown_words(prompt: str, vocabulary: set[str]) -> list[str]:
    """The prompt's words (letters only, lower case, in order, once each) not in ``vocabulary``."""
    import re

    return [w for w in dict.fromkeys(re.findall(r"[a-z]+", prompt.lower())) if w not in vocabulary]
