import math

import pytest
import torch

from optimizer.guidance import (
    GuidanceConfig,
    ModelLoadError,
    StableDiffusionGuidance,
    sds_surrogate_loss,
)
from optimizer.guidance.sds import UNetNoisePredictor
from tests.guidance.analytic import PointMassDenoiser


def test_gradient_equals_the_formula_with_cfg_in_order(tiny_guidance):
    g = tiny_guidance
    torch.manual_seed(0)
    z = torch.randn(3, 4, 64, 64)
    t = torch.tensor([20, 500, 980])
    noise = torch.randn_like(z)
    grad = g.gradient(z, "a zombie", t, noise)
    # independently: one UNet call per (image, embedding), no batching, the formula by hand
    uncond, cond = g.text_embeddings("a zombie")
    unet = g.predictor.unet
    a = g.predictor.alphas_cumprod
    for i in range(3):
        ai = a[t[i]].item()
        x_t = math.sqrt(ai) * z[i : i + 1] + math.sqrt(1 - ai) * noise[i : i + 1]
        with torch.no_grad():
            eps_u = unet(x_t, t[i : i + 1], encoder_hidden_states=uncond).sample
            eps_c = unet(x_t, t[i : i + 1], encoder_hidden_states=cond).sample
        # the paper's SDS: "we do not scale or alter these gradients by any value", w(t) = 1
        expected = eps_u + 100.0 * (eps_c - eps_u) - noise[i : i + 1]
        swapped = eps_c + 100.0 * (eps_u - eps_c) - noise[i : i + 1]
        # float32 UNet outputs differ at 1e-6 between batched and single calls; CFG scales by 100
        assert torch.allclose(grad[i : i + 1], expected, atol=1e-3, rtol=1e-4)
        assert not torch.allclose(grad[i : i + 1], swapped, atol=1e-2)


def test_paper_preset_is_unweighted_and_dreamfusion_weighting_is_an_option(offline_models):
    from optimizer.train.config import build_config

    assert build_config("a zombie", "paper").guidance.weighting == "uniform"
    assert build_config("a zombie", "fast").guidance.weighting == "dreamfusion"
    plain = StableDiffusionGuidance(GuidanceConfig(model=str(offline_models["sd"])))
    weighted = StableDiffusionGuidance(
        GuidanceConfig(model=str(offline_models["sd"]), weighting="dreamfusion")
    )
    z, noise = torch.randn(2, 4, 64, 64), torch.randn(2, 4, 64, 64)
    t = torch.tensor([30, 900])
    a = plain.predictor.alphas_cumprod[t][:, None, None, None]
    g1, g2 = plain.gradient(z, "a zombie", t, noise), weighted.gradient(z, "a zombie", t, noise)
    assert torch.allclose(g2, (1 - a) * g1, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(g1, g2, rtol=1e-2)
    with pytest.raises(ValueError, match="guidance.weighting must be 'uniform'"):
        GuidanceConfig(weighting="sds")


def test_half_precision_default_is_float16_on_cuda():
    from optimizer.device import resolve_dtype

    # chosen from the measured CFG-100 gradient error (docs/method.md): float16 ~10x closer to float32
    assert resolve_dtype("auto", torch.device("cuda")) == torch.float16
    assert resolve_dtype("auto", torch.device("cpu")) == torch.float32
    assert resolve_dtype("bfloat16", torch.device("cuda")) == torch.bfloat16  # the option


def test_a_non_finite_unet_output_stays_non_finite():
    from optimizer.guidance.sds import sds_gradient

    class Overflowing:  # a UNet that overflowed in half precision at one element
        alphas_cumprod = torch.linspace(0.99, 0.01, 1000)

        def __call__(self, x_t, t, embeddings):
            out = torch.zeros_like(x_t)
            out[0, 0, 0, 0] = float("inf")
            return out

    e = torch.zeros(1, 1, 1)
    g = sds_gradient(
        Overflowing(),
        torch.zeros(1, 4, 8, 8),
        torch.tensor([500]),
        torch.zeros(1, 4, 8, 8),
        e,
        e,
        100.0,
    )
    assert not torch.isfinite(g).all()  # reported to the loop's check, not turned into a zero step


def test_autocast_predictor_runs_float32_weights_in_half_precision(offline_models):
    from diffusers import UNet2DConditionModel

    unet = (
        UNet2DConditionModel.from_pretrained(offline_models["sd"], subfolder="unet")
        .eval()
        .requires_grad_(False)
    )
    alphas = torch.linspace(0.99, 0.01, 1000)
    x, t, e = (
        torch.randn(2, 4, 16, 16),
        torch.tensor([10, 700]),
        torch.randn(2, 77, unet.config.cross_attention_dim),
    )
    full = UNetNoisePredictor(unet, alphas)(x, t, e)
    half = UNetNoisePredictor(unet, alphas, autocast=torch.bfloat16)(x, t, e)
    assert half.dtype == torch.float32 and unet.dtype == torch.float32
    err = float((half - full).norm() / full.norm())
    assert 1e-4 < err < 0.1  # rounded in bfloat16 (8 mantissa bits), not float32 and not garbage


def test_surrogate_loss_has_exactly_that_gradient():
    z = torch.randn(2, 4, 8, 8, requires_grad=True)
    g = torch.randn(2, 4, 8, 8)
    sds_surrogate_loss(z, g).backward()
    assert torch.allclose(z.grad, g, rtol=0, atol=1e-6)  # z - (z - g) == g up to rounding


def test_prompt_prefix_and_embedding_cache(tiny_guidance):
    g = tiny_guidance
    assert g.full_prompt("Batman") == "a photo of the face of Batman"
    first = g.text_embeddings("Batman")
    assert g.text_embeddings("Batman")[1] is first[1]  # computed once
    assert not torch.allclose(first[0], first[1])  # negative prompt differs from the prompt
    assert first[1].shape[:2] == (1, 77)


def test_timesteps_and_annealing(offline_models):
    g = StableDiffusionGuidance(GuidanceConfig(model=str(offline_models["sd"]), anneal="linear"))
    assert g.timestep_range(0.0) == (20, 980)
    assert g.timestep_range(1.0) == (20, 500)
    t = g.sample_timesteps(4000, 0.0, torch.Generator().manual_seed(0))
    assert t.min() >= 20 and t.max() <= 980 and t.min() < 40 and t.max() > 960
    assert g.sample_timesteps(1000, 1.0).max() <= 500


def test_v_prediction_is_converted_to_noise(tiny_guidance):
    unet = tiny_guidance.predictor.unet
    a = tiny_guidance.predictor.alphas_cumprod
    v_pred = UNetNoisePredictor(unet, a, "v_prediction")
    eps_pred = UNetNoisePredictor(unet, a, "epsilon")
    x = torch.randn(2, 4, 64, 64)
    t = torch.tensor([100, 700])
    e = torch.randn(2, 77, 32)
    raw = eps_pred(x, t, e)  # the network output, read as v
    at = a[t][:, None, None, None]
    assert torch.allclose(v_pred(x, t, e), at.sqrt() * raw + (1 - at).sqrt() * x, atol=1e-6)


def _descend(g, z, opt, steps, schedule=None):
    """``steps`` optimiser steps on latents ``z`` with ``g``'s loss for "a zombie" (draws from seed 0)."""
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        opt.zero_grad()
        loss, _, _ = g.loss(z, "a zombie", generator=gen)
        loss.backward()
        opt.step()
        if schedule is not None:
            schedule.step()


@pytest.mark.parametrize(
    "scale,weighting,steps",
    [(1.0, "dreamfusion", 600), (7.5, "dreamfusion", 600), (100.0, "uniform", 1500)],
)
def test_sds_drives_latents_to_the_analytic_target(tiny_guidance, scale, weighting, steps):
    """The whole guidance path, with the optimal denoiser of a point mass: SDS converges to
    z_u + s (z_c - z_u) (= the target z_c for s = 1; CFG extrapolates beyond it otherwise).

    With the paper's w(t) = 1 the point mass's gradient is ``sqrt(a_t / (1 - a_t)) (z - z*)``,
    up to ~70 x larger at low t than at high t; Adam's second moment remembers those draws, so
    its steps near the fixed point are smaller than with w = 1 - a_t and it needs more of them
    (measured: 9.0 % left after 600 steps at CFG 100, 0.7 % after 1,500)."""
    g = StableDiffusionGuidance.__new__(StableDiffusionGuidance)
    g.__dict__.update(tiny_guidance.__dict__)
    g.config = GuidanceConfig(
        model=tiny_guidance.config.model, guidance_scale=scale, weighting=weighting
    )
    torch.manual_seed(1)
    z_c = torch.randn(1, 4, 16, 16)
    z_u = z_c + 0.01 * torch.randn(1, 4, 16, 16)
    uncond, cond = g.text_embeddings("a zombie")
    g.predictor = PointMassDenoiser(
        tiny_guidance.predictor.alphas_cumprod, [(uncond, z_u), (cond, z_c)]
    )
    expected = z_u + scale * (z_c - z_u)
    z = torch.zeros(2, 4, 16, 16, requires_grad=True)
    _descend(g, z, torch.optim.Adam([z], lr=0.02), steps)
    error = (z.detach() - expected).abs().max().item() / expected.abs().max().item()
    print(
        f"guidance scale {scale}, {weighting}: max |z - (z_u + s (z_c - z_u))| = {100 * error:.2f} % of "
        f"max |target| after {steps} Adam steps"
    )
    assert error < 0.02


def test_vae_round_trip_and_linear_map(tiny_guidance):
    g = tiny_guidance
    images = torch.rand(1, 3, 512, 512)
    latents = g.encode(images)
    assert latents.shape == (1, 4, 64, 64)
    decoded = g.decode(latents)
    assert decoded.shape == (1, 3, 512, 512) and decoded.min() >= 0 and decoded.max() <= 1
    rgb = torch.rand(2, 3, 8, 8)
    back = g.latents_to_rgb_linear(g.rgb_to_latents_linear(rgb))
    assert (back - rgb).abs().max() < 0.05 and (back - rgb).abs().mean() < 0.01


def test_compiled_unet_gives_the_same_gradient(offline_models, tiny_guidance):
    """``guidance.compile``: torch.compile (inductor, here on the CPU) of the real UNet class."""
    compiled = StableDiffusionGuidance(
        GuidanceConfig(model=str(offline_models["sd"]), compile="default")
    )
    g = torch.Generator().manual_seed(0)
    latents, noise = torch.randn(1, 4, 64, 64, generator=g), torch.randn(1, 4, 64, 64, generator=g)
    t = torch.tensor([500])
    reference = tiny_guidance.gradient(latents, "a zombie", t, noise)
    result = compiled.gradient(latents, "a zombie", t, noise)
    assert torch.allclose(result, reference, atol=1e-4 * float(reference.abs().max()))
    with pytest.raises(ValueError, match="guidance.compile"):
        GuidanceConfig(compile="fastest")


def test_the_tiny_autoencoder_encodes_images_in_the_range_taesd_was_trained_on(offline_models):
    """TAESD's encoder layers take RGB in [0, 1] and give SD's scaled latents: ``encode_tiny``
    must hand them exactly the image (diffusers' wrapper expects [-1, 1] and maps it back)."""
    g = StableDiffusionGuidance(
        GuidanceConfig(model=str(offline_models["sd"]), tiny_vae=str(offline_models["taesd"]))
    )
    images = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(1))
    latents = g.encode_tiny(images)
    assert latents.shape == (2, 4, 16, 16)
    with torch.no_grad():
        direct = g.tiny_vae.encoder.layers(images) * g.tiny_vae.config.scaling_factor
    assert torch.allclose(latents, direct, atol=1e-5)
    with pytest.raises(ModelLoadError, match="tiny autoencoder model folder"):
        _ = StableDiffusionGuidance(
            GuidanceConfig(model=str(offline_models["sd"]), tiny_vae="./no-such-taesd")
        ).tiny_vae


# -- guidance.method: sds | csd | nfsd ------------------------------------------------------------


def _method_guidance(tiny_guidance, **config):
    """``tiny_guidance``'s text encoder and cache with another GuidanceConfig."""
    g = StableDiffusionGuidance.__new__(StableDiffusionGuidance)
    g.__dict__.update(tiny_guidance.__dict__)
    g.config = GuidanceConfig(model=tiny_guidance.config.model, **config)
    return g


def test_each_method_has_its_papers_default_scale_unless_one_is_set():
    from optimizer.guidance.sds import NFSD_NEGATIVE_PROMPT

    assert GuidanceConfig().guidance_scale == 100.0  # the paper's CFG 100
    assert GuidanceConfig(method="csd").guidance_scale == 1.0  # Yu et al.: grad = w (eps_c - eps_u)
    assert GuidanceConfig(method="nfsd").guidance_scale == 7.5  # Katzir et al.'s nominal CFG
    assert GuidanceConfig(method="nfsd", guidance_scale=3.0).guidance_scale == 3.0
    assert NFSD_NEGATIVE_PROMPT == (
        "unrealistic, blurry, low quality, out of focus, ugly, low contrast, dull, dark, "
        "low-resolution, gloomy"
    )
    with pytest.raises(ValueError, match="guidance.method must be one of sds, csd, nfsd"):
        GuidanceConfig(method="vsd")


@pytest.mark.parametrize(
    "method,negative_prompt",
    [("sds", ""), ("csd", ""), ("csd", "blurry, dark"), ("nfsd", ""), ("nfsd", "plastic")],
)
def test_each_methods_gradient_is_its_formula(tiny_guidance, method, negative_prompt):
    """The gradient of the real guidance class (its text rows, its one batched call) against
    each paper's formula written out, with an analytic predictor (Gaussian per prompt) whose
    rows are told apart by the text embeddings the guidance chose."""
    from optimizer.guidance.sds import NFSD_NEGATIVE_PROMPT
    from tests.guidance.analytic import GaussianDenoiser, gaussian_noise_prediction

    g = _method_guidance(
        tiny_guidance, method=method, negative_prompt=negative_prompt, weighting="dreamfusion"
    )
    s = g.config.guidance_scale
    gen = torch.Generator().manual_seed(3)
    mean_c, mean_u, mean_n = (torch.randn(1, 4, 8, 8, generator=gen) for _ in range(3))
    # the rows' texts: sds / csd take the negative prompt as the unconditional row; nfsd keeps
    # the empty prompt there and its negative prompt (NFSD's own by default) in a third row
    uncond_text = "" if method == "nfsd" else negative_prompt
    uncond, cond = g._embedding(uncond_text), g._embedding(g.full_prompt("a zombie"))
    targets = [(uncond, mean_u, 0.7), (cond, mean_c, 0.0)]
    if method == "nfsd":
        neg = g._embedding(negative_prompt or NFSD_NEGATIVE_PROMPT)
        targets.append((neg, mean_n, 1.3))
    g.predictor = GaussianDenoiser(tiny_guidance.predictor.alphas_cumprod, targets)
    z = torch.randn(4, 4, 8, 8, generator=gen)
    noise = torch.randn(4, 4, 8, 8, generator=gen)
    t = torch.tensor([20, 199, 200, 900])  # both sides of NFSD's switch at t = 200
    grad = g.gradient(z, "a zombie", t, noise)
    assert g.predictor.calls == 1 and g.predictor.rows == (3 if method == "nfsd" else 2) * 4

    a = g.predictor.alphas_cumprod[t][:, None, None, None]
    x_t = a.sqrt() * z + (1 - a).sqrt() * noise
    eps_u = gaussian_noise_prediction(a, x_t, mean_u, 0.7)
    eps_c = gaussian_noise_prediction(a, x_t, mean_c, 0.0)
    w = 1 - a
    if method == "sds":
        expected = w * (eps_u + s * (eps_c - eps_u) - noise)
    elif method == "csd":  # Yu et al.; a negative prompt stands in for the unconditional row
        expected = w * s * (eps_c - eps_u)
    else:  # Katzir et al.
        eps_n = gaussian_noise_prediction(a, x_t, mean_n, 1.3)
        delta_d = torch.stack([eps_u[i] if t[i] < 200 else eps_u[i] - eps_n[i] for i in range(4)])
        expected = w * (delta_d + s * (eps_c - eps_u))
    assert torch.allclose(grad, expected, rtol=1e-6, atol=1e-6)
    if method == "nfsd":  # the switch is where the paper puts it
        assert not torch.allclose(grad[2:], (w * (eps_u + s * (eps_c - eps_u)))[2:], atol=1e-3)
        assert torch.allclose(
            grad[:2], (w * (eps_u + s * (eps_c - eps_u)))[:2], rtol=1e-6, atol=1e-6
        )


def test_nfsd_prepares_its_negative_prompt_before_the_text_encoder_goes(offline_models):
    g = StableDiffusionGuidance(GuidanceConfig(model=str(offline_models["sd"]), method="nfsd"))
    g.prepare(["a zombie, front view", "a zombie, back view"])
    assert g._text is None  # released: the loop needs only the cached embeddings
    cached = set(g._embeddings)
    uncond, cond = g.text_embeddings(
        ["a zombie, back view", "a zombie, front view", "a zombie, back view"]
    )
    g.negative_embedding()
    assert set(g._embeddings) == cached and g._text is None  # nothing encoded again
    assert (
        cond.shape[0] == 3 and torch.equal(cond[0], cond[2]) and not torch.equal(cond[0], cond[1])
    )
    assert "" in cached and g.nfsd_negative_prompt in cached


@pytest.mark.parametrize("method", ["csd", "nfsd"])
def test_csd_and_nfsd_drive_latents_to_the_analytic_target(tiny_guidance, method):
    """The whole path of each method (timesteps, rows, weighting, surrogate, Adam) converges to
    the common mode z* of prompt distributions that the prompt sharpens (GaussianDenoiser)."""
    from optimizer.guidance.sds import NFSD_NEGATIVE_PROMPT
    from tests.guidance.analytic import GaussianDenoiser

    g = _method_guidance(tiny_guidance, method=method, weighting="dreamfusion")
    torch.manual_seed(1)
    target = torch.randn(1, 4, 16, 16)
    uncond, cond = g.text_embeddings("a zombie")
    targets = [(uncond, target, 0.5), (cond, target, 0.0)]
    if method == "nfsd":
        targets.append((g._embedding(NFSD_NEGATIVE_PROMPT), target, 1.0))
    g.predictor = GaussianDenoiser(tiny_guidance.predictor.alphas_cumprod, targets)
    z = torch.zeros(2, 4, 16, 16, requires_grad=True)
    # neither method subtracts the drawn noise: with this oracle both gradients are
    # c(t) (sqrt(a) (z - z*) + sqrt(1 - a) eps), so a constant rate leaves z jittering about z*
    # (about 12 % at lr 0.05, measured); the rate decays to zero instead, as a schedule would
    opt = torch.optim.Adam([z], lr=0.05)
    steps = 2000
    _descend(g, z, opt, steps, torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps))
    error = (z.detach() - target).abs().mean().item() / target.abs().mean().item()
    print(f"{method}: mean |z - z*| = {100 * error:.2f} % of mean |z*| after {steps} Adam steps")
    assert error < 0.05


@pytest.mark.parametrize("method", ["sds", "nfsd"])
def test_perp_neg_removes_the_perpendicular_front_view_direction(tiny_guidance, method):
    """Perp-Neg (``guidance.perp_neg``): one more row per view in the same call; the front-view
    negative's direction, made perpendicular to the view prompt's, subtracted at the view's
    weight (Armandpour et al. 2023 as threestudio computes it), by hand."""
    from optimizer.guidance.sds import NFSD_NEGATIVE_PROMPT
    from tests.guidance.analytic import GaussianDenoiser, gaussian_noise_prediction

    g = _method_guidance(tiny_guidance, method=method, perp_neg=2.0)
    s = g.config.guidance_scale
    gen = torch.Generator().manual_seed(4)
    means = {
        k: torch.randn(1, 4, 8, 8, generator=gen) for k in ("u", "side", "back", "front", "neg")
    }
    texts = {
        "side": "a zombie, side view",
        "back": "a zombie, back view",
        "front": "a zombie, front view",
    }
    targets = [(g._embedding(""), means["u"], 0.6)] + [
        (g._embedding(g.full_prompt(texts[k])), means[k], 0.0) for k in texts
    ]
    if method == "nfsd":
        targets.append((g._embedding(NFSD_NEGATIVE_PROMPT), means["neg"], 1.2))
    g.predictor = GaussianDenoiser(tiny_guidance.predictor.alphas_cumprod, targets)
    z, noise = torch.randn(3, 4, 8, 8, generator=gen), torch.randn(3, 4, 8, 8, generator=gen)
    t = torch.tensor([100, 500, 900])
    weights = torch.tensor([0.0, 1.0, 2.0])
    views = ["a zombie, side view", "a zombie, back view", "a zombie, back view"]
    grad = g.gradient(z, views, t, noise, perp_negative=([texts["front"]] * 3, weights))
    assert g.predictor.calls == 1 and g.predictor.rows == (4 if method == "nfsd" else 3) * 3

    a = g.predictor.alphas_cumprod[t][:, None, None, None]
    x_t = a.sqrt() * z + (1 - a).sqrt() * noise
    eps_u = gaussian_noise_prediction(a, x_t, means["u"], 0.6)
    eps_c = gaussian_noise_prediction(
        a, x_t, torch.cat([means["side"], means["back"], means["back"]]), 0.0
    )
    eps_f = gaussian_noise_prediction(a, x_t, means["front"], 0.0)
    expected = []
    for i in range(3):
        d_c, d_n = (eps_c - eps_u)[i], (eps_f - eps_u)[i]
        d_c = d_c - weights[i] * (d_n - (d_n * d_c).sum() / (d_c * d_c).sum() * d_c)
        if method == "sds":
            expected.append(eps_u[i] + s * d_c - noise[i])
        else:
            eps_n = gaussian_noise_prediction(a[i], x_t[i], means["neg"][0], 1.2)
            expected.append((eps_u[i] if t[i] < 200 else eps_u[i] - eps_n) + s * d_c)
    expected = torch.stack(expected)
    assert torch.allclose(grad, expected, rtol=1e-5, atol=1e-5 * float(expected.abs().max()))
    plain = _method_guidance(tiny_guidance, method=method)
    plain.predictor = g.predictor
    unweighted = plain.gradient(z, views, t, noise)
    assert torch.allclose(
        grad[0], unweighted[0], rtol=1e-5, atol=1e-5 * float(expected.abs().max())
    )  # weight 0
    assert not torch.allclose(grad[1:], unweighted[1:], atol=1e-2)
