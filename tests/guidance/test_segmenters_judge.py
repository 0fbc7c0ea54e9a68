"""Hand-built cases for the segmenters that judge what they see: a crown painted in the
background's colour is cut there, a dark hat is kept, a background-only image gives no mask.

The world's own U-Net segmenter (shipped with the world's weights) sees the world's heads as the
avatar's mask views show them, through the world's VAE; the background segmenter and MediaPipe's
selfie segmentation (in the detector's child) see the renders themselves: through the world's
VAE both fail (``docs/toy_world.md``, measured by ``tests/tools/world_segmenters.py``). SAM's candidates come from a random-weight model here, which judges
nothing: its rule and guards are tested in ``test_segment.py``.
"""

from __future__ import annotations

import pytest
import torch

from optimizer.guidance import (
    BackgroundSegmenter,
    SegmenterConfig,
    UNetSegmenter,
    build_segmenter,
)
from optimizer.guidance.loading import ModelLoadError
from optimizer.toy_world.attributes import Attributes
from optimizer.train.presets import TOY_WORLD_MODEL

CYAN = (0.1, 0.8, 0.8)
SEGMENTER = TOY_WORLD_MODEL / "segmenter"


@pytest.fixture(scope="module")
def world():
    from optimizer.toy_world.world import ToyWorld

    return ToyWorld()


@pytest.fixture(scope="module")
def vae():
    from diffusers import AutoencoderKL

    return AutoencoderKL.from_pretrained(TOY_WORLD_MODEL / "vae").eval().requires_grad_(False)


def _background(n: int, rgb=CYAN, size: int = 128) -> torch.Tensor:
    return torch.tensor(rgb, dtype=torch.float32)[None, :, None, None].expand(n, 3, size, size)


def _cases(world) -> dict[str, torch.Tensor]:
    """Front views over cyan: ``crown_painted`` (a bald head whose pixels above the brows are
    painted cyan) with ``crown`` the painted pixels; ``hat`` (the black hat, geometry) with
    ``hat_pixels``; ``empty`` (cyan alone); and the heads' coverages."""
    skin = Attributes("orange", "none", "bald")
    samples = [
        world.sample(0, 3, held_out=skin),
        world.sample(0, 4, held_out=Attributes("red", "hat", "bald")),
    ]
    for s in samples:
        s.azimuth, s.elevation = 10.0, 5.0
    out = world.render(samples, backgrounds=_background(2))
    image, alpha = out["image"].clone(), out["alpha"][:, 0] > 0.5
    rows = alpha[0].any(1).nonzero()[:, 0]
    top, bottom = int(rows.min()), int(rows.max())
    crown = alpha[0].clone()
    crown[top + (bottom - top) // 4 :] = False  # the top quarter of the head
    painted = image[0].clone()
    painted[:, crown] = torch.tensor(CYAN)[:, None]
    return {
        "crown_painted": painted,
        "crown": crown,
        "head": alpha[0] & ~crown,
        "hat": image[1],
        "hat_pixels": out["hat"][1, 0] > 0.5,
        "hat_coverage": alpha[1],
        "empty": _background(1)[0],
    }


@torch.no_grad()
def _decoded(vae, images: torch.Tensor) -> torch.Tensor:
    z = vae.encode(images * 2 - 1).latent_dist.mean
    return ((vae.decode(z).sample + 1) / 2).clamp(0, 1)


def _judge(segmenter, images: torch.Tensor, backgrounds: torch.Tensor, cases) -> dict:
    n = len(images)
    centre = torch.tensor([[64, 70]] * n)
    masks, found = segmenter(images, centre, torch.zeros(n, 4), backgrounds)
    crown, hat = cases["crown"], cases["hat_pixels"]
    return {
        "crown_kept": float((masks[0] & crown).sum() / crown.sum()),
        "head_kept": float((masks[0] & cases["head"]).sum() / cases["head"].sum()),
        "hat_kept": float((masks[1] & hat).sum() / hat.sum()),
        "hat_iou": float(
            (masks[1] & cases["hat_coverage"]).sum() / (masks[1] | cases["hat_coverage"]).sum()
        ),
        "empty_found": bool(found[2] and masks[2].any()),
    }


def _images(cases) -> torch.Tensor:
    return torch.stack([cases["crown_painted"], cases["hat"], cases["empty"]])


def _assert_judges(result: dict, name: str) -> None:
    print(f"{name}: {result}")
    assert result["crown_kept"] < 0.15, result  # painted in the background's colour: cut
    assert result["head_kept"] > 0.85, result
    assert result["hat_kept"] > 0.9 and result["hat_iou"] > 0.8, result  # a dark hat: kept
    assert not result["empty_found"], result  # the background alone: no mask


def test_the_background_segmenter_on_the_hand_built_cases(world):
    # on the renders themselves: through the world's VAE it fails (its decoder spreads the
    # head's colours over the frame, so the mask covers most of it: docs/toy_world.md)
    cases = _cases(world)
    segmenter = BackgroundSegmenter(SegmenterConfig(kind="background"))
    _assert_judges(_judge(segmenter, _images(cases), _background(3), cases), "background")


@pytest.mark.skipif(
    not (SEGMENTER / "config.json").is_file(), reason="the world's segmenter is not shipped"
)
def test_the_worlds_segmenter_on_the_hand_built_cases_through_the_worlds_vae(world, vae):
    cases = _cases(world)
    images = _decoded(vae, _images(cases))
    segmenter = build_segmenter(SegmenterConfig(kind="unet", model=str(SEGMENTER)))
    assert isinstance(segmenter, UNetSegmenter) and not segmenter.needs_backgrounds
    _assert_judges(_judge(segmenter, images, None, cases), "world U-Net")


def _selfie():
    from optimizer.landmarks.detector import DetectorError

    try:
        return build_segmenter(SegmenterConfig(kind="selfie"))
    except DetectorError as exc:
        pytest.skip(str(exc))


def test_the_selfie_segmenter_keeps_a_dark_hat_and_finds_nothing_in_the_background(world):
    cases = _cases(world)
    result = _judge(_selfie(), _images(cases), _background(3), cases)
    print(f"selfie: {result}")
    assert result["hat_kept"] > 0.9 and result["hat_iou"] > 0.8, result
    assert not result["empty_found"], result


@pytest.mark.xfail(
    strict=True,
    reason="measured: MediaPipe's person segmenter completes the head's outline over a crown painted "
    "in the background's colour (its mask covers 0.35 of the frame against the head's 0.23), so the "
    "background guard refuses the whole mask rather than the crown being cut",
)
def test_the_selfie_segmenter_cuts_a_crown_painted_in_the_backgrounds_colour(world):
    cases = _cases(world)
    result = _judge(_selfie(), _images(cases), _background(3), cases)
    print(f"selfie: {result}")
    assert result["crown_kept"] < 0.15 and result["head_kept"] > 0.85, result


def test_a_unet_segmenter_loads_from_its_folder_as_saved_and_refuses_another_model(tmp_path):
    from diffusers import UNet2DModel

    from optimizer.toy_world.segmenter import build_segmenter_unet

    torch.manual_seed(0)
    model = build_segmenter_unet(channels=(8, 16), image_size=32)
    model.save_pretrained(tmp_path / "seg", safe_serialization=True)
    segmenter = UNetSegmenter(SegmenterConfig(kind="unet", model=str(tmp_path / "seg")))
    images = torch.rand(2, 3, 48, 48, generator=torch.Generator().manual_seed(1))
    probability = segmenter.probabilities(images)
    assert probability.shape == (2, 48, 48) and 0 <= probability.min() and probability.max() <= 1
    resize = torch.nn.functional.interpolate
    with torch.no_grad():  # resized to the model's size, logits resized back
        small = resize(images, size=(32, 32), mode="bilinear", antialias=True)
        logits = model(small * 2 - 1, 0).sample
    expected = torch.sigmoid(resize(logits, size=(48, 48), mode="bilinear")[:, 0])
    assert torch.allclose(probability, expected, atol=1e-5)
    masks, found = segmenter(images, torch.tensor([[24, 24], [24, 24]]), torch.zeros(2, 4))
    assert masks.shape == (2, 48, 48) and masks.dtype == torch.bool
    assert torch.equal(found, masks.flatten(1).any(1))

    other = UNet2DModel(
        sample_size=32,
        in_channels=4,
        out_channels=4,
        block_out_channels=(8, 16),
        norm_num_groups=8,
        down_block_types=("DownBlock2D",) * 2,
        up_block_types=("UpBlock2D",) * 2,
        layers_per_block=1,
    )
    other.save_pretrained(tmp_path / "other")
    with pytest.raises(ValueError, match="RGB to one channel"):
        UNetSegmenter(SegmenterConfig(kind="unet", model=str(tmp_path / "other")))
    with pytest.raises((ModelLoadError, ValueError, OSError), match="segmenter"):
        UNetSegmenter(SegmenterConfig(kind="unet", model=str(tmp_path / "missing")))


@pytest.mark.parametrize(
    "name, value", [("kind", "paint"), ("probability", 1.0), ("probability", 0.0)]
)
def test_bad_segmenter_kinds_and_probabilities_are_refused_by_name(name, value):
    with pytest.raises(ValueError, match=f"segment.{name}"):
        SegmenterConfig(**{name: value})
