"""The world's models (issue 25): the tokenizer covers the captions, a short training run from
the training command's own code learns, and its folder loads through the real loading path
(the guidance's, as for a hub id) and samples with ``StableDiffusionPipeline``.

The run here is the real training code at small sizes (a few seconds a step on this shared
CPU at the shipped sizes would not fit the test budget); the shipped sizes are checked for
their layout and size without training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from optimizer.toy_world.attributes import caption, draw_attributes
from optimizer.toy_world.fit_models import MARKER, WORK_MARKER, ToyTrainConfig, first_last, train
from optimizer.toy_world.models import (
    TOKENIZER_WORDS,
    ModelsConfig,
    build_clip,
    build_scheduler,
    build_tokenizer,
    build_unet,
    build_vae,
    folder_megabytes,
    save_pipeline,
    text_encoder_of,
)
from optimizer.toy_world.segmenter import SegmenterTrainConfig
from optimizer.toy_world.world import WorldConfig

SMALL = dict(
    vae_channels=(8, 8, 16, 16),
    vae_groups=4,
    unet_channels=(16, 32, 32),
    unet_groups=8,
    attention_head_dim=4,
    clip_width=32,
    clip_heads=2,
    text_layers=1,
    clip_layers=1,
)


def small_config(seed=0, vae_steps=60, unet_steps=30, images=24, clip_steps=30) -> ToyTrainConfig:
    return ToyTrainConfig(
        seed=seed,
        images=images,
        vae_steps=vae_steps,
        unet_steps=unet_steps,
        clip_steps=clip_steps,
        vae_batch=4,
        unet_batch=8,
        clip_batch=16,
        vae_lr=3e-3,
        unet_lr=2e-3,
        log_every=10,
        checkpoint_every=10,
        models=ModelsConfig(**SMALL),
        world=WorldConfig(),
        segmenter=SegmenterTrainConfig(
            images=16, validation_images=8, steps=12, batch=4, channels=(8, 16), log_every=4
        ),
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy") / "sd"
    lines = []
    summary = train(out, small_config(), report=lines.append)
    return out, summary, lines


def test_every_caption_word_is_one_token(tmp_path):
    tokenizer = build_tokenizer(tmp_path / "tok")
    for word in TOKENIZER_WORDS:
        assert len(tokenizer.tokenize(word)) == 1, word
    rng = np.random.default_rng(0)
    for _ in range(200):
        text = caption(draw_attributes(rng), rng)
        ids = tokenizer(text).input_ids
        assert len(ids) <= tokenizer.model_max_length, text  # never truncated
        assert tokenizer.decode(ids, skip_special_tokens=True).strip() == text


def test_a_short_training_run_learns(trained):
    out, summary, lines = trained
    for phase in ("vae", "unet", "clip"):
        first, last = first_last(summary["losses"][phase])
        assert last < 0.85 * first, (phase, first, last)
    assert any(line.startswith("vae step 10/60 loss") for line in lines)
    assert any(line.startswith("unet step 30/30 loss") for line in lines)
    assert any(line.startswith("clip step 30/30 loss") for line in lines)
    assert (out / MARKER).is_file() and not out.with_name(out.name + ".train").exists()
    assert (out / "clip" / "model.safetensors").is_file()
    assert json.loads((out / MARKER).read_text())["losses"] == summary["losses"]
    # the segmenter phase: its loss falls, and it loads as segment.kind = "unet" loads one
    seg = json.loads((out / "segmenter" / "segmenter.json").read_text())
    first, last = first_last(seg["losses"], 3)
    assert last < first, (first, last)
    assert any(line.startswith("segmenter step 12/12 loss") for line in lines)
    from optimizer.guidance import SegmenterConfig, UNetSegmenter

    segmenter = UNetSegmenter(SegmenterConfig(kind="unet", model=str(out / "segmenter")))
    assert segmenter.probabilities(torch.rand(1, 3, 128, 128)).shape == (1, 128, 128)
    # SD's latent scaling: the scaled latents of the training images have unit std
    assert 0.01 < summary["scaling_factor"] < 100


def test_the_folder_loads_through_the_guidance_path_and_samples(trained):
    from diffusers import StableDiffusionPipeline

    from optimizer.guidance import GuidanceConfig, StableDiffusionGuidance

    out, _, _ = trained
    guidance = StableDiffusionGuidance(
        GuidanceConfig(model=str(out))
    )  # check_model_folder + from_pretrained
    torch.manual_seed(0)
    z = torch.randn(2, 4, 16, 16)
    grad = guidance.gradient(
        z, "a blue person wearing a hat", torch.tensor([100, 700]), torch.randn_like(z)
    )
    assert grad.shape == z.shape and torch.isfinite(grad).all() and grad.abs().sum() > 0
    rgb = guidance.decode(z[:1])
    assert rgb.shape == (1, 3, 128, 128)
    pipe = StableDiffusionPipeline.from_pretrained(out)
    image = pipe(
        "a photo of the face of a blue person wearing a hat",
        num_inference_steps=3,
        output_type="np",
        generator=torch.Generator().manual_seed(0),
    ).images
    assert image.shape == (1, 128, 128, 3) and np.isfinite(image).all()
    assert type(pipe.scheduler).__name__ == "PNDMScheduler"
    # the CLIP model beside it loads as `diffhead evaluate --clip DIR/clip` loads one
    from optimizer.guidance.clip import ClipEmbedder

    clip = ClipEmbedder(str(out / "clip"))
    assert (
        clip.images(torch.rand(2, 3, 224, 224)).shape
        == clip.texts(["a blue person", "a red person"]).shape
    )
    # the pipeline's text encoder is that CLIP's text tower (SD's design), hidden state for hidden state
    ids = pipe.tokenizer(
        ["a photo of the face of a blue person"], padding="max_length", return_tensors="pt"
    ).input_ids
    with torch.no_grad():
        assert torch.equal(pipe.text_encoder(ids)[0], clip.model.text_model(ids)[0])


def test_training_is_determined_by_the_seed(tmp_path):
    runs = [
        train(
            tmp_path / name, small_config(seed, 3, 3, images=8, clip_steps=3), report=lambda _: None
        )
        for name, seed in (("a", 0), ("b", 0), ("c", 1))
    ]
    assert runs[0]["losses"] == runs[1]["losses"]
    assert runs[0]["losses"] != runs[2]["losses"]
    a, b = (
        (tmp_path / n / "unet" / "diffusion_pytorch_model.safetensors").read_bytes()
        for n in ("a", "b")
    )
    assert a == b


def test_the_shipped_sizes_fit_the_budget(tmp_path):
    config = ModelsConfig()
    tokenizer = build_tokenizer(tmp_path / "tok")
    vae, unet = build_vae(config), build_unet(config)
    clip = build_clip(config, tokenizer)
    save_pipeline(
        tmp_path / "sd",
        vae,
        text_encoder_of(clip[0]),
        tokenizer,
        unet,
        build_scheduler(),
        clip=clip,
    )
    sizes = folder_megabytes(tmp_path / "sd")
    assert sizes["total"] < 25, sizes
    assert 2 ** (len(vae.config.block_out_channels) - 1) == 8  # SD's 8x: the pipeline's sizes hold
    assert unet.config.sample_size * 8 == config.image_size
    with torch.no_grad():
        latents = vae.encode(torch.zeros(1, 3, 128, 128)).latent_dist.mean
    assert latents.shape == (1, 4, 16, 16)
    assert any("CrossAttn" in block for block in unet.config.down_block_types)


def test_the_command_refuses_a_folder_that_is_not_its_own(tmp_path, capsys):
    from optimizer.cli import main

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    assert (
        main(
            [
                "toy-world",
                "train",
                str(foreign),
                "--vae-steps",
                "1",
                "--unet-steps",
                "1",
                "--images",
                "1",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("diffhead: error:") and "mine" in err[0]
    assert (foreign / "notes.txt").read_text() == "keep me" and sorted(
        p.name for p in foreign.iterdir()
    ) == ["notes.txt"]
    assert main(["toy-world", "train", str(tmp_path / "new"), "--minutes", "-1"]) == 2
    assert "--minutes" in capsys.readouterr().err


class _Stop(Exception):
    pass


def test_an_interrupted_run_resumes_to_the_same_models(tmp_path):
    config = small_config(0, 3, 4, images=8, clip_steps=2)
    config.log_every = config.checkpoint_every = 1
    whole = train(tmp_path / "whole", config, report=lambda _: None)

    def interrupt(line):
        if line.startswith(
            "unet step 3/4"
        ):  # after the checkpoint of step 2, before that of step 3
            raise _Stop

    out = tmp_path / "cut"
    with pytest.raises(_Stop):
        train(out, config, report=interrupt)
    assert (
        not out.exists() and (tmp_path / "cut.train" / "checkpoint.pt").is_file()
    )  # nothing half-written
    # the segmenter's settings may change on resume: its phase is never in a checkpoint (here
    # it sees the images at half size, as the finer world's does)
    changed = small_config(0, 3, 4, images=8, clip_steps=2)
    changed.log_every = changed.checkpoint_every = 1
    changed.segmenter.input_size = 64
    resumed = train(out, changed, resume=True, report=lambda _: None)
    assert resumed["losses"] == whole["losses"]
    assert resumed["settings"]["segmenter"]["input_size"] == 64
    segmenter = json.loads((out / "segmenter" / "config.json").read_text())
    assert segmenter["sample_size"] == 64
    a, b = (
        (tmp_path / n / "unet" / "diffusion_pytorch_model.safetensors").read_bytes()
        for n in ("whole", "cut")
    )
    assert a == b
    other = small_config(1, 3, 4, images=8, clip_steps=2)
    other.log_every = other.checkpoint_every = 1
    (tmp_path / "cut.train").mkdir()
    (tmp_path / "cut.train" / WORK_MARKER).touch()  # as a run marks it
    torch.save({"settings": config.settings()}, tmp_path / "cut.train" / "checkpoint.pt")
    with pytest.raises(ValueError, match="other settings"):
        train(tmp_path / "cut", other, resume=True, report=lambda _: None)
