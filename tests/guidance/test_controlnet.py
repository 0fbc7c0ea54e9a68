"""The ControlNet path of the guidance, on a random-weight ``ControlNetModel`` built from a config,
saved with ``save_pretrained`` and loaded back the way a user's hub id or folder is."""

import pytest
import torch

from optimizer.guidance.controlnet import ControlledNoisePredictor, load_controlnet
from optimizer.guidance.loading import ModelLoadError


@pytest.fixture(scope="module")
def controlled(offline_models, tiny_guidance):
    controlnet = load_controlnet(
        str(offline_models["controlnet"]), torch.device("cpu"), torch.float32
    )
    return tiny_guidance.predictor, controlnet


def _inputs(seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(2, 4, 64, 64, generator=g),
        torch.tensor([400, 400]),
        torch.randn(2, 77, 32, generator=g),
    )


def test_the_controlnets_residuals_reach_the_unet_and_follow_the_conditioning_image(controlled):
    predictor, controlnet = controlled
    x, t, e = _inputs()
    plain = predictor(x, t, e)
    wrapped = ControlledNoisePredictor(predictor, controlnet, scale=1.0)
    assert torch.equal(wrapped(x, t, e), plain)  # no image set: the UNet alone
    g = torch.Generator().manual_seed(1)
    first, second = torch.rand(1, 3, 512, 512, generator=g), torch.rand(1, 3, 512, 512, generator=g)
    wrapped.set_control(first)
    a = wrapped(x, t, e)
    wrapped.set_control(second)
    b = wrapped(x, t, e)
    assert (a - plain).abs().max() > 1e-2  # the residuals change the prediction
    assert (a - b).abs().max() > 1e-5  # ... and depend on the conditioning image
    wrapped.set_control(first)
    assert torch.equal(wrapped(x, t, e), a)  # deterministic
    zero = ControlledNoisePredictor(predictor, controlnet, scale=0.0)
    zero.set_control(first)
    assert (zero(x, t, e) - plain).abs().max() < 1e-6  # scale 0: residuals of zero


def test_the_image_is_repeated_over_the_guided_batch_and_a_wrong_batch_is_an_error(controlled):
    predictor, controlnet = controlled
    wrapped = ControlledNoisePredictor(predictor, controlnet)
    x, t, e = _inputs()
    image = torch.rand(1, 3, 512, 512)
    wrapped.set_control(image)
    doubled = wrapped(torch.cat([x, x]), torch.cat([t, t]), torch.cat([e, e]))
    assert torch.allclose(doubled[:2], doubled[2:])
    wrapped.set_control(torch.rand(3, 3, 512, 512))
    with pytest.raises(ValueError, match="batch of 3, called with 2"):
        wrapped(x, t, e)


def test_a_missing_controlnet_folder_is_named(tmp_path):
    with pytest.raises((ModelLoadError, ValueError), match="ControlNet"):
        load_controlnet(str(tmp_path / "none"), torch.device("cpu"), torch.float32)
