"""The paper's iteration as a recipe: one avatar's parts, its run state, and ``step``.

Each iteration, in the paper's order:

1. sample a camera (elevation 0, azimuth in [-30, 30], radius 0.7; or over 360 degrees with
   ``run.azimuth_mode = "full"`` and elevations in ``run.elevation_range``), an expression
   and pose, a background and the shading-cue weight ``alpha``;
2. render the latent-texture features (512 -> 64, hard rasterisation: no gradient to the
   geometry) and the textureless shading image, composite both over the background (in
   latent space) and blend ``alpha F + (1 - alpha) I``;
3. SDS (or ``guidance.method``'s CSD / NFSD) on the blend, with the prompt or, with
   ``run.view_prompts``, each view's front / side / back variant: its gradient reaches the
   texture ``T`` only;
4. in dual iterations: refresh the reference masks when due, then
   ``1000 L_seg + 0.5 L_off + 5000 L_lap + 5000 L_prior`` on the neutral avatar, into
   ``beta``, ``theta`` and ``C`` only;
5. step both optimisers (Adam: texture lr 8e-3, geometry lr 1e-4).

Losses stay on the device: nothing here waits for it. The run driver
(:class:`~optimizer.train.loop.Trainer`) loops, reads and checks the losses, checkpoints and
writes the bundle. Everything random comes from one generator in the run state, so a run that
is interrupted and resumed ends exactly where the uninterrupted run does.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffhead_formats.protocol import STAGE

from ..avatar import Avatar
from ..device import resolve_device, upload
from ..guidance.interface import Guidance, RenderContext
from ..guidance.prompts import PromptProcessor
from ..head import load_head_model, prepare_template
from ..head.flame_file import check_makes_bundle
from ..head.model import head_model_from_arrays
from ..landmarks import template_embedding
from ..render import (
    BackgroundDraw,
    Renderer,
    draw_backgrounds,
    render_backgrounds,
)
from ..render.camera import Camera
from ..render.rasterize import CandidateBudget
from .config import TrainConfig
from .geometry_objective import GeometryObjective
from .guard import StepFlags
from .latent_renderer import LatentRenderer
from .reference_masks import ReferenceMasks
from .reference_views import preview_grid
from .sampling import (
    ExpressionSampler,
    load_sequence,
    mask_azimuths,
    sample_azimuths,
    sample_elevations,
)
from .schedule import Schedule
from .state import RunState

__all__ = ["IterationDraw", "Recipe", "RenderContext", "Scene"]


@dataclasses.dataclass
class IterationDraw:
    """An iteration's random choices, drawn on the host from the run's generator."""

    camera: Camera  # on the host
    expression: Tensor  # (B, E)
    pose: Tensor  # (B, 5, 3)
    background: BackgroundDraw | None  # a fresh background per view, or
    background_index: Tensor | None  # (B,) long: backgrounds of the pool (run.background_pool)
    alpha: float  # the shading-cue blend weight
    mask_view: int | None  # the reference view of a dual iteration
    azimuth: Tensor | None = None  # (B,) degrees: the views' azimuths (for view-dependent prompts)


@dataclasses.dataclass
class Scene:
    """An iteration's draws on the device, what the renders are made of: the camera, expression
    and pose copied there, the backgrounds rendered; the host-side choices (alpha, azimuths, the
    mask view) stay in ``draw``. (Two stages, two types: the copies are made once, without
    waiting for the device.)"""

    draw: IterationDraw
    camera: Camera
    expression: Tensor  # (B, E)
    pose: Tensor  # (B, 5, 3)
    background: Tensor  # (B, 3, R, R) RGB
    background_latent: Tensor | None  # (B, 4, h, w) when pooled (encoded once per run), else None


class Recipe:
    """The paper's algorithm on one avatar: its parts, its run state
    (:class:`~optimizer.train.state.RunState`) and :meth:`step` as stage methods. Building one
    writes nothing; the diffusion model and the segmenter load at first use.

    Args:
        config: the run's settings (:func:`~optimizer.train.config.build_config`).
        guidance: a guidance to use instead of the configured Stable Diffusion
            (:class:`~optimizer.guidance.interface.Guidance`).
        segmenter: a segmenter to use instead of the configured one (``segment.kind``).
        progress: called with each ``stage`` and ``note`` event (``diffhead_formats.protocol``).
        timer: ``timer(stage)`` wraps each stage of :meth:`step` (``diffhead bench`` passes a
            StageTimer).
        abandonable: ``abandonable()`` wraps the part of :meth:`step` before the optimiser
            step, which a stop request may abandon (the run driver's signal handling).
    """

    def __init__(
        self,
        config: TrainConfig,
        guidance: Guidance | None = None,
        segmenter=None,
        progress: Callable[[dict], None] | None = None,
        timer: Callable[[str], Any] | None = None,
        abandonable: Callable[[], Any] | None = None,
    ) -> None:
        self.config = config
        self.device = resolve_device(config.run.device)
        self.progress = progress or (lambda event: None)
        self.timer = timer or _untimed
        self.abandonable = abandonable or contextlib.nullcontext
        self._guidance = guidance
        self._segmenter = segmenter
        notes: list[str] = []
        head, self.template = _template(config, self.announce_stage, notes)
        inputs = config.inputs
        #: the MediaPipe landmarks on the template (``inputs.landmarks``), or None
        self.landmarks = (
            template_embedding(inputs.landmarks, head, self.template) if inputs.landmarks else None
        )
        self.avatar = _initial_avatar(self.template, config, notes).to(self.device)
        self.renderer = Renderer(config.render)
        self.schedule = Schedule(config.schedule)
        self.prompts = PromptProcessor.from_config(config)
        sequence = load_sequence(inputs.sequence) if inputs.sequence else None
        self.sampler = ExpressionSampler(self.avatar.head.num_expression, sequence)
        #: the dual iterations' objective (its Laplacians, and L_anchor's target when opted in)
        self.objective = GeometryObjective(
            self.template, self.avatar.head.v_template, config.loss, self.device
        )
        self.texture_optim = _adam(self.avatar.texture_parameters(), config.optim.texture_lr)
        self.geometry_optim = _adam(self.avatar.geometry_parameters(), config.optim.geometry_lr)
        #: the parts whose ``state_dict`` is run state (``state.MODULE_KEYS``)
        self.modules = {
            "avatar": self.avatar,
            "texture_optim": self.texture_optim,
            "geometry_optim": self.geometry_optim,
        }
        c = config.run
        self.mask_azimuths = mask_azimuths(c.azimuth_mode, c.azimuth_range, c.mask_views)
        budgets = _budgets(config, self.device)
        self.state = RunState(torch.Generator().manual_seed(c.seed), budgets=budgets, notes=notes)
        self.flags = StepFlags(self.device)
        self.views = LatentRenderer(self)
        self.masks = ReferenceMasks(self)

    def announce_stage(self, message: str) -> None:
        """Say that a step of seconds outside the iterations starts (a ``stage`` event)."""
        self.progress({"event": STAGE, "message": message})

    def training_prompts(self) -> str | list[str]:
        """What the guidance is asked for (each encoded once before the loop, ``Guidance.prepare``)."""
        return self.prompts.training_prompts()

    # -- lazily built models --------------------------------------------------------------------
    @property
    def guidance(self) -> Guidance:
        if self._guidance is None:
            from ..guidance import StableDiffusionGuidance

            self.announce_stage(f"loading the diffusion model {self.config.guidance.model}")
            self._guidance = StableDiffusionGuidance(self.config.guidance, self.device)
        return self._guidance

    @property
    def segmenter(self):
        if self._segmenter is None:
            from ..guidance import build_segmenter

            self.announce_stage(f"loading the {self.config.segment.kind} segmenter")
            self._segmenter = build_segmenter(self.config.segment, self.device)
        return self._segmenter

    # -- one iteration ----------------------------------------------------------------------------
    def step(self, iteration: int | None = None) -> dict[str, Tensor | float]:
        """One iteration (the next, or ``iteration``: the benchmark repeats one). Losses come back
        as device tensors: nothing here waits for the GPU."""
        if iteration is not None:
            self.state.iteration = iteration
        i = self.state.iteration
        dual = self.schedule.geometry_step(i) is not None
        distil = not self.config.optim.freeze_texture  # `diffhead edit --keep texture`
        self.texture_optim.zero_grad(set_to_none=True)
        self.geometry_optim.zero_grad(set_to_none=True)
        # until the optimiser step a stop request may abandon the iteration; from the step on it
        # is finished first (its parameters and moments change together)
        with self.abandonable():
            # 1. every random choice of the iteration, on the host; then on the device
            with self.timer("draw"):
                draw = self.draw(i, dual)
            with self.timer("upload"):
                scene = self.upload(draw)
            # 2. renders, composited in latent space, blended with the shading cue
            latents, context = self.views.render(scene)
            # 3. SDS into the texture only
            losses = (
                self.distil_texture(latents, context, i)
                if distil
                else {"sds": torch.zeros((), device=self.device)}
            )
            # 4. in dual iterations: segmentation and regularisers into beta, theta and C only
            if dual:
                losses.update(self.geometry_losses(draw.mask_view, i))
        # 5. step both optimisers; a non-finite value is flagged on the device for the next check
        with self.timer("optimizer_step"):
            if distil:
                self.texture_optim.step()
            if dual:
                self.geometry_optim.step()
            total = losses["sds"] + losses["geometry"] if dual else losses["sds"]
            self.flags.step(total, self.avatar.parameters())
        self.state.iteration += 1
        losses["iteration"] = i
        return losses

    def draw(self, iteration: int, geometry: bool) -> IterationDraw:
        """The iteration's random choices from the run's generator, on the host (timesteps and
        noise are drawn by the guidance)."""
        c, B, generator = self.config.run, self.config.run.views_per_iteration, self.state.generator
        azimuth = sample_azimuths(B, c.azimuth_mode, c.azimuth_range, c.front_share, generator)
        elevation = sample_elevations(B, c.elevation, c.elevation_range, generator)
        expression, pose = self.sampler.sample(B, generator)
        background = index = None
        if self.views.pools_backgrounds:
            index = torch.randint(c.background_pool, (B,), generator=generator)
        else:
            background = draw_backgrounds(B, generator)
        alpha = self.schedule.alpha(iteration, torch.rand(1, generator=generator).item())
        mask_view = None
        if geometry:
            mask_view = int(torch.randint(len(self.mask_azimuths), (1,), generator=generator))
        # the camera's 4 x 4 matrices are host arithmetic too (~50 tiny operators): built here,
        # then sent to the device as two copies
        camera = self.renderer.camera(azimuth, elevation)
        return IterationDraw(camera, expression, pose, background, index, alpha, mask_view, azimuth)

    def upload(self, draw: IterationDraw) -> Scene:
        """The draws on the device (no waiting), backgrounds rendered or taken from the pool."""
        R = self.renderer.size
        camera = draw.camera.to(self.device)
        expression, pose = upload(draw.expression, self.device), upload(draw.pose, self.device)
        if draw.background_index is not None:
            pool, pool_latents = self.views.background_pool()
            index = upload(draw.background_index, self.device)
            background = render_backgrounds(pool[index], R, R)
            return Scene(draw, camera, expression, pose, background, pool_latents[index])
        background = render_backgrounds(draw.background.to(self.device), R, R)
        return Scene(draw, camera, expression, pose, background, None)

    def distil_texture(
        self, latents: Tensor, context: RenderContext, iteration: int
    ) -> dict[str, Tensor | float]:
        """SDS (``guidance.method``) on the blended latents, back-propagated into the texture ``T``
        only; the prompt per view with ``run.view_prompts``."""
        progress = iteration / max(self.config.schedule.iterations - 1, 1)
        views = self.prompts.for_views(context.azimuth)
        if views.perp_negative is not None:
            context = dataclasses.replace(context, perp_negative=views.perp_negative)
        with self.timer("sds_guidance"):
            sds, gradient, t = self.guidance.loss(
                latents, views.prompts, progress, self.state.generator, context
            )
            # counted, not zeroed: the check rolls the step back (docs/method.md)
            self.flags.guidance(gradient)
        with self.timer("backward"):
            sds.backward()
        return {
            "sds": sds.detach() / latents.shape[0],
            "alpha": context.alpha,
            "t": t.float().mean(),
        }

    def geometry_losses(self, mask_view: int, iteration: int) -> dict[str, Tensor]:
        """``1000 L_seg + 0.5 L_off + 5000 L_lap + 5000 L_prior`` on the neutral avatar against
        reference view ``mask_view`` (the masks refreshed first when due), back-propagated into
        beta, theta and C only."""
        av = self.avatar
        if self.schedule.refresh_masks(iteration) or self.state.reference_masks is None:
            with self.timer("mask_refresh"):
                self.masks.refresh()
        with self.timer("soft_silhouette"):
            rest = av.vertices()
            silhouette = self.renderer.silhouette(
                rest,
                av.head.faces,
                self.masks.cameras[mask_view],
                budget=self.state.budgets.get("silhouette"),
            )
        with self.timer("geometry_losses"):
            reference = self.masks.on_device()[mask_view : mask_view + 1]
            terms = self.objective(
                reference, silhouette, rest[0], av.rest_offsets(), av.prior_weights
            )
        with self.timer("backward"):
            terms["geometry"].backward()
        return {name: value.detach() for name, value in terms.items()}

    # -- run state, learning rates, previews -------------------------------------------------------
    def load_state(self, saved: dict[str, Any], resumed: bool) -> None:
        """Put run state back (``RunState.load_dict``): a checkpoint's (``resumed``: the
        background pool is encoded again, the optimisers' saved groups get the fused kernel
        back, the learning rates follow ``state.lr_scale``), or an abandoned iteration's start
        (a pool drawn inside it is dropped with its draw)."""
        self.state.load_dict(saved, self.modules)
        if resumed or self.state.pool_draw is None:
            self.views.forget_pool()
        if resumed:
            for optim in (self.texture_optim, self.geometry_optim):
                for group in optim.param_groups:
                    group["fused"] = True
            self.scale_learning_rates()

    def scale_learning_rates(self) -> None:
        """Both optimisers at ``state.lr_scale`` times their configured rates (``OptimConfig``)."""
        optim, scale = self.config.optim, self.state.lr_scale
        for parts, lr in (
            (self.texture_optim, optim.texture_lr),
            (self.geometry_optim, optim.geometry_lr),
        ):
            for group in parts.param_groups:
                group["lr"] = lr * scale

    def preview_grid(self) -> np.ndarray:
        """The preview image: decoded renders of the neutral avatar (``reference_views``)."""
        return preview_grid(
            self.avatar,
            self.renderer,
            self.guidance.decode,
            self.views.to_latent,
            self.config.run.decode_batch,
            self.device,
        )


def _template(config: TrainConfig, stage: Callable[[str], None], notes: list[str]):
    """The head model's arrays (``inputs.flame``, or the stand-in made in memory) and the
    template prepared from them: subdivided, the crown enlarged."""
    inputs = config.inputs
    stage("preparing the template (the head, its subdivision, the enlarged crown)")
    if inputs.flame is None:
        from ..head.standin import standin_head_arrays

        notes.append("no FLAME model given (--flame): using the built-in stand-in head")
        head = head_model_from_arrays(standin_head_arrays(), uv=inputs.uv, masks=inputs.masks)
    else:
        head = load_head_model(inputs.flame, uv=inputs.uv, masks=inputs.masks)
    # before the template: else only the bundle writer refuses it, at the end
    check_makes_bundle(head.arrays)
    return head.arrays, prepare_template(head.arrays, config.template)


def _initial_avatar(template, config: TrainConfig, notes: list[str]) -> Avatar:
    """The avatar's initial parameters, from the run's seed (or, with ``inputs.avatar_state``,
    another avatar's trained state: ``diffhead edit``)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.run.seed)
        avatar = Avatar(template, config.avatar)
    path = config.inputs.avatar_state
    if path:
        from ..bundle.avatar_state import load_avatar_state, read_avatar_state

        load_avatar_state(avatar, read_avatar_state(path), path)
        notes.append(f"started from the avatar state {path}")
    return avatar


def _budgets(config: TrainConfig, device: torch.device) -> dict[str, CandidateBudget]:
    """Fixed rasteriser sizes (no host-device sync) where a sync costs something, else none:
    ``RenderConfig.candidate_budget``."""
    h, kind = config.render.budget_headroom, config.render.candidate_budget
    if kind == "fixed" or (kind == "auto" and device.type == "cuda"):
        return {"render": CandidateBudget(h), "silhouette": CandidateBudget(h)}
    return {}


def _adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam as one fused kernel per step: its step counts stay on the device (the default
    implementation reads them on the host every step)."""
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def _untimed(stage: str) -> contextlib.nullcontext:
    return contextlib.nullcontext()
