"""Score distillation sampling (SDS) from a Stable Diffusion 1.x / 2.x checkpoint.

For scaled latents ``z`` (the rendered 64 x 64 feature image), a timestep ``t`` and noise
``eps`` (DreamFusion's SDS, Poole et al. 2022, the paper's eq. 4 in section 3.2; the forward
noising of diffusers' ``DDPMScheduler.add_noise``; classifier-free guidance as in Ho and
Salimans 2022; ``docs/method.md``, Guidance)::

    x_t     = sqrt(a_t) z + sqrt(1 - a_t) eps            (a_t = alphas_cumprod[t])
    eps_u, eps_c = UNet(x_t, t, uncond), UNet(x_t, t, cond)   (one batched call)
    eps_hat = eps_u + s (eps_c - eps_u)                   (classifier-free guidance, s = 100)
    g       = w(t) (eps_hat - eps)

and the surrogate ``loss = 0.5 * sum (z - stopgrad(z - g))^2`` has ``d loss / d z = g``
exactly. ``guidance.method`` swaps the direction distilled, from the same batched UNet call
(``docs/method.md``, Distillation without CFG 100, derives each)::

    sds:  g = w(t) (eps_u + s (eps_c - eps_u) - eps)                          (s = 100)
    csd:  g = w(t) s (eps_c - eps_u)                                          (s = 1)
    nfsd: g = w(t) (delta_D + s (eps_c - eps_u)),                             (s = 7.5)
          delta_D = eps_u if t < 200 (of 1000) else eps_u - eps_neg

CSD is Yu et al. 2023 (arXiv 2310.19415, and their threestudio code): the classifier score alone; with a
``guidance.negative_prompt`` the unconditional row is that prompt's prediction, so
``g = w(t) s (eps_c - eps_neg)`` (their negative variant with equal weights). NFSD is Katzir et
al. 2023 (arXiv 2310.17590, ICLR 2024): eps_u is the empty prompt's prediction and
eps_neg that of ``guidance.negative_prompt``, by default the paper's "unrealistic, blurry, low
quality, out of focus, ugly, low contrast, dull, dark, low-resolution, gloomy".

Perp-Neg (Armandpour et al. 2023, arXiv 2304.04968; ``guidance.perp_neg`` > 0, with view
prompts): a further row per view, a negative prompt (the prompt's front view, for side and
back views), whose direction ``delta_n = eps_neg' - eps_u`` made perpendicular to
``delta_C = eps_c - eps_u`` is subtracted with the view's weight ``w_v``:
``delta_C <- delta_C - w_v (delta_n - (<delta_n, delta_C> / |delta_C|^2) delta_C)`` in each
method's formula (threestudio's form). The paper's supplement: "We use the score distillation loss implementation provided
in Score Jacobian Chaining ... We do not scale or alter these gradients by any value", so
the ``paper`` preset uses ``w(t) = 1`` (``guidance.weighting = "uniform"``, the default);
``"dreamfusion"`` is DreamFusion's / threestudio's ``w(t) = 1 - a_t``, which the ``fast``
preset uses with its annealed timestep range. A non-finite UNet output is not zeroed: it makes
the loss non-finite, the loop rolls the step back and lowers the learning rates, and counts
the event (``guidance_nonfinite`` in the progress events and the bundle's metadata).
v-prediction checkpoints (SD 2.x 768-v) are converted to noise predictions first.

Precision (``guidance.dtype``, ``docs/method.md``): with CFG 100 the guided difference
``eps_c - eps_u`` is amplified 100 x, so its rounding error is too; measured by
``diffhead bench --stages precision``.

The UNet is the only model in the training loop: the text encoder runs once per prompt
(embeddings are cached, then the encoder can be released) and the VAE is loaded only when
images are encoded or decoded.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor

from ..device import resolve_dtype, upload
from .latent import latents_to_rgb_linear, rgb_to_latents_linear
from .loading import check_model_folder, load_component
from .prompts import full_prompt

__all__ = [
    "GuidanceConfig",
    "NoisePredictor",
    "UNetNoisePredictor",
    "StableDiffusionGuidance",
    "sds_gradient",
    "noisy_latents",
    "guided_noise",
    "sds_weight",
    "sds_surrogate_loss",
    "resolve_dtype",
    "load_vae",
    "load_tiny_vae",
    "vae_encode",
    "vae_decode",
    "METHODS",
    "DEFAULT_GUIDANCE_SCALES",
    "NFSD_NEGATIVE_PROMPT",
    "NFSD_SMALL_T",
    "perpendicular_negative",
]

SD_FOLDER = ("model_index.json", "unet", "vae", "text_encoder", "tokenizer", "scheduler")
#: the distilled directions (module docstring)
METHODS = ("sds", "csd", "nfsd")
#: each method's guidance scale where ``guidance.guidance_scale`` is not set: the paper's CFG 100
#: for SDS; CSD's gradient has no scale (Yu et al.'s code: ``grad = w * (eps_c - eps_u)``,
#: w = 1); NFSD's "nominal" CFG 7.5 (Katzir et al.)
DEFAULT_GUIDANCE_SCALES = {"sds": 100.0, "csd": 1.0, "nfsd": 7.5}
#: NFSD's negative prompt for delta_D at large timesteps (Katzir et al.)
NFSD_NEGATIVE_PROMPT = (
    "unrealistic, blurry, low quality, out of focus, ugly, low contrast, dull, dark, "
    "low-resolution, gloomy"
)
#: NFSD's switch: below this share of the training timesteps (200 of 1000) delta_D = eps_u
NFSD_SMALL_T = 0.2


@dataclasses.dataclass
class GuidanceConfig:
    #: hub id (downloaded by diffusers on first use) or a local folder
    model: str = "stable-diffusion-v1-5/stable-diffusion-v1-5"
    prompt_prefix: str = "a photo of the face of "
    #: "sds" (the paper's), "csd" (classifier score distillation) or "nfsd" (noise-free score
    #: distillation): the module docstring, docs/method.md
    method: str = "sds"
    #: sds and csd: the prompt of the unconditional row (empty = unconditional); nfsd: the
    #: negative prompt of delta_D, empty = NFSD's own (``NFSD_NEGATIVE_PROMPT``), while its
    #: unconditional row is always the empty prompt
    negative_prompt: str = ""
    #: None = the method's (``DEFAULT_GUIDANCE_SCALES``: sds 100, csd 1, nfsd 7.5)
    guidance_scale: float | None = None
    #: Perp-Neg's weight on back views (0 = off; needs ``run.view_prompts``): the front-view
    #: prompt's direction, perpendicular to the view prompt's, is subtracted, weighted by
    #: ``perp_neg`` times a ramp from 0 at 45 degrees off the front to 1 at 135 (module docstring)
    perp_neg: float = 0.0
    min_step_percent: float = 0.02
    max_step_percent: float = 0.98
    #: "uniform": w(t) = 1, the paper's (its gradients are not scaled); "dreamfusion":
    #: w(t) = 1 - alpha_bar_t (DreamFusion, threestudio)
    weighting: str = "uniform"
    #: None, or "linear": the upper end of the timestep range falls linearly from
    #: max_step_percent to anneal_max_step_percent over the run (the ``fast`` preset)
    anneal: str | None = None
    anneal_max_step_percent: float = 0.5
    #: the UNet's, VAE's and text encoder's weights: "auto" = float16 on CUDA (the CFG-100
    #: gradient's error against float32 is about a tenth of bfloat16's: docs/method.md,
    #: ``diffhead bench --stages precision``), float32 on the CPU; or float32, float16, bfloat16
    dtype: str = "auto"
    channels_last: bool = True
    #: the tiny autoencoder (TAESD: hub id or folder) of ``run.shading_encoder = "tiny_vae"``
    tiny_vae: str = "madebyollin/taesd"
    #: None, or a ``torch.compile`` mode for the UNet: "default", "reduce-overhead" (CUDA
    #: graphs), "max-autotune"; shapes are static in the loop, so it compiles once per run
    compile: str | None = None
    #: None, or a diffusers ControlNetModel (hub id or folder) conditioned on the rig's own facial
    #: landmarks (needs ``inputs.landmarks``): for SD 1.5 a MediaPipe-face ControlNet such as
    #: CrucibleAI/ControlNetMediaPipeFace (``optimizer/guidance/controlnet.py``)
    controlnet: str | None = None
    controlnet_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(
                f"guidance.method must be one of {', '.join(METHODS)}, got {self.method!r}"
            )
        if self.guidance_scale is None:  # the method's own scale when none was set
            self.guidance_scale = DEFAULT_GUIDANCE_SCALES[self.method]
        if not 0.0 <= self.min_step_percent < self.max_step_percent <= 1.0:
            raise ValueError(
                f"guidance timestep range must satisfy 0 <= min < max <= 1, "
                f"got {self.min_step_percent}..{self.max_step_percent}"
            )
        if self.weighting not in ("uniform", "dreamfusion"):
            raise ValueError(
                f"guidance.weighting must be 'uniform' (the paper's w = 1) or 'dreamfusion' "
                f"(w = 1 - alpha_bar_t), got {self.weighting!r}"
            )
        if self.anneal not in (None, "linear"):
            raise ValueError(f"guidance.anneal must be null or 'linear', got {self.anneal!r}")
        if self.compile not in (
            None,
            "default",
            "reduce-overhead",
            "max-autotune",
            "max-autotune-no-cudagraphs",
        ):
            raise ValueError(
                f"guidance.compile must be null, default, reduce-overhead or max-autotune, got {self.compile!r}"
            )
        if self.dtype not in ("auto", "float32", "float16", "bfloat16"):
            raise ValueError(
                f"guidance.dtype must be auto, float32, float16 or bfloat16, got {self.dtype!r}"
            )
        if not self.controlnet_scale >= 0:
            raise ValueError(
                f"guidance.controlnet_scale must not be negative, got {self.controlnet_scale!r}"
            )


class NoisePredictor(Protocol):
    """``(x_t (N, 4, h, w), t (N,), text embeddings (N, L, D)) -> predicted noise (N, 4, h, w)``."""

    alphas_cumprod: Tensor  # (T,)

    def __call__(self, x_t: Tensor, t: Tensor, embeddings: Tensor) -> Tensor: ...


class UNetNoisePredictor:
    """A diffusers ``UNet2DConditionModel`` as a noise predictor (no grad).

    It runs in the UNet's own dtype, or, with ``autocast`` (a half dtype), under
    ``torch.autocast``: float32 weights, matrix products and convolutions in half precision,
    normalisations and softmax in float32 (how Score Jacobian Chaining ran it).
    """

    def __init__(
        self,
        unet,
        alphas_cumprod: Tensor,
        prediction_type: str = "epsilon",
        autocast: torch.dtype | None = None,
    ) -> None:
        self.unet = unet
        self.prediction_type = prediction_type
        self.autocast = autocast
        self.alphas_cumprod = alphas_cumprod.to(
            unet.device
        )  # indexed every step: kept where the UNet is
        if prediction_type not in ("epsilon", "v_prediction"):
            raise ValueError(
                f"unsupported prediction_type {prediction_type!r} (epsilon or v_prediction)"
            )

    @torch.no_grad()
    def __call__(self, x_t: Tensor, t: Tensor, embeddings: Tensor, residuals=None) -> Tensor:
        """``residuals``: a ControlNet's ``(down block residuals, middle block residual)`` to add
        (:mod:`~optimizer.guidance.controlnet`), or None."""
        # under autocast the UNet takes any dtype; otherwise its own
        dtype = None if self.autocast is not None else self.unet.dtype
        extra = (
            {}
            if residuals is None
            else {
                "down_block_additional_residuals": [r.to(dtype or r.dtype) for r in residuals[0]],
                "mid_block_additional_residual": residuals[1].to(dtype or residuals[1].dtype),
            }
        )
        if self.autocast is not None:
            with torch.autocast(x_t.device.type, dtype=self.autocast):
                out = self.unet(x_t, t, encoder_hidden_states=embeddings, **extra).sample.to(
                    x_t.dtype
                )
        else:
            out = self.unet(
                x_t.to(dtype), t, encoder_hidden_states=embeddings.to(dtype), **extra
            ).sample.to(x_t.dtype)
        if self.prediction_type == "v_prediction":
            a = self.alphas_cumprod[t].to(x_t.dtype)[:, None, None, None]
            # v = sqrt(a) eps - sqrt(1 - a) x0  =>  eps = sqrt(a) v + sqrt(1 - a) x_t
            out = a.sqrt() * out + (1 - a).sqrt() * x_t
        return out


def noisy_latents(alphas_cumprod_t: Tensor, latents: Tensor, noise: Tensor) -> Tensor:
    """``x_t = sqrt(a_t) z + sqrt(1 - a_t) eps``: ``alphas_cumprod_t (B, 1, 1, 1)``, latents
    and noise ``(B, 4, h, w)`` (the latents detached: the UNet pass is not differentiated)."""
    return alphas_cumprod_t.sqrt() * latents.detach() + (1 - alphas_cumprod_t).sqrt() * noise


def guided_noise(
    predictor: NoisePredictor, x_t: Tensor, t: Tensor, uncond: Tensor, cond: Tensor, *more: Tensor
) -> tuple[Tensor, ...]:
    """``(eps_u, eps_c, *eps_more)`` ``(B, 4, h, w)``: the noise predictions at ``x_t``
    ``(B, 4, h, w)`` for each text embedding, in one batched UNet call (``K B`` rows for K
    embeddings). Embeddings are ``(1, L, D)`` or ``(B, L, D)``."""
    B = x_t.shape[0]
    rows = (uncond, cond, *more)
    embeddings = torch.cat([e.expand(B, -1, -1) for e in rows])
    out = predictor(torch.cat([x_t] * len(rows)), torch.cat([t] * len(rows)), embeddings)
    return tuple(out.chunk(len(rows)))


def sds_weight(alphas_cumprod_t: Tensor, weighting: str) -> Tensor:
    """``w(t)`` for ``a_t`` of any shape: 1 (``"uniform"``, the paper's) or ``1 - a_t``
    (``"dreamfusion"``)."""
    return (
        (1 - alphas_cumprod_t) if weighting == "dreamfusion" else torch.ones_like(alphas_cumprod_t)
    )


def perpendicular_negative(delta_c: Tensor, delta_n: Tensor, weight: Tensor) -> Tensor:
    """Perp-Neg: ``delta_c - w (delta_n - proj_{delta_c} delta_n)`` per view, for directions
    ``(B, 4, h, w)`` and weights ``(B,)`` (the projection over each view's latent)."""
    dims = tuple(range(1, delta_c.dim()))
    along = (delta_n * delta_c).sum(dims, keepdim=True) / (delta_c * delta_c).sum(
        dims, keepdim=True
    ).clamp(min=1e-20)
    return delta_c - weight.to(delta_c.dtype).reshape(-1, *[1] * len(dims)) * (
        delta_n - along * delta_c
    )


def sds_gradient(
    predictor: NoisePredictor,
    latents: Tensor,
    t: Tensor,
    noise: Tensor,
    uncond: Tensor,
    cond: Tensor,
    guidance_scale: float,
    weighting: str = "uniform",
    method: str = "sds",
    negative: Tensor | None = None,
    perp_negative: Tensor | None = None,
    perp_weight: Tensor | None = None,
) -> Tensor:
    """The distillation gradient ``(B, 4, h, w)`` of ``method`` for given timesteps and noise
    (module docstring): SDS ``w (eps_u + s delta_C - eps)``, CSD ``w s delta_C``, NFSD
    ``w (delta_D + s delta_C)`` with ``negative`` the embedding of delta_D's negative prompt;
    ``delta_C = eps_c - eps_u``, with Perp-Neg's ``perp_negative`` embeddings and ``perp_weight``
    ``(B,)`` its perpendicular negative removed (:func:`perpendicular_negative`). All rows in one
    UNet call. A non-finite UNet output stays non-finite: the loop's check rolls the step back
    instead of applying a zero gradient silently."""
    if method not in METHODS:
        raise ValueError(f"unknown distillation method {method!r} (one of {', '.join(METHODS)})")
    if method == "nfsd" and negative is None:
        raise ValueError("NFSD needs the negative prompt's embedding (negative=)")
    a = upload(predictor.alphas_cumprod, latents.device)[t].to(latents.dtype)[:, None, None, None]
    x_t = noisy_latents(a, latents, noise)
    rows = (
        [uncond, cond]
        + ([negative] if method == "nfsd" else [])
        + ([perp_negative] if perp_negative is not None else [])
    )
    eps = guided_noise(predictor, x_t, t, *rows)
    eps_u, eps_c = eps[0], eps[1]
    delta_c = eps_c - eps_u
    if perp_negative is not None:
        delta_c = perpendicular_negative(delta_c, eps[-1] - eps_u, perp_weight)
    if method == "nfsd":
        # one call for all rows (fixed shapes); the negative row is unused where t is small
        small = (t < NFSD_SMALL_T * len(predictor.alphas_cumprod))[:, None, None, None]
        delta_d = torch.where(small, eps_u, eps_u - eps[2])
        direction = delta_d + guidance_scale * delta_c
    elif method == "csd":
        direction = guidance_scale * delta_c
    else:
        direction = eps_u + guidance_scale * delta_c - noise
    return sds_weight(a, weighting) * direction


def sds_surrogate_loss(latents: Tensor, gradient: Tensor) -> Tensor:
    """``0.5 * sum (z - stopgrad(z - g))^2``, whose gradient with respect to ``z`` is ``g``."""
    target = (latents - gradient).detach()
    return 0.5 * ((latents - target) ** 2).sum()


def load_vae(source: str, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32):
    """The VAE of a Stable Diffusion checkpoint (hub id or folder), alone: decoding renders
    needs neither the UNet nor the text encoder."""
    from diffusers import AutoencoderKL

    check_model_folder(source, ("vae",), "Stable Diffusion")
    vae = load_component(
        source,
        "Stable Diffusion",
        lambda: AutoencoderKL.from_pretrained(source, subfolder="vae", torch_dtype=dtype),
    )
    return vae.to(device).eval().requires_grad_(False)


def load_tiny_vae(
    source: str, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
):
    """A diffusers ``AutoencoderTiny`` (TAESD: a distilled encoder into SD 1.x's scaled latent
    space, about a ninth of the SD VAE encoder's FLOPs at 512 px) from a hub id or folder."""
    from diffusers import AutoencoderTiny

    check_model_folder(source, ("config.json",), "tiny autoencoder")
    tiny = load_component(
        source,
        "tiny autoencoder",
        lambda: AutoencoderTiny.from_pretrained(source, torch_dtype=dtype),
    )
    return tiny.to(device).eval().requires_grad_(False)


def vae_encode(vae, images: Tensor) -> Tensor:
    """RGB ``(B, 3, H, W)`` in ``[0, 1]`` -> scaled latents ``(B, 4, H/8, W/8)``: the posterior
    mean of the SD VAE, or the latents of an ``AutoencoderTiny`` (already in that space)."""
    encoded = vae.encode((2 * images - 1).to(vae.dtype))
    latents = encoded.latent_dist.mean if hasattr(encoded, "latent_dist") else encoded.latents
    return (latents * vae.config.scaling_factor).to(images.dtype)


def vae_decode(vae, latents: Tensor) -> Tensor:
    """Scaled latents ``(B, 4, h, w)`` -> RGB ``(B, 3, 8h, 8w)`` in ``[0, 1]``."""
    image = vae.decode((latents / vae.config.scaling_factor).to(vae.dtype)).sample
    return ((image.to(latents.dtype) + 1) / 2).clamp(0, 1)


def _load_unet(config: GuidanceConfig, device: torch.device, dtype: torch.dtype):
    """``(scheduler, unet)`` of ``config.model`` (a hub id or folder), the UNet frozen on
    ``device`` with PyTorch's fused attention, channels-last and compiled where configured."""
    from diffusers import DDPMScheduler, UNet2DConditionModel

    source = config.model
    check_model_folder(source, SD_FOLDER, "Stable Diffusion")
    scheduler = load_component(
        source,
        "Stable Diffusion",
        lambda: DDPMScheduler.from_pretrained(source, subfolder="scheduler"),
    )
    unet = load_component(
        source,
        "Stable Diffusion",
        lambda: UNet2DConditionModel.from_pretrained(source, subfolder="unet", torch_dtype=dtype),
    )
    unet = unet.to(device).eval().requires_grad_(False)
    if config.channels_last and device.type == "cuda":
        unet = unet.to(memory_format=torch.channels_last)
    try:
        from diffusers.models.attention_processor import AttnProcessor2_0

        unet.set_attn_processor(AttnProcessor2_0())
    except (ImportError, AttributeError, ValueError):
        pass  # recent diffusers use SDPA by default
    if config.compile:
        unet = torch.compile(unet, mode=config.compile, dynamic=False)
    return scheduler, unet


class StableDiffusionGuidance:
    """SDS from a diffusers Stable Diffusion checkpoint (hub id or folder)."""

    def __init__(
        self, config: GuidanceConfig | None = None, device: torch.device | str = "cpu"
    ) -> None:
        self.config = config = config or GuidanceConfig()
        self.device = torch.device(device)
        self.dtype = resolve_dtype(config.dtype, self.device)
        scheduler, unet = _load_unet(config, self.device, self.dtype)
        alphas = scheduler.alphas_cumprod.to(torch.float32)
        self.num_train_timesteps = int(scheduler.config.num_train_timesteps)
        self.predictor: NoisePredictor = UNetNoisePredictor(
            unet, alphas, scheduler.config.prediction_type
        )
        if config.controlnet:  # the rig's landmarks steer the UNet (landmark-locked guidance)
            from .controlnet import ControlledNoisePredictor, load_controlnet

            self.predictor = ControlledNoisePredictor(
                self.predictor,
                load_controlnet(config.controlnet, self.device, self.dtype),
                config.controlnet_scale,
            )
        self.latent_channels = int(unet.config.in_channels)
        self._embeddings: dict[str, Tensor] = {}  # text -> (1, L, D)
        self._text = None  # (tokenizer, text_encoder), loaded on first prompt
        self._vae = None
        self._tiny_vae = None

    # -- text -------------------------------------------------------------------------------
    def full_prompt(self, prompt: str) -> str:
        return full_prompt(self.config.prompt_prefix, prompt)

    @property
    def unconditional_prompt(self) -> str:
        """The text of the unconditional row: the negative prompt for SDS and CSD, the empty
        prompt for NFSD (whose negative prompt has a row of its own)."""
        return "" if self.config.method == "nfsd" else self.config.negative_prompt

    @property
    def nfsd_negative_prompt(self) -> str:
        return self.config.negative_prompt or NFSD_NEGATIVE_PROMPT

    def _load_text(self):
        if self._text is None:
            from transformers import CLIPTextModel, CLIPTokenizer

            source = self.config.model
            tokenizer = load_component(
                source,
                "Stable Diffusion",
                lambda: CLIPTokenizer.from_pretrained(source, subfolder="tokenizer"),
            )
            encoder = load_component(
                source,
                "Stable Diffusion",
                lambda: CLIPTextModel.from_pretrained(
                    source, subfolder="text_encoder", torch_dtype=self.dtype
                ),
            )
            self._text = (tokenizer, encoder.to(self.device).eval().requires_grad_(False))
        return self._text

    @torch.no_grad()
    def _encode_text(self, texts: list[str]) -> Tensor:
        tokenizer, encoder = self._load_text()
        ids = tokenizer(
            texts,
            padding="max_length",
            max_length=tokenizer.model_max_length,
            truncation=True,
            return_tensors="pt",
        ).input_ids.to(self.device)
        return encoder(ids)[0].to(torch.float32)

    def _embedding(self, text: str) -> Tensor:
        """``(1, L, D)``: the embedding of ``text`` as it is, computed once."""
        if text not in self._embeddings:
            self._embeddings[text] = self._encode_text([text])
        return self._embeddings[text]

    def text_embeddings(self, prompt: str | Sequence[str]) -> tuple[Tensor, Tensor]:
        """``(uncond (1, L, D), cond)`` embeddings of the prefixed prompt, each text computed
        once; ``cond`` is ``(1, L, D)`` for one prompt, ``(B, L, D)`` for one prompt per view
        (view-dependent suffixes)."""
        prompts = [prompt] if isinstance(prompt, str) else list(prompt)
        conds = [self._embedding(self.full_prompt(p)) for p in prompts]
        cond = conds[0] if len(conds) == 1 else torch.cat(conds)
        return self._embedding(self.unconditional_prompt), cond

    def negative_embedding(self) -> Tensor:
        """``(1, L, D)``: NFSD's negative prompt (``nfsd_negative_prompt``)."""
        return self._embedding(self.nfsd_negative_prompt)

    def release_text_encoder(self) -> None:
        """Free the text encoder; cached embeddings stay usable."""
        self._text = None
        if self.device.type == "cuda":
            torch.cuda.empty_cache()

    # -- timesteps ----------------------------------------------------------------------------
    def timestep_range(self, progress: float = 0.0) -> tuple[int, int]:
        """Inclusive ``(min, max)`` training timesteps at ``progress`` in ``[0, 1]`` of the run."""
        c = self.config
        high = c.max_step_percent
        if c.anneal == "linear":
            high = c.max_step_percent + (c.anneal_max_step_percent - c.max_step_percent) * min(
                max(progress, 0.0), 1.0
            )
            high = max(high, c.min_step_percent)
        T = self.num_train_timesteps
        return int(c.min_step_percent * T), max(int(high * T), int(c.min_step_percent * T))

    def sample_timesteps(
        self, batch: int, progress: float = 0.0, generator: torch.Generator | None = None
    ) -> Tensor:
        low, high = self.timestep_range(progress)
        t = torch.randint(
            low,
            high + 1,
            (batch,),
            generator=generator,
            device=generator.device if generator is not None else "cpu",
        )
        return upload(t, self.device)

    # -- the loss -----------------------------------------------------------------------------
    def gradient(
        self,
        latents: Tensor,
        prompt: str | Sequence[str],
        t: Tensor,
        noise: Tensor,
        perp_negative: tuple[Sequence[str], Tensor] | None = None,
    ) -> Tensor:
        """The configured method's gradient (:func:`sds_gradient`); ``prompt``: one, or one per
        view; ``perp_negative``: Perp-Neg's negative prompt per view and weights ``(B,)``."""
        c = self.config
        uncond, cond = self.text_embeddings(prompt)
        negative = self.negative_embedding() if c.method == "nfsd" else None
        perp_embeddings = perp_weight = None
        if perp_negative is not None:
            texts, perp_weight = perp_negative
            perp_embeddings = self.text_embeddings(list(texts))[1]
            perp_weight = upload(torch.as_tensor(perp_weight, dtype=latents.dtype), latents.device)
        return sds_gradient(
            self.predictor,
            latents,
            t,
            noise,
            uncond,
            cond,
            c.guidance_scale,
            c.weighting,
            c.method,
            negative,
            perp_embeddings,
            perp_weight,
        )

    def prepare(self, prompt: str | Sequence[str]) -> list[str]:
        """Encode the prompt (or each of its view-dependent variants) once and free the text
        encoder: the loop needs only the embeddings. Returns a note for each prompt longer than
        the text encoder reads (CLIP's 77 tokens)."""
        tokenizer, _ = self._load_text()
        notes = []
        for p in [prompt] if isinstance(prompt, str) else list(prompt):
            ids = tokenizer(self.full_prompt(p), truncation=False).input_ids
            if len(ids) > tokenizer.model_max_length:
                kept = tokenizer.decode(
                    ids[1 : tokenizer.model_max_length - 1], skip_special_tokens=True
                )
                notes.append(
                    f"the prompt is {len(ids)} tokens; the text encoder reads only {tokenizer.model_max_length} "
                    f"(with its start and end tokens): {kept!r}; the rest is ignored"
                )
            self.text_embeddings(p)
        if self.config.method == "nfsd":
            self.negative_embedding()
        self.release_text_encoder()
        return notes

    def loss(
        self,
        latents: Tensor,
        prompt: str | Sequence[str],
        progress: float = 0.0,
        generator: torch.Generator | None = None,
        context=None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(surrogate loss, gradient, timesteps)`` for a batch of latents ``(B, 4, h, w)``
        (:class:`~optimizer.guidance.interface.Guidance`); ``prompt``: one for all views, or one
        per view; of the render ``context`` only Perp-Neg's ``perp_negative`` (when
        ``guidance.perp_neg`` > 0) and the ControlNet's ``control`` image (with
        ``guidance.controlnet``) are read."""
        B = latents.shape[0]
        t = self.sample_timesteps(B, progress, generator)
        noise = upload(
            torch.randn(
                latents.shape,
                generator=generator,
                dtype=latents.dtype,
                device=generator.device if generator is not None else "cpu",
            ),
            latents.device,
        )
        perp = context.perp_negative if context is not None and self.config.perp_neg > 0 else None
        if self.config.controlnet:
            control = context.control if context is not None else None
            if control is None:
                raise ValueError(
                    "guidance.controlnet needs each iteration's landmark image (inputs.landmarks)"
                )
            self.predictor.set_control(control)
        g = self.gradient(latents, prompt, t, noise, perp)
        return sds_surrogate_loss(latents, g), g, t

    # -- latents <-> images -------------------------------------------------------------------
    @property
    def vae(self):
        if self._vae is None:
            self._vae = load_vae(self.config.model, self.device, self.dtype)
        return self._vae

    @property
    def tiny_vae(self):
        if self._tiny_vae is None:
            self._tiny_vae = load_tiny_vae(self.config.tiny_vae, self.device, self.dtype)
        return self._tiny_vae

    def decode(self, latents: Tensor) -> Tensor:
        """Scaled latents ``(B, 4, h, w)`` -> RGB ``(B, 3, 8h, 8w)`` in ``[0, 1]``; differentiable."""
        return vae_decode(self.vae, latents)

    def encode(self, images: Tensor) -> Tensor:
        """RGB ``(B, 3, H, W)`` in ``[0, 1]`` -> scaled latents ``(B, 4, H/8, W/8)`` (the posterior mean)."""
        return vae_encode(self.vae, images)

    def encode_tiny(self, images: Tensor) -> Tensor:
        """:meth:`encode` approximated by the tiny autoencoder (``config.tiny_vae``)."""
        return vae_encode(self.tiny_vae, images)

    latents_to_rgb_linear = staticmethod(latents_to_rgb_linear)
    rgb_to_latents_linear = staticmethod(rgb_to_latents_linear)
