"""The optimisation: one run from a prompt to an avatar bundle.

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
5. step both optimisers (Adam: texture lr 8e-3, geometry lr 1e-4). Losses stay on the device;
   every ``run.log_every`` iterations they are read (a host-device sync; the other is each
   mask refresh, which reads the masks' counts) and,
   if a loss or parameter went non-finite since the last check, the run rolls back to the
   state of that check and lowers the learning rates.

Everything random comes from one generator whose state is checkpointed, so a run that is
interrupted and resumed ends exactly where the uninterrupted run does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from diffhead_formats.layout import CHECKPOINT_FILE, run_folder
from diffhead_formats.protocol import DONE, NOTE, PROGRESS, ROLLBACK, STAGE

from ..avatar import Avatar
from ..device import resolve_device, upload
from ..guidance.interface import Guidance, RenderContext
from ..guidance.latent import rgb_to_latents_linear
from ..guidance.prompts import PromptProcessor
from ..head import load_head_model, prepare_template
from ..head.flame_file import check_makes_bundle
from ..landmarks import LandmarkAnnotator, template_embedding
from ..outputs import RUN_MARKER, clean_run_dir, make_run_dir
from ..render import (
    BackgroundDraw,
    Renderer,
    composite,
    downsample,
    draw_backgrounds,
    render_backgrounds,
)
from ..render.camera import Camera
from ..render.rasterize import CandidateBudget
from .checkpoint import CheckpointError, check_outputs, read_checkpoint, write_checkpoint
from .config import TrainConfig
from .guard import StepFlags
from .lifecycle import claim_outputs, handling_stop_signals
from .losses import laplacian_loss, laplacian_matrix, offset_loss, prior_loss, segmentation_loss
from .reference_views import decoded_views, preview_grid, segment_views, write_png
from .sampling import (
    ExpressionSampler,
    load_sequence,
    mask_azimuths,
    sample_azimuths,
    sample_elevations,
)
from .schedule import Schedule
from .state import SNAPSHOT_KEYS, RunState

__all__ = ["IterationDraw", "RenderContext", "Scene", "Trainer", "RunInterrupted"]


class RunInterrupted(Exception):
    """SIGINT/SIGTERM (Windows: also SIGBREAK, the panel's Cancel): the run stopped after checkpointing;
    ``--resume`` continues it."""


class _IterationAbandoned(BaseException):
    """Raised by the signal handler inside an iteration's renders and guidance (a
    ``BaseException``, so that no ``except Exception`` on the way swallows it): the run stops
    now instead of at the iteration's end (minutes at the paper's sizes on a CPU)."""


#: what an iteration changes before its optimiser step besides gradients: restored when the
#: iteration is abandoned, so that the state is the last iteration boundary's and a resumed run
#: draws what an uninterrupted one would
ABANDON_KEYS = (
    "generator",
    "pool_draw",
    "reference_masks",
    "guidance_nonfinite",
    "mask_fallbacks",
    "mask_background_rejections",
    "notes",
)


@dataclasses.dataclass
class IterationDraw:
    """An iteration's random choices, drawn on the host from the run's generator."""

    camera: Camera  # on the host
    expression: Tensor  # (B, E)
    pose: Tensor  # (B, 5, 3)
    background: BackgroundDraw | None  # a fresh background per view, or
    background_index: (
        Tensor | None
    )  # (B,) long: backgrounds of the encoded pool (run.background_pool)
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


class Trainer:
    """One run: its parts (head template, avatar, renderer, guidance, segmenter, optimisers),
    its :class:`~optimizer.train.state.RunState`, and the loop. ``step`` is the paper's
    iteration as a recipe of stage methods; ``run`` loops, checks, checkpoints and writes the
    bundle.

    Args:
        config: the run's settings (:func:`~optimizer.train.config.build_config`).
        out: the bundle folder to write; its checkpoints and previews go to ``OUT.run/``.
        guidance: a guidance to use instead of the configured Stable Diffusion
            (:class:`~optimizer.guidance.interface.Guidance`).
        segmenter: a segmenter to use instead of the configured one (``segment.kind``).
        progress: called with each progress event (``diffhead_formats.protocol``: progress,
            note, stage, rollback, done).
        overwrite: replace another avatar's bundle at ``out`` and discard a pending checkpoint.
        timer: ``timer(stage)`` wraps each stage of ``step`` (``diffhead bench`` passes a
            StageTimer).

    Raises:
        OutputError: ``out`` holds something the output policy does not let this run replace
            (checked before anything is loaded).
    """

    def __init__(
        self,
        config: TrainConfig,
        out: str | Path,
        guidance: Guidance | None = None,
        segmenter=None,
        progress: Callable[[dict], None] | None = None,
        overwrite: bool = False,
        timer: Callable[[str], Any] | None = None,
    ) -> None:
        self.config = config
        self.out = Path(os.path.abspath(out))  # "--out ." by its name
        self.run_dir = run_folder(self.out)
        self.checkpoint_path = self.run_dir / CHECKPOINT_FILE
        self.overwrite = (
            overwrite  # replace another avatar's bundle at ``out``, discard a pending checkpoint
        )
        # the output policy first, before anything is loaded or written (``run`` checks again under the lock)
        check_outputs(self.out, config, resume=None, overwrite=overwrite)
        self.device = resolve_device(config.run.device)
        self.progress = progress or (lambda event: None)
        self.timer = timer or _untimed
        self._guidance = guidance
        self._segmenter = segmenter
        self._stop_signal: int | None = None
        self._finishing = False  # in the final write: a signal is deferred (``_on_signal``)
        self._in_run = False  # ``run``'s loop: a signal inside an iteration's renders abandons it
        self._abandonable = False  # now in such a part of an iteration (``step``)
        self.latest_preview: str | None = None
        notes: list[str] = []

        # -- the parts -----------------------------------------------------------------------
        inputs = config.inputs
        head_path = inputs.flame
        if head_path is None:
            from ..head.standin import write_standin_head

            created = make_run_dir(
                self.run_dir
            )  # marked as ours before anything is written into it
            try:
                head_path = write_standin_head(self.run_dir / "standin" / "head.pkl")
            except BaseException:  # a full disk: no half-made run folder left
                if created:
                    clean_run_dir(self.run_dir)
                raise
            notes.append("no FLAME model given (--flame): using the built-in stand-in head")
        self._stage("preparing the template (the head, its subdivision, the enlarged crown)")
        head = load_head_model(head_path, uv=inputs.uv, masks=inputs.masks)
        check_makes_bundle(
            head.arrays
        )  # before the template: else only the bundle writer refuses it, at the end
        self.template = prepare_template(head.arrays, config.template)
        #: the MediaPipe landmarks on the template (``inputs.landmarks``), or None
        self.landmarks = (
            template_embedding(inputs.landmarks, head.arrays, self.template)
            if inputs.landmarks
            else None
        )
        #: the ControlNet's conditioning image of each view (``guidance.controlnet``), or None
        self._annotator = (
            LandmarkAnnotator(self.landmarks, 8 * config.render.latent_size, self.device)
            if config.guidance.controlnet
            else None
        )
        with torch.random.fork_rng(devices=[]):  # the initial parameters follow the run's seed
            torch.manual_seed(config.run.seed)
            self.avatar = Avatar(self.template, config.avatar).to(self.device)
        if inputs.avatar_state:  # `diffhead edit`: continue from another avatar's trained state
            from ..bundle.avatar_state import load_avatar_state, read_avatar_state

            load_avatar_state(
                self.avatar, read_avatar_state(inputs.avatar_state), inputs.avatar_state
            )
            notes.append(f"started from the avatar state {inputs.avatar_state}")
        self.renderer = Renderer(config.render)
        self.schedule = Schedule(config.schedule)
        self.prompts = PromptProcessor.from_config(config)
        sequence = load_sequence(inputs.sequence) if inputs.sequence else None
        self.sampler = ExpressionSampler(self.avatar.head.num_expression, sequence)
        self.laplacian = laplacian_matrix(
            self.template.head.faces, self.avatar.head.num_vertices, self.device
        )
        #: L_anchor's vertices (the eyeballs) and their centre on the template, when opted in
        self._anchor = None
        if config.loss.anchor > 0:
            eyes = self.template.head.regions.get("eyeballs")
            if eyes is None or not eyes.any():
                raise ValueError(
                    "loss.anchor holds the eyeballs' centre, and this head has no eyeballs "
                    "(separate closed meshes, as FLAME's): leave loss.anchor at 0"
                )
            index = torch.as_tensor(np.flatnonzero(eyes))
            centre = torch.as_tensor(
                self.template.enlarged_vertices[eyes].mean(0), dtype=torch.float32
            )
            self._anchor = (upload(index, self.device), upload(centre, self.device))
        with torch.no_grad():
            self.base_laplacian = self.laplacian @ self.avatar.head.v_template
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
        self._mask_cameras = self.renderer.camera(self.mask_azimuths, 0.0, device=self.device)
        # fixed rasteriser sizes (no host-device sync) where a sync costs something: see RenderConfig
        h = config.render.budget_headroom
        fixed = config.render.candidate_budget == "fixed" or (
            config.render.candidate_budget == "auto" and self.device.type == "cuda"
        )
        budgets = {"render": CandidateBudget(h), "silhouette": CandidateBudget(h)} if fixed else {}

        # -- the run state (checkpointed) and its guard -----------------------------------------
        self.state = RunState(
            torch.Generator().manual_seed(config.run.seed), budgets=budgets, notes=notes
        )
        self.flags = StepFlags(self.device)
        self._good = self.snapshot()
        self._pool: tuple[BackgroundDraw, Tensor] | None = (
            None  # the pooled backgrounds on the device
        )
        self._masks_on_device: tuple[Tensor, Tensor] | None = None

    def _stage(self, message: str) -> None:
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

            self._stage(f"loading the diffusion model {self.config.guidance.model}")
            self._guidance = StableDiffusionGuidance(self.config.guidance, self.device)
        return self._guidance

    @property
    def segmenter(self):
        if self._segmenter is None:
            from ..guidance import build_segmenter

            self._stage(f"loading the {self.config.segment.kind} segmenter")
            self._segmenter = build_segmenter(self.config.segment, self.device)
        return self._segmenter

    def _to_latent(self, rgb_full: Tensor) -> Tensor:
        """RGB at render size -> latent at latent size, by the configured encoder."""
        encoder = self.config.run.shading_encoder
        if encoder == "vae":
            return self.guidance.encode(rgb_full)
        if encoder == "tiny_vae":
            return self.guidance.encode_tiny(rgb_full)
        return rgb_to_latents_linear(downsample(rgb_full, self.config.render.latent_size))

    # -- one iteration: the recipe --------------------------------------------------------------
    def step(self, iteration: int | None = None) -> dict[str, Tensor | float]:
        """One iteration (the next, or ``iteration``: the benchmark repeats one). Losses come back
        as device tensors: nothing here waits for the GPU (``run`` reads and checks them every
        ``run.log_every`` iterations)."""
        if iteration is not None:
            self.state.iteration = iteration
        i = self.state.iteration
        dual = self.schedule.geometry_step(i) is not None
        distil = not self.config.optim.freeze_texture  # `diffhead edit --keep texture`
        self.texture_optim.zero_grad(set_to_none=True)
        self.geometry_optim.zero_grad(set_to_none=True)

        # until the optimiser step, a stop request abandons the iteration (``_on_signal``); from the
        # step on the iteration is finished first (its parameters and moments change together)
        self._abandonable = self._in_run
        # 1. every random choice of the iteration, on the host; then on the device without waiting
        with self.timer("draw"):
            draw = self.draw(i, dual)
        with self.timer("upload"):
            scene = self.upload(draw)
        # 2. renders, composited in latent space, blended with the shading cue
        latents, context = self.render_latents(scene)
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
        self._abandonable = False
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
        if self.pools_backgrounds:
            index = torch.randint(c.background_pool, (B,), generator=generator)
        else:
            background = draw_backgrounds(B, generator)
        alpha = self.schedule.alpha(iteration, torch.rand(1, generator=generator).item())
        mask_view = (
            int(torch.randint(len(self.mask_azimuths), (1,), generator=generator))
            if geometry
            else None
        )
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
            pool, pool_latents = self.background_pool()
            index = upload(draw.background_index, self.device)
            return Scene(
                draw,
                camera,
                expression,
                pose,
                render_backgrounds(pool[index], R, R),
                pool_latents[index],
            )
        background = render_backgrounds(draw.background.to(self.device), R, R)
        return Scene(draw, camera, expression, pose, background, None)

    def render_latents(self, scene: Scene) -> tuple[Tensor, RenderContext]:
        """``alpha F + (1 - alpha) I`` in latent space ``(B, 4, h, w)``: the latent-texture
        features ``F`` (hard rasterisation: no gradient to the geometry) and the textureless
        shading image ``I``, each over the background."""
        timer, av, B, R = (
            self.timer,
            self.avatar,
            self.config.run.views_per_iteration,
            self.renderer.size,
        )
        head, alpha = av.head, scene.draw.alpha
        with timer("render_features"):
            with torch.no_grad():
                vertices = av.vertices(scene.expression, scene.pose)
                fragments = self.renderer.rasterize(
                    vertices, head.faces, scene.camera, budget=self.state.budgets.get("render")
                )
            features = self.renderer.features(
                vertices,
                head.faces,
                head.uv_coords,
                head.uv_faces,
                av.texture,
                scene.camera,
                fragments=fragments,
            )
        pooled = scene.background_latent
        with torch.no_grad():
            if alpha < 1.0:
                with timer("render_shading"):
                    # all round the head the light turns with the camera: a world light from the
                    # front would leave back views an ambient-only, flat cue
                    shade = self.renderer.shading(
                        vertices,
                        head.faces,
                        scene.camera,
                        fragments=fragments,
                        size=R,
                        light_follows_camera=self.config.run.azimuth_mode == "full",
                    )
                    shaded_rgb = composite(shade.image, shade.alpha, scene.background)
                with timer("shading_encode"):
                    if pooled is not None:
                        background_latent, shaded_latent = pooled, self._to_latent(shaded_rgb)
                    else:
                        both = self._to_latent(
                            torch.cat([scene.background, shaded_rgb])
                        )  # one encoder call
                        background_latent, shaded_latent = both[:B], both[B:]
            else:
                with timer("shading_encode"):
                    background_latent = shaded_latent = (
                        pooled if pooled is not None else self._to_latent(scene.background)
                    )
        feature_latent = features.image + (1 - features.alpha) * background_latent
        latents = alpha * feature_latent + (1 - alpha) * shaded_latent
        control = None
        if self._annotator is not None:
            with timer("landmark_annotation"):
                control = self._annotator(
                    vertices, scene.camera, fragments
                )  # the rendered mesh's own landmarks
        return latents, RenderContext(
            scene.camera,
            scene.expression,
            scene.pose,
            background_latent,
            shaded_latent,
            alpha,
            scene.draw.azimuth,
            control=control,
        )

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
            self.flags.guidance(
                gradient
            )  # counted, not zeroed: the check rolls the step back (docs/method.md)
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
        av, w = self.avatar, self.config.loss
        if self.schedule.refresh_masks(iteration) or self.state.reference_masks is None:
            with self.timer("mask_refresh"):
                self.refresh_masks()
        with self.timer("soft_silhouette"):
            rest = av.vertices()
            silhouette = self.renderer.silhouette(
                rest,
                av.head.faces,
                self._mask_cameras[mask_view],
                budget=self.state.budgets.get("silhouette"),
            )
        with self.timer("geometry_losses"):
            l_seg = segmentation_loss(self._device_masks()[mask_view : mask_view + 1], silhouette)
            v0 = rest[0]
            l_off = offset_loss(av.rest_offsets())
            l_lap = laplacian_loss(self.laplacian, v0)
            l_prior = prior_loss(
                self.laplacian, v0, self.base_laplacian, av.prior_weights, w.prior_form
            )
            geometry = w.seg * l_seg + w.offset * l_off + w.laplacian * l_lap + w.prior * l_prior
            anchor = {}
            if self._anchor is not None:  # beyond the paper, opt-in (loss.anchor)
                index, centre = self._anchor
                l_anchor = (v0[index].mean(0) - centre).square().sum()
                geometry = geometry + w.anchor * l_anchor
                anchor = {"anchor": l_anchor.detach()}
        with self.timer("backward"):
            geometry.backward()
        return {
            "seg": l_seg.detach(),
            "offset": l_off.detach(),
            "laplacian": l_lap.detach(),
            "prior": l_prior.detach(),
            **anchor,
            "geometry": geometry.detach(),
        }

    # -- backgrounds and reference masks --------------------------------------------------------------
    @property
    def pools_backgrounds(self) -> bool:
        """Whether backgrounds come from the encoded pool (``run.background_pool``)."""
        return self.config.run.background_pool > 0 and self.config.run.shading_encoder != "linear"

    def background_pool(self) -> tuple[BackgroundDraw, Tensor]:
        """The pooled backgrounds' draws on the device and their latents ``(P, 4, h, w)``:
        drawn once per run from its generator (checkpointed) and encoded (in
        ``run.decode_batch`` chunks) at first use."""
        if self.state.pool_draw is None:
            self.state.pool_draw = draw_backgrounds(
                self.config.run.background_pool, self.state.generator
            )
        if self._pool is None:
            R, step = self.renderer.size, self.config.run.decode_batch
            draw = self.state.pool_draw.to(self.device)
            with torch.no_grad():
                latents = torch.cat(
                    [
                        self._to_latent(render_backgrounds(draw[s : s + step], R, R))
                        for s in range(0, len(draw.square), step)
                    ]
                )
            self._pool = (draw, latents)
        return self._pool

    def refresh_masks(self) -> None:
        """Segment the decoded neutral renders at every mask azimuth (the paper's 61 views)."""
        R, N = self.renderer.size, len(self.mask_azimuths)
        segmenter = self.segmenter  # loaded first (a stage of its own, said before the refresh's)
        self._stage(f"iteration {self.state.iteration}: segmenting the {N} mask views")
        # one known background for every view and refresh (run.mask_background)
        colour = torch.tensor(self.config.run.mask_background, dtype=torch.float32)
        background = upload(colour, self.device)[None, :, None, None].expand(N, 3, R, R)
        background = background.contiguous()
        views = decoded_views(
            self.avatar,
            self.renderer,
            self.guidance.decode,
            self._to_latent,
            self.mask_azimuths,
            background,
            self.config.run.decode_batch,
            segmenter.needs_backgrounds,
        )
        masks, missing, implausible, rejected = segment_views(
            segmenter,
            views,
            self.config.segment,
            fallback=lambda: self._own_silhouettes(views.images.shape[-1]),
        )
        notes = []
        if rejected:
            self.state.mask_background_rejections += rejected
            notes.append(
                f"iteration {self.state.iteration}: of the {len(masks)} reference views' candidate masks, {rejected} "
                "were mostly background (segment.max_background_fraction) and not taken"
            )
        if missing or implausible:
            self.state.mask_fallbacks += missing + implausible
            notes.append(
                f"iteration {self.state.iteration}: of {len(masks)} reference views, {missing} had no mask containing "
                f"the centre pixel and {implausible} an implausible one (segment.max_frame_fraction / "
                "max_coverage_ratio); they hold the avatar's own silhouette"
            )
        if 2 * (missing + implausible) > len(masks):
            notes.append(
                f"warning: iteration {self.state.iteration}: {missing + implausible} of {len(masks)} reference "
                "views fell back to the avatar's own silhouette, so L_seg holds the surface where it is "
                "there and cannot trim or grow it: "
                + (
                    f"the {self.config.segment.kind} segmenter's masks covered most of the frame or far more "
                    "than the render (its decoded images differ from the decoded background where the head is "
                    "not)"
                    if implausible >= missing
                    else f"the {self.config.segment.kind} segmenter found no mask at the head's centre pixel"
                )
            )
        self.state.notes += notes
        for note in notes:  # on the progress line as they happen, and in avatar.json's notes
            self.progress({"event": NOTE, "message": note})
        self.state.reference_masks = masks.cpu()

    @torch.no_grad()
    def _own_silhouettes(self, size: int) -> Tensor:
        """``(N, size, size)``: the avatar's soft silhouette at every mask view, each made by the
        loss's own call and upsampled as the loss upsamples it: against it L_seg's residual is
        zero at the refresh, so a view that falls back holds the surface where it is (the hard
        coverage did not: the soft silhouette is fatter, and with the render's coverage as the
        mask each refresh pulled the outline in again, a ratchet that shrank a toy head's crown
        below the template's)."""
        rest = self.avatar.vertices()
        faces = self.avatar.head.faces
        budget = self.state.budgets.get("silhouette")
        views = [
            self.renderer.silhouette(rest, faces, self._mask_cameras[k], budget=budget)
            for k in range(len(self.mask_azimuths))
        ]
        up = torch.nn.functional.interpolate(
            torch.cat(views), size=(size, size), mode="bilinear", align_corners=False
        )
        return up[:, 0]

    def _device_masks(self) -> Tensor:
        """The reference masks on the device, copied once per refresh (not every iteration)."""
        masks = self.state.reference_masks
        if self._masks_on_device is None or self._masks_on_device[0] is not masks:
            self._masks_on_device = (masks, masks.to(self.device))
        return self._masks_on_device[1]

    # -- the stability guard ----------------------------------------------------------------------------
    def check_finite(self, losses: dict[str, Tensor | float]) -> tuple[dict[str, float], bool]:
        """Read the losses and the guard's flags (one sync); then commit this state as the good
        one, or roll back to the last good one: after a non-finite value with lower learning
        rates, after a rasteriser budget overflow (the budget grown) redoing the iterations
        since. Returns the values and whether they were good."""
        result = self.flags.read(losses, self.state.budgets)
        values, state = result.values, self.state
        if result.guidance_nonfinite:
            state.guidance_nonfinite += result.guidance_nonfinite
            state.notes.append(
                f"iteration {values['iteration']}: the guidance returned a non-finite SDS gradient in "
                f"{result.guidance_nonfinite} iteration(s) since the last check "
                f"({state.guidance_nonfinite} in all)"
            )
        for name, budget, needed in result.overflowed:
            old = budget.pairs
            budget.grow(needed)
            state.notes.append(
                f"iteration {values['iteration']}: the {name} rasterisation needed {needed} candidate "
                f"pairs, more than its budget of {old}; grew it to {budget.pairs} and rolled back "
                "the iterations since the last check"
            )
        if result.good:
            self._good = self.snapshot()
        else:
            self.rollback(values, non_finite=result.nonfinite or not result.overflowed)
        return values, result.good

    def snapshot(self) -> dict[str, Any]:
        """What a rollback restores (``state.SNAPSHOT_KEYS``)."""
        return self.state.to_dict(self.modules, SNAPSHOT_KEYS)

    def rollback(self, losses: dict[str, float], non_finite: bool = True) -> None:
        """Back to the last checked state; after non-finite values also with lower learning
        rates (an overflowed rasteriser budget is not the optimisation's fault: rates stay, and
        the same iterations are redone with the same draws)."""
        state, i = self.state, losses["iteration"]
        if non_finite:
            state.rollbacks += 1
            if state.rollbacks > self.config.optim.max_nan_rollbacks:
                raise FloatingPointError(
                    f"non-finite values at iteration {i} after {state.rollbacks - 1} rollbacks; "
                    f"losses {losses}"
                )
        keys = (
            SNAPSHOT_KEYS
            if not non_finite
            else tuple(k for k in SNAPSHOT_KEYS if k not in ("iteration", "generator"))
        )
        state.load_dict(self._good, self.modules, keys)
        if non_finite:
            state.lr_scale *= self.config.optim.nan_lr_factor
            _scale_learning_rates(
                self.texture_optim, self.geometry_optim, self.config.optim, self.state.lr_scale
            )
            state.notes.append(
                f"iteration {i}: non-finite loss or gradient, rolled back to the last good state "
                f"and lowered the learning rates to x{state.lr_scale:g}"
            )
        self.progress({"event": ROLLBACK, "iteration": i, "lr_scale": state.lr_scale})

    # -- checkpoints ------------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        write_checkpoint(
            self.checkpoint_path, self.config.to_dict(), self.state.to_dict(self.modules)
        )

    def load_checkpoint(self) -> bool:
        """Resume from ``checkpoint_path`` (False when there is none)."""
        if not self.checkpoint_path.is_file():
            return False
        saved = read_checkpoint(self.checkpoint_path, self.config.to_dict(), self.device)
        del saved["config"]
        try:
            self.state.load_dict(saved, self.modules)
        except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
            raise CheckpointError(
                f"{self.checkpoint_path}: does not fit this run ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0][:200]}); continue without --resume and with "
                "--overwrite to discard it and start again"
            ) from None
        self.state.notes.append(f"resumed at iteration {self.state.iteration}")
        self._pool = None
        for optim in (
            self.texture_optim,
            self.geometry_optim,
        ):  # saved groups override the fused kernel
            for group in optim.param_groups:
                group["fused"] = True
        _scale_learning_rates(
            self.texture_optim, self.geometry_optim, self.config.optim, self.state.lr_scale
        )
        self._good = self.snapshot()
        return True

    # -- the run ------------------------------------------------------------------------------------
    def run(self, resume: bool = False, stop_after: int | None = None) -> Path:
        """Optimise and write the bundle to ``out``.

        Args:
            resume: continue from ``OUT.run/``'s checkpoint (bit for bit where the run stopped).
            stop_after: stop (checkpointed, like a signal) once this many iterations are done.

        Returns:
            The bundle folder written.

        Raises:
            RunInterrupted: a stop signal arrived; the checkpoint is saved (``resume`` it).
        """
        policy = self._claim_outputs(resume)
        try:
            return self._run(resume, stop_after, policy)
        except RunInterrupted:
            raise
        except BaseException:
            # a failed run with nothing to resume or look at (no checkpoint, no previews yet) leaves
            # no run folder behind
            if not set(os.listdir(self.run_dir)) - {RUN_MARKER, "lock", "standin"}:
                clean_run_dir(self.run_dir)
            raise
        finally:
            self._lock.release()

    def _claim_outputs(self, resume: bool) -> list[str]:
        """Take the output's lock (``self._lock``) and check the output policy under it
        (:func:`.lifecycle.claim_outputs`); returns the notes. ``--overwrite``: a pending run's
        checkpoint is discarded."""
        self._lock, notes = claim_outputs(
            self.out,
            self.run_dir,
            lambda: check_outputs(self.out, self.config, resume, self.overwrite, locked=True),
        )
        if (
            not resume and self.checkpoint_path.is_file()
        ):  # --overwrite: the pending run is discarded
            self.checkpoint_path.unlink()
        return notes

    def _on_signal(self, signum, frame) -> None:
        if self._finishing and self._stop_signal is not None:
            raise KeyboardInterrupt  # a second signal during the final write: the user insists
        self._stop_signal = signum
        if self._abandonable:
            self._abandonable = False
            raise _IterationAbandoned

    def _abandonable_step(self) -> dict[str, Tensor | float] | None:
        """:meth:`step`, or None when a stop request abandoned it: then the state is put back
        to the iteration's start (:data:`ABANDON_KEYS`; the parameters and moments were not
        touched yet)."""
        start = self.state.to_dict(self.modules, ABANDON_KEYS)
        try:
            return self.step()
        except _IterationAbandoned:
            self.state.load_dict(start, self.modules)
            if self.state.pool_draw is None:
                self._pool = None
            return None
        finally:
            self._abandonable = False

    def _run(self, resume: bool, stop_after: int | None, policy: list[str]) -> Path:
        state = self.state
        if resume and not self.load_checkpoint():
            state.notes.append("--resume: no checkpoint found, starting from the beginning")
        self._finishing = False
        # from here a signal (or a reader of the progress that went away) stops the run, checkpointed:
        # at once inside an iteration's renders and guidance (abandoned), else at its end
        try:
            with handling_stop_signals(self._on_signal):
                bundle = self._iterate(stop_after, policy)
        finally:
            self._finishing = self._in_run = False
        if self._stop_signal is not None:
            self.progress(
                {
                    "event": NOTE,
                    "message": f"signal {signal.Signals(self._stop_signal).name} arrived "
                    "during the final write; the bundle was completed first",
                }
            )
        self.progress(
            {
                "event": DONE,
                "iteration": state.iteration,
                "total": self.config.schedule.iterations,
                "bundle": str(bundle),
                "device": str(self.device),
            }
        )
        return bundle

    def _iterate(self, stop_after: int | None, policy: list[str]) -> Path:
        """The notes, the iterations with their checks, previews and checkpoints, then the
        final write; returns the bundle (``RunInterrupted`` when a stop request arrived)."""
        c, state = self.config, self.state
        total = c.schedule.iterations
        for note in (
            policy + state.notes
        ):  # the output policy's notes are not the avatar's: not in the bundle
            self.progress({"event": NOTE, "message": note})
        for note in self.guidance.prepare(self.training_prompts()) or []:
            if note not in state.notes:  # a resumed run has it already
                state.notes.append(note)
            self.progress({"event": NOTE, "message": note})
        start_time, start_iter = time.perf_counter(), state.iteration
        self._in_run = True
        while state.iteration < total:
            losses = self._abandonable_step()
            i = state.iteration
            if losses is None:  # a stop request inside the iteration: its boundary state is kept
                self._in_run = False
                self.save_checkpoint()
                raise RunInterrupted(
                    f"stopped during iteration {i + 1} of {total} (abandoned); checkpoint "
                    f"{self.checkpoint_path} at iteration {i}"
                )
            # every state that leaves the loop (a log line, preview, checkpoint, the end) is checked first
            if (
                i % c.run.log_every == 0
                or i % c.run.preview_every == 0
                or i % c.run.checkpoint_every == 0
                or i == total
                or i == stop_after
                or self._stop_signal is not None
            ):
                losses, good = self.check_finite(losses)
                if good:  # a rolled-back state is a note, not a point of the history
                    state.history.append(losses)
                rate = (i - start_iter) / max(time.perf_counter() - start_time, 1e-9)
                self.progress(
                    {
                        "event": PROGRESS,
                        "iteration": i,
                        "total": total,
                        "phase": self.schedule.phase(i - 1),
                        "losses": losses,
                        "it_per_s": rate,
                        "eta_s": (total - i) / max(rate, 1e-9),
                        "preview": self.latest_preview,
                        "device": str(self.device),
                        **state.stability(),
                    }
                )
                if state.iteration != i:  # an overflowed budget: the iterations since are redone
                    if self._stop_signal is None:
                        continue
                    i = state.iteration
            if i % c.run.preview_every == 0 and i < total:
                self.latest_preview = str(
                    write_png(self.run_dir / "previews" / f"iter_{i:06d}.png", self.preview_grid())
                )
            if i % c.run.checkpoint_every == 0 or self._stop_signal is not None or i == stop_after:
                self.save_checkpoint()
            if self._stop_signal is not None or i == stop_after:
                raise RunInterrupted(
                    f"stopped at iteration {i} of {total}; checkpoint {self.checkpoint_path}"
                )
        self._in_run = False
        # the final write (seconds): a signal now is deferred until the bundle is complete, so that
        # a finished run is never lost to it (a second signal interrupts; the write then restores
        # the old bundle, or the next run does)
        self._finishing = True
        self.save_checkpoint()
        bundle = self.write_bundle()
        # the run folder (checkpoint, previews so far) has served its purpose
        for note in clean_run_dir(self.run_dir):
            self.progress({"event": NOTE, "message": note})
        return bundle

    # -- outputs --------------------------------------------------------------------------------------
    def preview_grid(self) -> np.ndarray:
        return preview_grid(
            self.avatar,
            self.renderer,
            self.guidance.decode,
            self._to_latent,
            self.config.run.decode_batch,
            self.device,
        )

    def write_bundle(self) -> Path:
        """Bake the texture, assemble the metadata and write the bundle (``optimizer/bundle/writer.py``)."""
        from ..bundle.avatar_state import avatar_state
        from ..bundle.bake import bake_agreement, bake_texture
        from ..bundle.writer import bundle_metadata, write_bundle
        from .plot import loss_plot

        c = self.config
        self._stage(
            f"baking the texture ({c.run.bake_size} px from "
            f"{len(c.run.bake_azimuths) * len(c.run.bake_elevations)} views) and writing the bundle"
        )
        texture_rgb = bake_texture(
            self.avatar,
            self.renderer,
            self.guidance.decode,
            c.run.bake_size,
            c.run.bake_azimuths,
            c.run.bake_elevations,
        )
        psnr = bake_agreement(
            self.avatar,
            self.renderer,
            self.guidance.decode,
            texture_rgb,
            c.run.bake_azimuths,
            c.run.bake_elevations,
        )
        rig = self.avatar.export_rig()
        latent = self.avatar.texture.detach()[0].cpu().numpy()
        bake = {
            "size": c.run.bake_size,
            "psnr_vs_decoded_renders_db": round(psnr, 2),
            "azimuths": list(c.run.bake_azimuths),
            "elevations": list(c.run.bake_elevations),
        }
        meta = bundle_metadata(
            c,
            rig,
            self.avatar.head.joint_names,
            self.state.iteration,
            bake,
            self.state.stability(),
            self.state.notes,
            self.landmarks,
            expression_names=self.template.head.expression_names,
        )
        previews = {"final": self.preview_grid(), "losses": loss_plot(self.state.history)}
        notes: list[str] = []
        folder = write_bundle(
            self.out, meta, rig, texture_rgb, latent, previews, avatar_state(self.avatar), notes
        )
        for note in notes:
            self.progress({"event": NOTE, "message": note})
        return folder


def _adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam as one fused kernel per step: its step counts stay on the device (the default
    implementation reads them on the host every step)."""
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def _scale_learning_rates(texture_optim, geometry_optim, config, scale: float) -> None:
    """Both optimisers at ``scale`` times their configured rates (``OptimConfig``)."""
    for optim, lr in ((texture_optim, config.texture_lr), (geometry_optim, config.geometry_lr)):
        for group in optim.param_groups:
            group["lr"] = lr * scale


def _untimed(stage: str) -> contextlib.nullcontext:
    return contextlib.nullcontext()
