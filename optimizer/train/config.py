"""The run's configuration: one dataclass per part, presets as plain data, overrides by path.

``TrainConfig.from_dict(d)`` builds every part with ``Part(**d[part])``, so an unknown key
fails with its dotted name. Presets (``PRESETS``):

- ``paper``: the paper's numbers (20,000 iterations, the 6k / 4k / 2k schedule, lr 8e-3 /
  1e-4, CFG 100 with unscaled SDS gradients (w(t) = 1), loss weights 1000 / 0.5 / 5000 /
  5000, 512 -> 64 renders, 61 mask views), the shading cue brought into latent space with the
  VAE encoder.
- ``fast``: 5,000 iterations with the same proportions (1,500 texture warm-up, then 1,000
  dual / 500 texture blocks, masks every 500 geometry iterations), the timestep range's upper
  end annealed from 0.98 to 0.5 with DreamFusion's weighting w(t) = 1 - alpha_bar_t (larger
  steps early, detail late, as in threestudio's configs), the shading cue through the linear latent map (no VAE pass per iteration), a
  1024 px baked texture.
- ``quality``: beyond the paper: the paper's schedule and sizes with NFSD at its
  nominal CFG 7.5 instead of SDS at CFG 100 (less saturation: ``docs/method.md``), DreamFusion's
  weighting with the timestep range annealed as ``fast``, and full-circle views (360 degrees,
  front-weighted) at elevations from -20 to 25 degrees (the bake's) with view-dependent
  prompts, so the back, sides and crown of the head are trained too; and L_seg's soft
  silhouette at the masks' own resolution (``render.silhouette_size = "mask"``)
  instead of the paper's 64 px upsampled, so that an outline is held where the masks put it. No ControlNet (landmark-locked guidance is not part of it yet).
- ``toy``: the miniature world (``docs/toy_world.md``): the paper's schedule shape
  and settings at the world's sizes (400 iterations, 128 px renders, 16 x 16 latents), with
  the world's shipped models (``TOY_WORLD_MODEL``) and background masks.
- ``smoke``: tiny sizes that finish on a 2-core CPU in about 15 s with the offline
  models: 24 iterations, 128 px renders to 16 px latents, 64 px texture, 5 mask views.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import types
import typing
from pathlib import Path
from typing import Any

from diffhead_formats.jsontext import loads as json_loads

from ..avatar import AvatarConfig
from ..guidance.sds import GuidanceConfig
from ..guidance.segment import SegmenterConfig
from ..head.template import TemplateConfig
from ..render.renderer import RenderConfig
from .presets import ABLATIONS, EDIT_FRACTION, KEEP_SETTINGS, PRESETS, TOY_WORLD_MODEL  # noqa: F401 (the presets' home: torch-free)
from .schedule import ScheduleConfig

__all__ = [
    "LossConfig",
    "OptimConfig",
    "RunConfig",
    "InputConfig",
    "TrainConfig",
    "PRESETS",
    "ABLATIONS",
    "AT_MOST",
    "RANGES",
    "build_config",
    "edit_config",
    "scaled_schedule",
    "load_config_file",
]


@dataclasses.dataclass
class LossConfig:
    seg: float = 1000.0
    offset: float = 0.5
    laplacian: float = 5000.0
    prior: float = 5000.0
    #: how L_prior reduces each vertex's Laplacian difference: "norm", its Euclidean norm (eq. 10's
    #: ``|.|``, the form of eq. 9's PyTorch3D L_lap), or "squared", its squared norm (``|.|^2``, the
    #: other reading of the supplement's "weighted L2 difference"); docs/method.md, Loss reductions
    prior_form: str = "norm"
    #: beyond the paper, opt-in (0: the paper's losses): the weight of L_anchor, the squared
    #: distance (m^2) of the eyeballs' centre at rest from the template's. Nothing in the paper's
    #: losses sees a translation of the whole head (L_off costs 0.005 for 1 cm of every
    #: vertex, the Laplacian terms nothing), so L_seg may meet its masks by sliding the head
    #: instead of shaping its crown (docs/toy_world.md, The geometry half); 1e5 makes a 1 cm
    #: slide cost 10, as 1 % of the mask's pixels wrong does under L_seg's 1000
    anchor: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.anchor < float("inf"):
            raise ValueError(f"loss.anchor must be 0 or a positive weight, got {self.anchor!r}")
        if self.prior_form not in ("norm", "squared"):
            raise ValueError(
                f"loss.prior_form must be 'norm' or 'squared', got {self.prior_form!r}"
            )


@dataclasses.dataclass
class OptimConfig:
    texture_lr: float = 8e-3
    geometry_lr: float = 1e-4
    #: after a non-finite step: roll back and multiply both learning rates by this
    nan_lr_factor: float = 0.5
    max_nan_rollbacks: int = 10
    #: `diffhead edit --keep texture`: no SDS and no texture step (the geometry iterations only)
    freeze_texture: bool = False


@dataclasses.dataclass
class InputConfig:
    #: FLAME .pkl/.npz; None = the built-in stand-in head
    flame: str | None = None
    uv: str | None = None
    masks: str | None = None
    #: FLAME parameter sequence .npz; None = the built-in expression sampler
    sequence: str | None = None
    #: a bundle's ``avatar_state.pt`` to start from instead of the initial avatar (`diffhead edit`)
    avatar_state: str | None = None
    #: FLAME -> MediaPipe landmark embedding .npz (``lmk_face_idx``, ``lmk_b_coords``,
    #: ``landmark_indices``; the FLAME site's ``mediapipe_landmark_embedding.npz``) for
    #: ``guidance.controlnet`` and the evaluation's landmark alignment
    landmarks: str | None = None


@dataclasses.dataclass
class RunConfig:
    seed: int = 0
    device: str = "auto"
    views_per_iteration: int = 1
    #: "range": azimuths uniform in azimuth_range (the paper's); "full": over 360 degrees, the
    #: front weighted (``optimizer/train/sampling.py``): a share ``front_share`` of the views
    #: uniform in azimuth_range, the rest uniform on the circle
    azimuth_mode: str = "range"
    azimuth_range: tuple[float, float] = (-30.0, 30.0)
    front_share: float = 0.5
    elevation: float = 0.0
    #: None: every view at ``elevation`` (the paper's 0); or [low, high] degrees: each view's
    #: elevation uniform in it (the ``quality`` preset: the bake's -20 to 25, so that the crown
    #: and the underside of the chin the bake looks at are trained too)
    elevation_range: tuple[float, float] | None = None
    #: DreamFusion's view-dependent prompts: ", front view" / ", side view" / ", back view"
    #: appended to the prompt by each view's azimuth
    view_prompts: bool = False
    #: reference mask views: azimuths spread evenly over azimuth_range (61 = every degree), or
    #: with azimuth_mode "full" over the circle
    mask_views: int = 61
    #: the one background every mask view is rendered over, at every refresh (RGB in [0, 1]):
    #: a neutral grey, SAM's usual photo background, never near a painted colour by chance
    #: (a random colour drawn per view could match the skin, and that view's mask was then
    #: refused). Training's backgrounds stay the supplement's random ones.
    mask_background: tuple[float, float, float] = (0.5, 0.5, 0.5)
    #: views rendered and VAE-decoded at a time for the mask refresh and previews (the SD
    #: VAE decoder's activations are 0.7-1.0 GB per 512 px image in float32, measured on the
    #: CPU, about half that in bf16: all 61 views at once would not fit)
    decode_batch: int = 4
    #: bring the shading image into latent space with "vae" (the SD VAE's encoder), "tiny_vae"
    #: (TAESD, ``guidance.tiny_vae``: its distilled approximation, a ninth of the FLOPs) or
    #: "linear" (the pseudo-inverse of the linear latent-to-RGB map: no network at all)
    shading_encoder: str = "vae"
    #: with an encoder network: this many backgrounds drawn and encoded once, one of them
    #: composited each iteration, so an iteration encodes only its shading image (the
    #: encoder's 512 px pass costs about 0.7 of the UNet pass's FLOPs); 0 = a fresh background
    #: encoded every iteration
    background_pool: int = 256
    checkpoint_every: int = 500
    preview_every: int = 1000
    log_every: int = 10
    bake_size: int = 2048
    bake_azimuths: tuple[float, ...] = (-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0, 180.0)
    bake_elevations: tuple[float, ...] = (-20.0, 0.0, 25.0)

    def __post_init__(self) -> None:
        if self.background_pool < 0:
            raise ValueError(
                f"run.background_pool must not be negative, got {self.background_pool}"
            )
        if not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", self.device):
            raise ValueError(
                f"run.device must be auto, cpu, cuda, cuda:N or mps, got {self.device!r}"
            )
        if len(self.azimuth_range) != 2 or not self.azimuth_range[0] < self.azimuth_range[1]:
            raise ValueError(
                f"run.azimuth_range must be [low, high] degrees with low < high, got {self.azimuth_range!r}"
            )
        if self.azimuth_mode not in ("range", "full"):
            raise ValueError(
                f"run.azimuth_mode must be 'range' (uniform in run.azimuth_range, the paper's) or 'full' "
                f"(360 degrees, front-weighted), got {self.azimuth_mode!r}"
            )
        if (
            self.azimuth_mode == "full"
            and not -180.0 <= self.azimuth_range[0] < self.azimuth_range[1] <= 180.0
        ):
            raise ValueError(
                f"run.azimuth_range is the front of run.azimuth_mode 'full' and must lie in [-180, 180] "
                f"degrees, got {list(self.azimuth_range)}"
            )
        if self.elevation_range is not None:
            if (
                len(self.elevation_range) != 2
                or not -90.0 < self.elevation_range[0] <= self.elevation_range[1] < 90.0
            ):
                raise ValueError(
                    f"run.elevation_range must be null or [low, high] degrees with -90 < low <= high < 90, "
                    f"got {self.elevation_range!r}"
                )
            self.elevation_range = tuple(self.elevation_range)
        if not 0.0 <= self.front_share <= 1.0:
            raise ValueError(f"run.front_share must be in [0, 1], got {self.front_share!r}")
        if not (self.bake_azimuths and self.bake_elevations):
            raise ValueError(
                "run.bake_azimuths and run.bake_elevations must each hold at least one angle"
            )
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"run.seed must be in [0, 2^63), got {self.seed}")
        if self.shading_encoder not in ("vae", "tiny_vae", "linear"):
            raise ValueError(
                f"run.shading_encoder must be 'vae', 'tiny_vae' or 'linear', got {self.shading_encoder!r}"
            )
        if len(self.mask_background) != 3 or not all(0.0 <= c <= 1.0 for c in self.mask_background):
            raise ValueError(
                f"run.mask_background must be [r, g, b] in [0, 1], got {self.mask_background!r}"
            )
        self.mask_background = tuple(self.mask_background)
        self.azimuth_range = tuple(self.azimuth_range)
        self.bake_azimuths = tuple(self.bake_azimuths)
        self.bake_elevations = tuple(self.bake_elevations)


#: the valid range of every number in the config: ``dotted key -> (low, high)``, each bound a
#: ``(value, closed)`` pair or None (unbounded; a float is finite anyway). Checked before
#: anything loads, so that a value that passes the types but cannot work (a zero blur, a
#: texture block of 0 iterations, a threshold of 2) is one line, not hours of a broken run.
#: :data:`AT_MOST` adds the memory bounds of counts and sizes beside it.
_CLOSED_0, _OPEN_0, _AT_1 = (0, True), (0, False), (1, True)
_UNIT = ((0, True), (1, True))
RANGES: dict[str, tuple[tuple[float, bool] | None, tuple[float, bool] | None]] = {
    "template.enlarge_strength": (_CLOSED_0, None),
    "template.enlarge_iterations": (_AT_1, None),
    "template.enlarge_spatial_sigma": (_OPEN_0, None),  # a Gaussian's width: 0 divides by zero
    "template.scalp_weight": (_CLOSED_0, None),
    "template.face_weight": (_CLOSED_0, None),
    "template.forehead_weight": (_CLOSED_0, None),
    "avatar.feature_dim": (_AT_1, None),
    "avatar.hidden": (_AT_1, None),
    "avatar.layers": (_AT_1, None),
    "avatar.offset_scale": (_CLOSED_0, None),
    "avatar.feature_init_std": (_CLOSED_0, None),
    "avatar.texture_size": (_AT_1, None),
    "avatar.texture_channels": (_AT_1, None),
    "avatar.texture_init_std": (_CLOSED_0, None),
    "render.render_size": ((8, True), None),
    "render.latent_size": (_AT_1, None),
    "render.fov": (_OPEN_0, (180, False)),  # degrees
    "render.radius": (_OPEN_0, None),  # metres: the camera at the head's centre sees nothing
    "render.silhouette_size": ((2, True), None),
    "render.sigma": (_OPEN_0, None),  # 0: a hard edge with no gradient (a NaN step)
    "render.faces_per_pixel": (_AT_1, None),
    "render.max_candidates": (_AT_1, None),
    "render.budget_headroom": (_AT_1, None),
    "guidance.guidance_scale": (_CLOSED_0, None),
    "guidance.perp_neg": (_CLOSED_0, None),
    "guidance.min_step_percent": _UNIT,
    "guidance.max_step_percent": _UNIT,
    "guidance.anneal_max_step_percent": _UNIT,
    "guidance.controlnet_scale": (_CLOSED_0, None),
    "segment.batch_size": (_AT_1, None),
    "segment.threshold": _UNIT,
    "segment.max_background_fraction": _UNIT,
    "segment.max_frame_fraction": _UNIT,
    "segment.max_coverage_ratio": (_OPEN_0, None),
    "schedule.iterations": (_AT_1, None),
    "schedule.texture_warmup": (_CLOSED_0, None),
    "schedule.dual_block": (_AT_1, None),
    "schedule.texture_block": (
        _CLOSED_0,
        None,
    ),  # 0: dual steps only after the warm-up (a short run scaled)
    "schedule.mask_every": (_AT_1, None),
    "schedule.alpha_ramp": (_CLOSED_0, None),
    "schedule.alpha_min": _UNIT,
    "schedule.alpha_max": _UNIT,
    "loss.seg": (_CLOSED_0, None),
    "loss.offset": (_CLOSED_0, None),
    "loss.laplacian": (_CLOSED_0, None),
    "loss.prior": (_CLOSED_0, None),
    "optim.texture_lr": (_CLOSED_0, None),
    "optim.geometry_lr": (_CLOSED_0, None),
    "optim.nan_lr_factor": (_OPEN_0, (1, True)),
    "optim.max_nan_rollbacks": (_AT_1, None),
    "run.seed": (_CLOSED_0, ((1 << 63) - 1, True)),
    "run.views_per_iteration": (_AT_1, None),
    "run.front_share": _UNIT,
    "run.elevation": ((-90, True), (90, True)),  # degrees
    "run.mask_views": (_AT_1, None),
    "run.decode_batch": (_AT_1, None),
    "run.background_pool": (_AT_1, None),
    "run.checkpoint_every": (_AT_1, None),
    "run.preview_every": (_AT_1, None),
    "run.log_every": (_AT_1, None),
    "run.bake_size": (_AT_1, None),
}


def _range_phrase(low, high) -> str:
    """What a value must do: ``"be at least 1"``, ``"not be negative"``, ``"be in (0, 1]"``."""
    if high is None and low in (_AT_1, _CLOSED_0):
        return "be at least 1" if low == _AT_1 else "not be negative"
    return f"be in {_range_text(low, high)}"


def _range_text(low, high) -> str:
    left = "(-inf" if low is None else f"{'[' if low[1] else '('}{low[0]:g}"
    right = "inf)" if high is None else f"{high[0]:g}{']' if high[1] else ')'}"
    return f"{left}, {right}"


def _in_range(value: float, low, high) -> bool:
    if low is not None and not (value >= low[0] if low[1] else value > low[0]):
        return False
    return high is None or (value <= high[0] if high[1] else value < high[0])


#: upper bounds on every count and size that sets how much memory or time a run asks for:
#: ``dotted key -> (limit, why)``, each well above what the product needs (the paper's value,
#: and the largest the presets use, in the reason), so that a typo (100000 for 1000) is one line
#: before anything loads instead of an allocation traceback or the kernel's OOM killer. The
#: "Size limits" table of docs/cli.md is this one.
AT_MOST: dict[str, tuple[int, str]] = {
    "schedule.iterations": (1_000_000, "the paper runs 20,000"),
    "run.views_per_iteration": (
        16,
        "the paper renders 1 view an iteration; each is a 512 px render and a UNet row",
    ),
    "run.mask_views": (
        720,
        "the paper uses 61 (every degree of [-30, 30]); 720 is every half degree all round",
    ),
    "run.decode_batch": (64, "4 views a decode take about 4 GB of VAE activations"),
    "run.bake_size": (8192, "the paper's texture is 2048 px; 8192 px is the largest engines take"),
    "run.background_pool": (4096, "256 encoded backgrounds is the default"),
    "run.bake_azimuths": (360, "the default bakes from 8 azimuths"),
    "run.bake_elevations": (180, "the default bakes from 3 elevations"),
    "avatar.texture_size": (4096, "the paper's latent texture is 512 texels"),
    "avatar.feature_dim": (1024, "32 features a vertex by default"),
    "avatar.hidden": (4096, "the offset MLP is 128 wide by default"),
    "avatar.layers": (32, "the offset MLP has 3 layers by default"),
    "render.render_size": (2048, "Stable Diffusion 1.5 renders at 512 px"),
    "render.latent_size": (256, "Stable Diffusion 1.5's latents are 64 px"),
    "render.silhouette_size": (2048, "the paper's silhouettes are 64 px"),
    "render.faces_per_pixel": (1024, "75 faces a pixel by default"),
    "render.max_candidates": (
        1 << 28,
        "the rasteriser's chunk is 2^22 face-pixel pairs by default",
    ),
    "segment.batch_size": (64, "Segment Anything takes 1 view at a time by default"),
    "template.enlarge_iterations": (10_000, "the enlarged template takes 80 smoothing iterations"),
}


def check_types(section: str, part: type, values: dict[str, Any]) -> None:
    """Every value of ``values`` (a config section's dict) of the type its field declares
    (``int``, ``float``, ``str``, ``bool``, tuples, ``X | None``, nested parts), before any part is
    built: ``ValueError`` naming the dotted key, what was expected and what was found."""
    hints = typing.get_type_hints(part)
    for key, value in values.items():
        if key in hints and not _matches(value, hints[key], f"{section}.{key}"):
            raise ValueError(
                f"config: {section}.{key} must be {_describe(hints[key])}, found {_shown(value)} "
                f"({type(value).__name__})"
            )


def _shown(value: Any, limit: int = 200) -> str:
    """``repr(value)`` for a message, at most ``limit`` characters (a value may be a whole file)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _matches(value: Any, annotation: Any, where: str) -> bool:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a, where) for a in args)
    if annotation is type(None):
        return value is None
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation is float:
        return (
            isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        )
    if annotation is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0], where) for v in value)
        return len(value) == len(args) and all(_matches(v, a, where) for v, a in zip(value, args))
    if dataclasses.is_dataclass(annotation):
        if isinstance(value, annotation):
            return True
        if not isinstance(value, dict):
            return False
        check_types(where, annotation, value)
        return True
    return True  # an annotation this check does not know: the part's own checks decide


def _describe(annotation: Any) -> str:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args)
    if annotation is type(None):
        return "null"
    if origin is tuple:
        plural = {bool: "booleans", int: "integers", float: "finite numbers", str: "strings"}.get(
            args[0], "values"
        )
        return (
            f"a list of {plural}"
            if len(args) == 2 and args[1] is Ellipsis
            else f"a list of {len(args)} {plural}"
        )
    if dataclasses.is_dataclass(annotation):
        return "a section (a JSON object)"
    return {
        bool: "true or false",
        int: "an integer",
        float: "a finite number",
        str: "a string",
    }.get(annotation, getattr(annotation, "__name__", str(annotation)))


def _check_ranges(parts: dict[str, Any]) -> None:
    for path, (limit, why) in AT_MOST.items():
        section, key = path.split(".")
        value = getattr(parts[section], key)
        if isinstance(value, str):  # a named size ("mask"): bounded by the size it names
            continue
        count = len(value) if isinstance(value, (tuple, list)) else value
        if count > limit:
            what = (
                f"{path} holds {count} values"
                if isinstance(value, (tuple, list))
                else f"{path} is {value!r}"
            )
            raise ValueError(f"config: {what}, more than the {limit} it may be ({why})")
    for path, (low, high) in RANGES.items():
        section, key = path.split(".")
        value = getattr(parts[section], key)
        if isinstance(value, (int, float)) and not _in_range(value, low, high):
            raise ValueError(f"config: {path} must {_range_phrase(low, high)}, found {value!r}")
    render, run = parts["render"], parts["run"]
    if run.shading_encoder != "linear" and render.render_size != 8 * render.latent_size:
        raise ValueError(
            f"config: render.render_size ({render.render_size}) must be 8 x render.latent_size "
            f"({render.latent_size}) with run.shading_encoder {run.shading_encoder!r}: Stable "
            "Diffusion's autoencoders map 8 pixels to one latent (512 -> 64)"
        )
    if parts["guidance"].perp_neg > 0 and not run.view_prompts:
        raise ValueError(
            f"config: guidance.perp_neg ({parts['guidance'].perp_neg!r}) needs run.view_prompts = true: "
            "its negative is the prompt's front view, against the side and back views' prompts"
        )
    if parts["guidance"].controlnet and not parts["inputs"].landmarks:
        raise ValueError(
            f"config: guidance.controlnet ({parts['guidance'].controlnet!r}) needs inputs.landmarks: the "
            "ControlNet is conditioned on the rig's own landmarks (a FLAME -> MediaPipe embedding .npz)"
        )

    if not 0 < render.fov < 180:
        raise ValueError(f"config: render.fov must be in (0, 180) degrees, found {render.fov!r}")
    if parts["avatar"].texture_channels != 4:
        raise ValueError(
            f"config: avatar.texture_channels must be 4 (Stable Diffusion's latent channels), "
            f"found {parts['avatar'].texture_channels!r}"
        )


_PARTS = {
    "inputs": InputConfig,
    "template": TemplateConfig,
    "avatar": AvatarConfig,
    "render": RenderConfig,
    "guidance": GuidanceConfig,
    "segment": SegmenterConfig,
    "schedule": ScheduleConfig,
    "loss": LossConfig,
    "optim": OptimConfig,
    "run": RunConfig,
}


@dataclasses.dataclass
class TrainConfig:
    prompt: str
    preset: str = "paper"
    inputs: InputConfig = dataclasses.field(default_factory=InputConfig)
    template: TemplateConfig = dataclasses.field(default_factory=TemplateConfig)
    avatar: AvatarConfig = dataclasses.field(default_factory=AvatarConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    guidance: GuidanceConfig = dataclasses.field(default_factory=GuidanceConfig)
    segment: SegmenterConfig = dataclasses.field(default_factory=SegmenterConfig)
    schedule: ScheduleConfig = dataclasses.field(default_factory=ScheduleConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    run: RunConfig = dataclasses.field(default_factory=RunConfig)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        unknown = set(d) - set(_PARTS) - {"prompt", "preset"}
        if unknown:
            sections = set(_PARTS) | {"prompt", "preset"}
            raise ValueError(
                f"unknown config section(s): {', '.join(_with_suggestion('', k, sections) for k in sorted(unknown))}"
            )
        if not isinstance(d.get("prompt"), str) or not d["prompt"].strip():
            raise ValueError("config: 'prompt' must be a non-empty string")
        try:
            d["prompt"].encode("utf-8")
        except UnicodeEncodeError as exc:  # argv bytes that were not UTF-8 arrive as surrogates
            bad = d["prompt"][exc.start : exc.end].encode("utf-8", "surrogateescape")
            raise ValueError(
                f"config: the prompt is not valid UTF-8 text (bytes {bad!r} at character "
                f"{exc.start}); write it in UTF-8"
            ) from None
        parts = {}
        for name, part in _PARTS.items():
            values = d.get(name) or {}
            if not isinstance(values, dict):
                raise ValueError(
                    f"config: {name} must be a section (a JSON object), found {_shown(values)}"
                )
            fields = {f.name for f in dataclasses.fields(part)}
            bad = set(values) - fields
            if bad:
                raise ValueError(
                    f"unknown config key(s): {', '.join(_with_suggestion(name, k, fields) for k in sorted(bad))}"
                )
            check_types(name, part, values)
            parts[name] = part(**values)
        _check_ranges(parts)
        return cls(prompt=d["prompt"], preset=d.get("preset", "paper"), **parts)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


def _merge(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _parse_value(text: str) -> Any:
    try:
        return json_loads(text)
    except json.JSONDecodeError:
        return text


#: the schedule lengths that scale with the iteration count (``scaled_schedule``)
SCALED_SCHEDULE_KEYS = ("texture_warmup", "dual_block", "texture_block", "mask_every", "alpha_ramp")


def scaled_schedule(preset: str, iterations: int) -> dict[str, int]:
    """``preset``'s schedule for ``iterations`` iterations in the same proportions: every
    length scaled by ``iterations / the preset's iterations`` (blocks and the mask interval at
    least 1)."""
    from .schedule import ScheduleConfig

    reference = ScheduleConfig(
        **{**PRESETS["paper"].get("schedule", {}), **PRESETS[preset].get("schedule", {})}
    )
    factor = iterations / reference.iterations
    out = {
        key: max(
            1 if key in ("dual_block", "mask_every") else 0, round(getattr(reference, key) * factor)
        )
        for key in SCALED_SCHEDULE_KEYS
    }
    return {**out, "iterations": iterations}


def load_config_file(path: str) -> dict[str, Any]:
    """A ``--config`` JSON file: an object of sections (the saved config's layout)."""
    from pathlib import Path

    try:
        data = json_loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"--config {path}: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(
            f"--config {path}: expected a JSON object of sections (as a bundle's avatar.json "
            f"'config'), found a {type(data).__name__}"
        )
    return data


def build_config(
    prompt: str,
    preset: str = "paper",
    file: dict | None = None,
    overrides: list[str] | dict[str, Any] | None = None,
    ablate: tuple[str, ...] | list[str] = (),
    iterations: int | None = None,
) -> TrainConfig:
    """The run's configuration, built the same way from Python, the command line and Blender.

    Applied in order: the preset, a config file's dict, ``iterations`` with the preset's
    schedule scaled to it (:func:`scaled_schedule`), the overrides, the ablations. Every setting
    given is applied: an override of a scaled schedule length wins over the scaling, and
    ``iterations`` with a ``schedule.iterations`` override is refused (one would be ignored).

    Args:
        prompt: what the avatar should be ("a zombie").
        preset: one of :data:`PRESETS` ("paper", "fast", "quality", "toy", "smoke").
        file: a config file's content, ``{"section": {"key": value}}``.
        overrides: ``"section.key=value"`` strings (JSON values) or ``{"section.key": value}``.
        ablate: parts of the method to switch off (:data:`ABLATIONS`: "seg", "schedule",
            "shading").
        iterations: the run's length, the preset's schedule scaled to it.

    Returns:
        The checked :class:`TrainConfig`.

    Raises:
        ValueError: an unknown preset, section, key or value, naming it (with a did-you-mean).
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    d = _merge({"prompt": prompt, "preset": preset}, PRESETS[preset])
    if file:
        d = _merge(d, file)
    items = (
        list(overrides.items())
        if isinstance(overrides, dict)
        else [
            (o.split("=", 1)[0], _parse_value(o.split("=", 1)[1]))
            for o in (overrides or [])
            if "=" in o
        ]
    )
    for o in [] if isinstance(overrides, dict) else overrides or []:
        if "=" not in o:
            raise ValueError(f"override {o!r} must look like section.key=value")
    if iterations is not None:
        given = next((value for path, value in items if path == "schedule.iterations"), None)
        if given is not None:
            raise ValueError(
                f"the iterations are given twice: {iterations} (--iterations, or an edit's share of its "
                f"source's) and schedule.iterations={json.dumps(given)}; give --iterations N alone "
                "(the schedule is scaled to it)"
            )
        items = [
            (f"schedule.{k}", v) for k, v in scaled_schedule(preset, iterations).items()
        ] + items
    for name in ablate:
        if name not in ABLATIONS:
            raise ValueError(f"unknown ablation {name!r}; choose from {', '.join(ABLATIONS)}")
        items.append(ABLATIONS[name])
    for path, value in items:
        section, _, key = path.partition(".")
        if not key:
            raise ValueError(f"override {path!r} must name section.key")
        d.setdefault(section, {})
        if not isinstance(d[section], dict):
            raise ValueError(f"override {path!r}: {section} is not a section")
        d[section][key] = value
    d["prompt"] = prompt
    return TrainConfig.from_dict(d)


def _with_suggestion(section: str, key: str, known) -> str:
    """``section.key``, with the nearest known name when one is close: in its own section, else
    in another (so that a mistyped ``run.iteratons`` says more than that it is unknown: it is
    ``schedule.iterations``)."""
    import difflib

    name = f"{section}.{key}" if section else key
    close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.75)
    if close:
        return f"{name} (did you mean {section + '.' if section else ''}{close[0]}?)"
    if section:
        elsewhere = {
            f.name: other for other, part in _PARTS.items() for f in dataclasses.fields(part)
        }
        close = difflib.get_close_matches(key, sorted(elsewhere), n=1, cutoff=0.75)
        if close:
            return f"{name} (did you mean {elsewhere[close[0]]}.{close[0]}?)"
    return name


def edit_config(
    prompt: str,
    source: dict,
    avatar_state: str | Path,
    keep: str | None = None,
    iterations: int | None = None,
    overrides=(),
) -> TrainConfig:
    """``diffhead edit``'s config: the source bundle's resolved config ``source`` (its head model,
    template, sizes, seed) with the new ``prompt``, starting from ``avatar_state``, ``keep``'s
    settings (:data:`KEEP_SETTINGS`), then ``overrides``; ``iterations`` default
    :data:`EDIT_FRACTION` of the source run's, its schedule scaled."""
    base = dict(source)
    preset = base.pop("preset", "paper")
    base.pop("prompt", None)
    total = int(base.get("schedule", {}).get("iterations", 0)) or 1
    if iterations is None:
        iterations = max(1, round(total * EDIT_FRACTION))
    settings = [
        f"inputs.avatar_state={json.dumps(str(avatar_state))}",
        *KEEP_SETTINGS[keep],
        *overrides,
    ]
    return build_config(prompt, preset, base, settings, iterations=iterations)
