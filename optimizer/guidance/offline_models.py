"""Tiny random-weight models of the real architectures, for running everything offline.

``write_offline_models(DIR)`` writes, each with ``save_pretrained`` so that the same loading
code a user's hub id or folder goes through loads them:

- ``DIR/sd``: a Stable Diffusion pipeline folder (``model_index.json``, ``unet/``, ``vae/``,
  ``text_encoder/``, ``tokenizer/``, ``scheduler/``): a 2-level ``UNet2DConditionModel``, an
  ``AutoencoderKL`` with SD's 8x downsampling and latent scale 0.18215, a 2-layer
  ``CLIPTextModel`` and a real byte-level BPE ``CLIPTokenizer`` with a small vocabulary;
  ``StableDiffusionPipeline.from_pretrained(DIR/sd)`` loads it.
- ``DIR/sam``: a ``SamModel`` (ViT image encoder, prompt encoder, mask decoder) for 128 px
  inputs, and its ``SamProcessor``.
- ``DIR/clip``: a ``CLIPModel`` (text and vision towers) and its ``CLIPProcessor``.
- ``DIR/taesd``: an ``AutoencoderTiny`` with TAESD's architecture (``madebyollin/taesd``,
  2.4M parameters: small enough to write at full size), the optional fast shading encoder.

They produce noise, not pictures: they exist to exercise the real code paths and to time
them. The sizes are kept small so the whole set builds in seconds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

__all__ = [
    "write_offline_models",
    "write_tiny_tokenizer",
    "write_tiny_stable_diffusion",
    "write_tiny_sam",
    "write_tiny_clip",
    "write_tiny_autoencoder",
    "sd15_unet",
    "sd_alphas_cumprod",
    "write_random_stable_diffusion",
    "write_random_sam",
]

# A few merges of common English pieces, so that prompts tokenise into more than single bytes
_MERGES = [
    "t h",
    "th e</w>",
    "o f</w>",
    "f a",
    "fa c",
    "fac e</w>",
    "p h",
    "ph o",
    "pho t",
    "phot o</w>",
    "w i",
    "wi z",
    "z a",
    "r d</w>",
    "h a",
    "ha t</w>",
    "i n",
    "in g</w>",
    "e r</w>",
]


def _bytes_to_unicode() -> dict[int, str]:
    # the byte <-> printable character table of GPT-2 / CLIP byte-level BPE
    bs = (
        list(range(ord("!"), ord("~") + 1))
        + list(range(ord("¡"), ord("¬") + 1))
        + list(range(ord("®"), ord("ÿ") + 1))
    )
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, (chr(c) for c in cs)))


def write_tiny_tokenizer(folder: str | os.PathLike):
    """A real CLIP byte-level BPE tokenizer (``vocab.json`` + ``merges.txt``), 530 tokens."""
    from transformers import CLIPTokenizer

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    chars = list(_bytes_to_unicode().values())
    tokens = chars + [c + "</w>" for c in chars]
    for merge in _MERGES:
        tokens.append(merge.replace(" ", ""))
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    vocab = {tok: i for i, tok in enumerate(dict.fromkeys(tokens))}
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(_MERGES) + "\n")
    tokenizer = CLIPTokenizer(
        str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=77
    )
    tokenizer.save_pretrained(folder)
    return tokenizer


def _tiny_text_config(tokenizer) -> dict:
    """A 2-layer CLIP text tower sized to the tiny tokenizer (shared by the SD and CLIP models)."""
    return dict(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=77,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
        pad_token_id=tokenizer.pad_token_id,
    )


def write_tiny_stable_diffusion(folder: str | os.PathLike, seed: int = 0) -> Path:
    from diffusers import (
        AutoencoderKL,
        DDPMScheduler,
        StableDiffusionPipeline,
        UNet2DConditionModel,
    )
    from transformers import CLIPTextConfig, CLIPTextModel

    folder = Path(folder)
    torch.manual_seed(seed)
    tokenizer = write_tiny_tokenizer(folder / "_tokenizer_build")
    unet = UNet2DConditionModel(
        sample_size=64,
        in_channels=4,
        out_channels=4,
        layers_per_block=1,
        block_out_channels=(16, 32),
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=32,
        attention_head_dim=4,
        norm_num_groups=8,
    )
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        layers_per_block=1,
        norm_num_groups=4,
        block_out_channels=(8, 8, 16, 16),
        scaling_factor=0.18215,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        sample_size=512,
    )
    text_encoder = CLIPTextModel(CLIPTextConfig(**_tiny_text_config(tokenizer)))
    scheduler = DDPMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        num_train_timesteps=1000,
        clip_sample=False,
        prediction_type="epsilon",
        steps_offset=1,
    )
    pipe = StableDiffusionPipeline(
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=unet,
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    )
    pipe.save_pretrained(folder)
    _remove_tree(folder / "_tokenizer_build")
    return folder


def sd15_unet(dtype: torch.dtype = torch.float32):
    """A random-weight UNet of Stable Diffusion 1.5's architecture (860M parameters): the real
    model's speed and memory without its weights (the sizes of the checkpoint's
    ``unet/config.json``, ``stable-diffusion-v1-5/stable-diffusion-v1-5``)."""
    from diffusers import UNet2DConditionModel

    unet = UNet2DConditionModel(
        sample_size=64,
        in_channels=4,
        out_channels=4,
        layers_per_block=2,
        block_out_channels=(320, 640, 1280, 1280),
        cross_attention_dim=768,
        attention_head_dim=8,
        down_block_types=(
            "CrossAttnDownBlock2D",
            "CrossAttnDownBlock2D",
            "CrossAttnDownBlock2D",
            "DownBlock2D",
        ),
        up_block_types=(
            "UpBlock2D",
            "CrossAttnUpBlock2D",
            "CrossAttnUpBlock2D",
            "CrossAttnUpBlock2D",
        ),
    )
    return unet if dtype == torch.float32 else unet.to(dtype)


def write_random_stable_diffusion(folder: str | os.PathLike, seed: int = 0) -> Path:
    """A Stable Diffusion 1.5-sized pipeline folder with random weights (UNet 860M, the SD VAE,
    a CLIP ViT-L/14-sized 12-layer text tower; the tiny tokenizer): the real model's speed and
    memory through the real loading path, for ``diffhead bench --size sd15``. Saved in fp16."""
    from diffusers import AutoencoderKL, DDPMScheduler, StableDiffusionPipeline
    from transformers import CLIPTextConfig, CLIPTextModel

    folder = Path(folder)
    torch.manual_seed(seed)
    tokenizer = write_tiny_tokenizer(folder / "_tokenizer_build")
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        layers_per_block=2,
        norm_num_groups=32,
        block_out_channels=(128, 256, 512, 512),
        scaling_factor=0.18215,
        sample_size=512,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
    )
    text = {
        **_tiny_text_config(tokenizer),
        "hidden_size": 768,
        "intermediate_size": 3072,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
    }
    text_encoder = CLIPTextModel(CLIPTextConfig(**text))
    scheduler = DDPMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        num_train_timesteps=1000,
        clip_sample=False,
        prediction_type="epsilon",
        steps_offset=1,
    )
    pipe = StableDiffusionPipeline(
        vae=vae,
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=sd15_unet(),
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        requires_safety_checker=False,
    ).to(torch.float16)
    pipe.save_pretrained(folder)
    _remove_tree(folder / "_tokenizer_build")
    return folder


def write_random_sam(folder: str | os.PathLike, seed: int = 0, vision: str = "vit-h") -> Path:
    """``SamModel`` of ``facebook/sam-vit-huge``'s architecture (the segmenter's default: a
    ViT-H image encoder, 32 layers of width 1280, 1024 px inputs; ``vision="vit-b"``:
    transformers' default configuration, ``facebook/sam-vit-base``), random weights saved in
    float16, and its processor."""
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor
    from transformers.models.sam.configuration_sam import SamVisionConfig

    folder = Path(folder)
    torch.manual_seed(seed)
    if vision == "vit-h":
        config = SamConfig(
            vision_config=SamVisionConfig(
                hidden_size=1280,
                num_hidden_layers=32,
                num_attention_heads=16,
                global_attn_indexes=[7, 15, 23, 31],
                mlp_dim=5120,
            )
        )
    elif vision == "vit-b":
        config = SamConfig()
    else:
        raise ValueError(f"vision must be vit-h or vit-b, got {vision!r}")
    SamModel(config).to(torch.float16).save_pretrained(folder)
    SamProcessor(SamImageProcessor()).save_pretrained(folder)
    return folder


def sd_alphas_cumprod() -> torch.Tensor:
    """``alphas_cumprod`` of SD's training schedule (scaled linear betas 0.00085..0.012, 1000 steps)."""
    betas = torch.linspace(0.00085**0.5, 0.012**0.5, 1000, dtype=torch.float64) ** 2
    return torch.cumprod(1 - betas, 0).float()


def write_tiny_sam(folder: str | os.PathLike, seed: int = 0) -> Path:
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    folder = Path(folder)
    torch.manual_seed(seed)
    size, patch = 128, 16
    config = SamConfig(
        vision_config=dict(
            hidden_size=32,
            output_channels=32,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=size,
            patch_size=patch,
            window_size=4,
            global_attn_indexes=[1],
            num_pos_feats=16,
            mlp_dim=64,
        ),
        prompt_encoder_config=dict(
            hidden_size=32, image_size=size, patch_size=patch, mask_input_channels=4
        ),
        mask_decoder_config=dict(
            hidden_size=32,
            mlp_dim=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            iou_head_hidden_dim=32,
        ),
    )
    model = SamModel(config)
    processor = SamProcessor(
        SamImageProcessor(
            size={"longest_edge": size},
            pad_size={"height": size, "width": size},
            mask_size={"longest_edge": size // 4},
            mask_pad_size={"height": size // 4, "width": size // 4},
        )
    )
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    return folder


def write_tiny_clip(folder: str | os.PathLike, seed: int = 0) -> Path:
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    folder = Path(folder)
    torch.manual_seed(seed)
    tokenizer = write_tiny_tokenizer(folder / "_tokenizer_build")
    config = CLIPConfig(
        text_config=_tiny_text_config(tokenizer),
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=4,
            image_size=64,
            patch_size=8,
        ),
        projection_dim=16,
    )
    model = CLIPModel(config)
    processor = CLIPProcessor(
        image_processor=CLIPImageProcessor(
            size={"shortest_edge": 64}, crop_size={"height": 64, "width": 64}
        ),
        tokenizer=tokenizer,
    )
    model.save_pretrained(folder)
    processor.save_pretrained(folder)
    _remove_tree(folder / "_tokenizer_build")
    return folder


def _remove_tree(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def write_tiny_autoencoder(folder: str | os.PathLike, seed: int = 0) -> Path:
    """``AutoencoderTiny`` with diffusers' default configuration, TAESD's architecture (the
    distilled SD 1.x latent encoder and decoder of ``madebyollin/taesd``), random weights."""
    from diffusers import AutoencoderTiny

    folder = Path(folder)
    torch.manual_seed(seed)
    AutoencoderTiny().save_pretrained(folder)
    return folder


def write_tiny_controlnet(folder: str | os.PathLike, seed: int = 0) -> Path:
    """A random-weight ``ControlNetModel`` matching :func:`write_tiny_stable_diffusion`'s UNet
    (the real architecture, its conditioning embedding taking 512 x 512 RGB to the 64 x 64
    latent grid), saved with ``save_pretrained``. ControlNets start with zero convolutions (the
    conditioning embedding's last one and the residual outputs); these are random here, so that
    the conditioning image reaches the UNet as a trained ControlNet's does."""
    from diffusers import ControlNetModel

    folder = Path(folder)
    torch.manual_seed(seed)
    model = ControlNetModel(
        in_channels=4,
        conditioning_channels=3,
        layers_per_block=1,
        block_out_channels=(16, 32),
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        cross_attention_dim=32,
        attention_head_dim=4,
        norm_num_groups=8,
        conditioning_embedding_out_channels=(8, 16, 16, 16),
    )
    with torch.no_grad():
        for block in [
            *model.controlnet_down_blocks,
            model.controlnet_mid_block,
            model.controlnet_cond_embedding.conv_out,
        ]:
            block.weight.normal_(0.0, 0.2)
    model.save_pretrained(folder)
    return folder


def write_offline_models(folder: str | os.PathLike) -> dict[str, Path]:
    folder = Path(folder)
    return {
        "sd": write_tiny_stable_diffusion(folder / "sd"),
        "sam": write_tiny_sam(folder / "sam"),
        "clip": write_tiny_clip(folder / "clip"),
        "taesd": write_tiny_autoencoder(folder / "taesd"),
        "controlnet": write_tiny_controlnet(folder / "controlnet"),
    }
