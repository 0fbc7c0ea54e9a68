"""The optimisation: one run from a prompt to an avatar bundle.

Each iteration, in the paper's order:

1. sample a camera (elevation 0, azimuth in [-30, 30], radius 0.7), an expression and pose,
   a background and the shading-cue weight ``alpha``;
2. render the latent-texture features (512 -> 64, hard rasterisation: no gradient to the
   geometry) and the textureless shading image, composite both over the background (in
   latent space) and blend ``alpha F + (1 - alpha) I``;
3. SDS on the blend: its gradient reaches the texture ``T`` only;
4. in dual iterations: refresh the reference masks when due, then
   ``1000 L_seg + 0.5 L_off + 5000 L_lap + 5000 L_prior`` on the neutral avatar, into
   ``beta``, ``theta`` and ``C`` only;
5. step both optimisers (Adam: texture lr 8e-3, geometry lr 1e-4). Losses stay on the device;
   every ``run.log_every`` iterations they are read (the loop's only host-device sync) and,
   if a loss or parameter went non-finite since the last check, the run rolls back to the
   state of that check and lowers the learning rates.

Everything random comes from one generator whose state is checkpointed, so a run that is
interrupted and resumed ends exactly where the uninterrupted run does.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import signal
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor

from ..atomic import atomic_write
from ..outputs import (OutputError, OutputLock, check_bundle_target, check_run_dir, clean_run_dir, make_run_dir,
                       recover_leftovers, run_dir_of)
from ..timing import StageTimer
from ..avatar import Avatar
from ..guidance.latent import rgb_to_latents_linear
from ..guidance.segment import plausible_masks
from ..head import load_head_model, prepare_template
from ..host_sync import upload
from ..render import BackgroundDraw, Renderer, composite, downsample, draw_backgrounds, render_backgrounds
from ..render.camera import Camera
from ..render.rasterize import CandidateBudget
from .config import TrainConfig
from .losses import laplacian_loss, laplacian_matrix, offset_loss, prior_loss, segmentation_loss
from .sampling import ExpressionSampler, load_sequence
from .schedule import Schedule

__all__ = ["IterationDraw", "RenderContext", "Trainer", "RunInterrupted", "resolve_device", "changed_settings",
           "RESUMABLE_SETTINGS", "check_outputs"]


class RunInterrupted(Exception):
    """SIGINT/SIGTERM: the run stopped after checkpointing; ``--resume`` continues it."""


@dataclasses.dataclass
class IterationDraw:
    """An iteration's random choices, drawn on the host from the run's generator."""

    camera: Camera  # on the host
    expression: Tensor  # (B, E)
    pose: Tensor  # (B, 5, 3)
    background: BackgroundDraw | None  # a fresh background per view, or
    background_index: Tensor | None  # (B,) long: backgrounds of the encoded pool (run.background_pool)
    alpha: float  # the shading-cue blend weight
    mask_view: int | None  # the reference view of a dual iteration


@dataclasses.dataclass
class RenderContext:
    """What an iteration rendered, for guidance that needs more than the latents (tests' analytic
    guidance uses it; Stable Diffusion ignores it)."""

    camera: Any
    expression: Tensor
    pose: Tensor
    background_latent: Tensor
    shaded_latent: Tensor
    alpha: float


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available (torch.cuda.is_available() is False)")
    return torch.device(name)


class Trainer:
    def __init__(self, config: TrainConfig, out: str | Path, guidance=None, segmenter=None,
                 progress: Callable[[dict], None] | None = None, overwrite: bool = False) -> None:
        self.config = config
        self.out = Path(out)
        self.run_dir = run_dir_of(self.out)
        self.overwrite = overwrite  # replace another avatar's bundle at ``out``, discard a pending checkpoint
        # the output policy first, before anything is loaded or written (``run`` checks again under the lock)
        check_outputs(self.out, config, resume=None, overwrite=overwrite)
        self.device = resolve_device(config.run.device)
        self.progress = progress or (lambda event: None)
        self._guidance = guidance
        self._guidance_takes_context: bool | None = None
        self._segmenter = segmenter
        self._stop_signal: int | None = None
        self._finishing = False  # in the final write: a signal is deferred (``_on_signal``)
        self.notes: list[str] = []

        # -- the parts -----------------------------------------------------------------------
        inputs = config.inputs
        head_path = inputs.flame
        if head_path is None:
            from ..head.standin import write_standin_head

            head_path = write_standin_head(self.run_dir / "standin" / "head.pkl")
            self.notes.append("no FLAME model given (--flame): using the built-in stand-in head")
        head = load_head_model(head_path, uv=inputs.uv, masks=inputs.masks)
        self.template = prepare_template(head.arrays, config.template)
        with torch.random.fork_rng(devices=[]):  # the initial parameters follow the run's seed
            torch.manual_seed(config.run.seed)
            self.avatar = Avatar(self.template, config.avatar).to(self.device)
        self.renderer = Renderer(config.render)
        self.schedule = Schedule(config.schedule)
        sequence = load_sequence(inputs.sequence) if inputs.sequence else None
        self.sampler = ExpressionSampler(self.avatar.head.num_expression, sequence)
        self.laplacian = laplacian_matrix(self.template.head.faces, self.avatar.head.num_vertices, self.device)
        with torch.no_grad():
            self.base_laplacian = self.laplacian @ self.avatar.head.v_template
        self.texture_optim = _adam(self.avatar.texture_parameters(), config.optim.texture_lr)
        self.geometry_optim = _adam(self.avatar.geometry_parameters(), config.optim.geometry_lr)

        # -- run state (all of it is checkpointed) ------------------------------------------
        self.generator = torch.Generator().manual_seed(config.run.seed)
        self.iteration = 0
        self.lr_scale = 1.0
        self.rollbacks = 0
        self.guidance_nonfinite = 0  # iterations whose SDS gradient (the UNet's output) was not finite
        self.mask_fallbacks = 0  # reference views whose segmentation was missing or implausible
        self.history: list[dict[str, float]] = []
        self.reference_masks: Tensor | None = None
        self.pool_draw: BackgroundDraw | None = None  # run.background_pool's backgrounds (host)
        self._pool: tuple[BackgroundDraw, Tensor] | None = None  # on the device, with their latents
        c = config.run
        self.mask_azimuths = torch.linspace(c.azimuth_range[0], c.azimuth_range[1], c.mask_views).tolist()
        self._good = self._snapshot()
        self._nonfinite: Tensor | None = None  # device flag: a non-finite value since the last check
        self._guidance_nonfinite: Tensor | None = None  # device count of such SDS gradients since then
        self.latest_preview: str | None = None
        self.timer = StageTimer(self.device)
        # fixed rasteriser sizes (no host-device sync) where a sync costs something: see RenderConfig
        h = config.render.budget_headroom
        fixed = config.render.candidate_budget == "fixed" or (
            config.render.candidate_budget == "auto" and self.device.type == "cuda")
        self.budgets: dict[str, CandidateBudget] = (
            {"render": CandidateBudget(h), "silhouette": CandidateBudget(h)} if fixed else {})
        self._masks_on_device: tuple[Tensor, Tensor] | None = None
        self._mask_camera_batch = None

    # -- lazily built models --------------------------------------------------------------------
    @property
    def guidance(self):
        if self._guidance is None:
            from ..guidance import StableDiffusionGuidance

            self._guidance = StableDiffusionGuidance(self.config.guidance, self.device)
        return self._guidance

    @property
    def segmenter(self):
        if self._segmenter is None:
            from ..guidance import build_segmenter

            self._segmenter = build_segmenter(self.config.segment, self.device)
        return self._segmenter

    def prepare_guidance(self) -> None:
        """Encode the prompt once and free the text encoder: the loop needs only the embeddings
        (a guidance without a text encoder, such as the tests' analytic ones, is left alone)."""
        if hasattr(self.guidance, "text_embeddings") and hasattr(self.guidance, "release_text_encoder"):
            self.guidance.text_embeddings(self.config.prompt)
            self.guidance.release_text_encoder()

    # -- sampling ---------------------------------------------------------------------------------
    def _uniform(self, *shape) -> Tensor:
        return torch.rand(*shape, generator=self.generator)

    def _to_latent(self, rgb_full: Tensor) -> Tensor:
        """RGB at render size -> latent at latent size, by the configured encoder."""
        encoder = self.config.run.shading_encoder
        if encoder == "vae":
            return self.guidance.encode(rgb_full)
        if encoder == "tiny_vae":
            return self.guidance.encode_tiny(rgb_full)
        return rgb_to_latents_linear(downsample(rgb_full, self.config.render.latent_size))

    # -- one iteration ----------------------------------------------------------------------------
    def draw(self, iteration: int, geometry: bool) -> IterationDraw:
        """The iteration's random choices from the run's generator, on the host (timesteps and
        noise are drawn by the guidance)."""
        c, B = self.config.run, self.config.run.views_per_iteration
        lo, hi = c.azimuth_range
        azimuth = lo + (hi - lo) * self._uniform(B)
        expression, pose = self.sampler.sample(B, self.generator)
        background = index = None
        if self._pools_backgrounds:
            index = torch.randint(c.background_pool, (B,), generator=self.generator)
        else:
            background = draw_backgrounds(B, self.generator)
        alpha = self.schedule.alpha(iteration, self._uniform(1).item())
        mask_view = int(torch.randint(len(self.mask_azimuths), (1,), generator=self.generator)) if geometry else None
        # the camera's 4 x 4 matrices are host arithmetic too (~50 tiny operators): built here,
        # then sent to the device as two copies
        camera = self.renderer.camera(azimuth, c.elevation)
        return IterationDraw(camera, expression, pose, background, index, alpha, mask_view)

    @property
    def _pools_backgrounds(self) -> bool:
        return self.config.run.background_pool > 0 and self.config.run.shading_encoder != "linear"

    def background_pool(self) -> tuple[BackgroundDraw, Tensor]:
        """The pooled backgrounds' draws on the device and their latents ``(P, 4, h, w)``:
        drawn once per run from its generator (checkpointed) and encoded (in
        ``run.decode_batch`` chunks) at first use."""
        if self.pool_draw is None:
            self.pool_draw = draw_backgrounds(self.config.run.background_pool, self.generator)
        if self._pool is None:
            R, step = self.config.render.render_size, self.config.run.decode_batch
            draw = self.pool_draw.to(self.device)
            with torch.no_grad():
                latents = torch.cat([self._to_latent(render_backgrounds(draw[s:s + step], R, R))
                                     for s in range(0, len(draw.square), step)])
            self._pool = (draw, latents)
        return self._pool

    def step(self) -> dict[str, Tensor | float]:
        """One iteration. Losses come back as device tensors: nothing here waits for the GPU
        (``run`` reads them, and checks them for NaN, every ``run.log_every`` iterations)."""
        c, i, timer = self.config, self.iteration, self.timer
        B = c.run.views_per_iteration
        R = c.render.render_size
        av = self.avatar
        head = av.head
        progress = i / max(c.schedule.iterations - 1, 1)

        # 1. every random choice of the iteration, on the host; then on the device without waiting
        geometry_step = self.schedule.geometry_step(i)
        with timer("draw"):
            draw = self.draw(i, geometry_step is not None)
        with timer("upload"):
            camera = draw.camera.to(self.device)
            expression, pose = upload(draw.expression, self.device), upload(draw.pose, self.device)
            pooled_latent = None
            if draw.background_index is not None:
                pool, pool_latents = self.background_pool()
                index = upload(draw.background_index, self.device)
                background, pooled_latent = render_backgrounds(pool[index], R, R), pool_latents[index]
            else:
                background = render_backgrounds(draw.background.to(self.device), R, R)
            alpha = draw.alpha

        # 2. renders, composited in latent space, blended with the shading cue
        with timer("render_features"):
            with torch.no_grad():
                vertices = av.vertices(expression, pose)
                fragments = self.renderer.rasterize(vertices, head.faces, camera, budget=self.budgets.get("render"))
            features = self.renderer.features(vertices, head.faces, head.uv_coords, head.uv_faces, av.texture,
                                              camera, fragments=fragments)
        with torch.no_grad():
            if alpha < 1.0:
                with timer("render_shading"):
                    shade = self.renderer.shading(vertices, head.faces, camera, fragments=fragments, size=R)
                    shaded_rgb = composite(shade.image, shade.alpha, background)
                with timer("shading_encode"):
                    if pooled_latent is not None:
                        background_latent, shaded_latent = pooled_latent, self._to_latent(shaded_rgb)
                    else:
                        both = self._to_latent(torch.cat([background, shaded_rgb]))  # one encoder call
                        background_latent, shaded_latent = both[:B], both[B:]
            else:
                with timer("shading_encode"):
                    background_latent = shaded_latent = (
                        pooled_latent if pooled_latent is not None else self._to_latent(background))
        feature_latent = features.image + (1 - features.alpha) * background_latent
        latents = alpha * feature_latent + (1 - alpha) * shaded_latent
        context = RenderContext(camera, expression, pose, background_latent, shaded_latent, alpha)

        # 3. SDS into the texture only
        self.texture_optim.zero_grad(set_to_none=True)
        self.geometry_optim.zero_grad(set_to_none=True)
        if self._guidance_takes_context is None:  # asked once, not every iteration
            self._guidance_takes_context = _accepts_context(self.guidance)
        extra = {"context": context} if self._guidance_takes_context else {}
        with timer("sds_guidance"):
            sds, gradient, t = self.guidance.loss(latents, c.prompt, progress, self.generator, **extra)
            # counted, not zeroed: the check below rolls the step back (docs/method.md)
            bad_gradient = (~torch.isfinite(gradient).all()).int()
            self._guidance_nonfinite = bad_gradient if self._guidance_nonfinite is None \
                else self._guidance_nonfinite + bad_gradient
        with timer("backward"):
            sds.backward()
        losses: dict[str, Tensor | float] = {"sds": sds.detach() / B, "alpha": alpha, "t": t.float().mean()}
        total = losses["sds"]

        # 4. geometry: segmentation and regularisers into beta, theta, C only
        if geometry_step is not None:
            if self.schedule.refresh_masks(i) or self.reference_masks is None:
                with timer("mask_refresh"):
                    self.refresh_masks()
            with timer("soft_silhouette"):
                k = draw.mask_view
                ref_camera = self._mask_cameras()[k]
                rest = av.vertices()
                silhouette = self.renderer.silhouette(rest, head.faces, ref_camera, budget=self.budgets.get("silhouette"))
            with timer("geometry_losses"):
                l_seg = segmentation_loss(self._device_masks()[k:k + 1], silhouette)
                v0 = rest[0]
                l_off = offset_loss(av.rest_offsets())
                l_lap = laplacian_loss(self.laplacian, v0)
                l_prior = prior_loss(self.laplacian, v0, self.base_laplacian, av.prior_weights)
                w = c.loss
                geometry_loss = w.seg * l_seg + w.offset * l_off + w.laplacian * l_lap + w.prior * l_prior
            with timer("backward"):
                geometry_loss.backward()
            losses.update(seg=l_seg.detach(), offset=l_off.detach(), laplacian=l_lap.detach(),
                          prior=l_prior.detach(), geometry=geometry_loss.detach())
            total = total + losses["geometry"]

        # 5. step; a non-finite loss or parameter is flagged on the device, read by ``run``
        with timer("optimizer_step"):
            self.texture_optim.step()
            if geometry_step is not None:
                self.geometry_optim.step()
            sums = torch.stack([p.detach().sum() for p in av.parameters()])
            finite = torch.isfinite(total) & torch.isfinite(sums).all()
            self._nonfinite = ~finite if self._nonfinite is None else self._nonfinite | ~finite
        self.iteration += 1
        losses["iteration"] = i
        return losses

    def _mask_cameras(self):
        """The reference views' cameras on the device, built once."""
        if self._mask_camera_batch is None:
            self._mask_camera_batch = self.renderer.camera(self.mask_azimuths, 0.0, device=self.device)
        return self._mask_camera_batch

    def _device_masks(self) -> Tensor:
        """The reference masks on the device, copied once per refresh (not every iteration)."""
        if self._masks_on_device is None or self._masks_on_device[0] is not self.reference_masks:
            self._masks_on_device = (self.reference_masks, self.reference_masks.to(self.device))
        return self._masks_on_device[1]

    def check_finite(self, losses: dict[str, Tensor | float]) -> tuple[dict[str, float], bool]:
        """Read the losses (one sync), the non-finite flag and the rasteriser budgets' needs since
        the last check: roll back to the last good state if a value went non-finite or a render
        overflowed its budget (then grown), else make this state the good one. Returns the
        values and whether they were good (False: rolled back)."""
        keys = list(losses)
        zero = torch.zeros((), device=self.device)
        flag = self._nonfinite if self._nonfinite is not None else zero
        bad_guidance = self._guidance_nonfinite if self._guidance_nonfinite is not None else zero
        budgets = [(name, b) for name, b in self.budgets.items() if b.needed is not None]
        read = torch.stack([torch.as_tensor(losses[k], dtype=torch.float64, device=self.device) for k in keys]
                           + [flag.double(), bad_guidance.double()]
                           + [b.needed.double() for _, b in budgets]).tolist()  # the one sync
        values = dict(zip(keys, read[:len(keys)]))
        values["iteration"] = int(values["iteration"])
        bad = read[len(keys)] > 0
        new_bad_guidance = int(read[len(keys) + 1])
        self._nonfinite = self._guidance_nonfinite = None
        if new_bad_guidance:
            self.guidance_nonfinite += new_bad_guidance
            self.notes.append(f"iteration {values['iteration']}: the guidance returned a non-finite SDS gradient in "
                              f"{new_bad_guidance} iteration(s) since the last check ({self.guidance_nonfinite} in all)")
        overflowed = [(name, b, int(n)) for (name, b), n in zip(budgets, read[len(keys) + 2:]) if n > b.pairs]
        for name, budget, needed in overflowed:
            old = budget.pairs
            budget.grow(needed)
            self.notes.append(f"iteration {values['iteration']}: the {name} rasterisation needed {needed} candidate "
                              f"pairs, more than its budget of {old}; grew it to {budget.pairs} and rolled back "
                              "the iterations since the last check")
        good = not bad and not overflowed and all(math.isfinite(v) for v in values.values())
        if good:
            self._good = self._snapshot()
        else:
            self._rollback(values["iteration"], values, non_finite=bad or not overflowed)
        return values, good

    def stability(self) -> dict[str, int]:
        """The run's counts of what went wrong and was handled: non-finite steps rolled back,
        non-finite SDS gradients among them, reference views that fell back to the render's
        coverage (in progress events and the bundle's metadata)."""
        return {"rollbacks": self.rollbacks, "guidance_nonfinite": self.guidance_nonfinite,
                "mask_fallbacks": self.mask_fallbacks}

    # -- non-finite guard -------------------------------------------------------------------------
    def _snapshot(self) -> dict:
        return {
            "avatar": copy.deepcopy(self.avatar.state_dict()),
            "texture_optim": copy.deepcopy(self.texture_optim.state_dict()),
            "geometry_optim": copy.deepcopy(self.geometry_optim.state_dict()),
            # replaced, never modified in place, on refresh: keeping the reference is enough; masks
            # refreshed from non-finite renders since the last check are dropped with the rest
            "reference_masks": self.reference_masks,
            # an overflowed budget redoes the iterations since: from here, with the same draws
            "iteration": self.iteration,
            "generator": self.generator.get_state(),
        }

    def _rollback(self, i: int, losses: dict[str, float], non_finite: bool = True) -> None:
        """Back to the last checked state; after non-finite values also with lower learning
        rates (an overflowed rasteriser budget is not the optimisation's fault: rates stay)."""
        if non_finite:
            self.rollbacks += 1
            if self.rollbacks > self.config.optim.max_nan_rollbacks:
                raise FloatingPointError(f"non-finite values at iteration {i} after {self.rollbacks - 1} rollbacks; "
                                         f"losses {losses}")
        self.avatar.load_state_dict(self._good["avatar"])
        self.texture_optim.load_state_dict(self._good["texture_optim"])
        self.geometry_optim.load_state_dict(self._good["geometry_optim"])
        self.reference_masks = self._good["reference_masks"]
        if non_finite:
            self.lr_scale *= self.config.optim.nan_lr_factor
            self._apply_lr()
            self.notes.append(f"iteration {i}: non-finite loss or gradient, rolled back to the last good state "
                              f"and lowered the learning rates to x{self.lr_scale:g}")
        else:  # the renders were short, not the step wrong: redo the same iterations
            self.iteration = self._good["iteration"]
            self.generator.set_state(self._good["generator"])
        self.progress({"event": "rollback", "iteration": i, "lr_scale": self.lr_scale})

    def _apply_lr(self) -> None:
        for optim, lr in ((self.texture_optim, self.config.optim.texture_lr),
                          (self.geometry_optim, self.config.optim.geometry_lr)):
            for group in optim.param_groups:
                group["lr"] = lr * self.lr_scale

    # -- reference masks ----------------------------------------------------------------------------
    @torch.no_grad()
    def reference_views(self, azimuths: list[float], background_rgb: Tensor, decode_backgrounds: bool = True):
        """Decoded neutral renders ``(N, 3, H, W)`` over ``background_rgb (N, 3, R, R)``, with the
        decoded backgrounds (None unless ``decode_backgrounds``), the centre pixel ``(N, 2)``,
        bounding boxes ``(N, 4)`` of the avatar at decoded size, and the coverage ``(N, 1, h, w)``."""
        av, head = self.avatar, self.avatar.head
        cam = self.renderer.camera(azimuths, 0.0, device=self.device)
        rest = av.vertices().expand(len(azimuths), -1, -1)
        step = self.config.run.decode_batch
        images, backgrounds, alphas = [], [], []
        for s in range(0, len(azimuths), step):  # in chunks: the VAE decoder is memory-hungry
            part = slice(s, s + step)
            feats = self.renderer.features(rest[part], head.faces, head.uv_coords, head.uv_faces, av.texture, cam[part])
            bg_latent = self._to_latent(background_rgb[part])
            images.append(self.guidance.decode(feats.image + (1 - feats.alpha) * bg_latent))
            if decode_backgrounds:
                backgrounds.append(self.guidance.decode(bg_latent))
            alphas.append(feats.alpha)
        images = torch.cat(images)
        backgrounds = torch.cat(backgrounds) if decode_backgrounds else None
        alpha = torch.cat(alphas)
        from ..render.rasterize import project

        size = images.shape[-1]
        screen, _ = project(rest, cam, size, size)
        centre_world = av.head.v_template.mean(0, keepdim=True)[None].expand(len(azimuths), -1, -1)
        centre, _ = project(centre_world, cam, size, size)
        lo, hi = screen.amin(1), screen.amax(1)
        pad = 0.05 * (hi - lo)
        boxes = torch.cat([lo - pad, hi + pad], 1).clamp(0, size - 1)
        return images, backgrounds, centre[:, 0].round().long(), boxes, alpha

    def refresh_masks(self) -> None:
        """Segment the decoded neutral renders at every mask azimuth (the paper's 61 views)."""
        R = self.config.render.render_size
        N = len(self.mask_azimuths)
        # a uniform background per view (grey for SAM; the fallback segmenter needs it known)
        colours = upload(self._uniform(N, 3), self.device)
        background = colours[:, :, None, None].expand(N, 3, R, R).contiguous()
        # only a segmenter that compares with the background needs it decoded (SAM does not)
        needs = getattr(self.segmenter, "needs_backgrounds", False)
        images, backgrounds, centre, boxes, alpha = self.reference_views(self.mask_azimuths, background, needs)
        masks, found = self.segmenter(images, centre, boxes, backgrounds)
        coverage = torch.nn.functional.interpolate(alpha, size=masks.shape[-2:], mode="bilinear")[:, 0] > 0.5
        plausible = plausible_masks(masks, coverage, self.config.segment)
        usable = found & plausible
        if not bool(usable.all()):
            # no signal rather than a wrong one: those views keep the render's own coverage, so
            # L_seg neither grows nor trims the geometry there
            masks = torch.where(usable[:, None, None], masks, coverage)
            missing, implausible = int((~found).sum()), int((found & ~plausible).sum())
            self.mask_fallbacks += missing + implausible
            self.notes.append(f"iteration {self.iteration}: of {len(masks)} reference views, {missing} had no mask "
                              f"containing the centre pixel and {implausible} an implausible one (segment."
                              "max_frame_fraction / max_coverage_ratio); their render coverage was used")
        self.reference_masks = masks.cpu()

    # -- checkpoints ------------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        state = {
            "config": self.config.to_dict(),
            "iteration": self.iteration,
            "avatar": self.avatar.state_dict(),
            "texture_optim": self.texture_optim.state_dict(),
            "geometry_optim": self.geometry_optim.state_dict(),
            "generator": self.generator.get_state(),
            "lr_scale": self.lr_scale,
            "rollbacks": self.rollbacks,
            "guidance_nonfinite": self.guidance_nonfinite,
            "mask_fallbacks": self.mask_fallbacks,
            "history": self.history,
            "reference_masks": self.reference_masks,
            "background_pool": dataclasses.asdict(self.pool_draw) if self.pool_draw is not None else None,
            "budgets": {name: b.pairs for name, b in self.budgets.items() if b.pairs is not None},
            "notes": self.notes,
        }
        with atomic_write(self.checkpoint_path) as fh:
            torch.save(state, fh)

    def load_checkpoint(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        # tensors, numbers, strings and containers only: no pickled objects are accepted
        state = torch.load(self.checkpoint_path, map_location=self.device, weights_only=True)
        changed = changed_settings(state["config"], self.config.to_dict())
        if changed:
            raise ValueError(f"{self.checkpoint_path}: the checkpoint was made with other settings that change the "
                             f"result: {'; '.join(changed)}. Resume with the checkpoint's settings or start a new "
                             "--out folder")
        self.avatar.load_state_dict(state["avatar"])
        self.texture_optim.load_state_dict(state["texture_optim"])
        self.geometry_optim.load_state_dict(state["geometry_optim"])
        self.generator.set_state(state["generator"].cpu())  # map_location moved it with the rest
        self.iteration = state["iteration"]
        self.lr_scale = state["lr_scale"]
        self.rollbacks = state["rollbacks"]
        self.guidance_nonfinite = state.get("guidance_nonfinite", 0)
        self.mask_fallbacks = state.get("mask_fallbacks", 0)
        self.history = state["history"]
        self.reference_masks = state["reference_masks"]
        self.notes = state["notes"] + [f"resumed at iteration {self.iteration}"]
        pool = state.get("background_pool")
        self.pool_draw = BackgroundDraw(**{k: v.cpu() for k, v in pool.items()}) if pool is not None else None
        self._pool = None
        for name, pairs in (state.get("budgets") or {}).items():
            if name in self.budgets:
                self.budgets[name].pairs = pairs  # as sized (and grown) before the interruption
        for optim in (self.texture_optim, self.geometry_optim):  # saved groups override the fused kernel
            for group in optim.param_groups:
                group["fused"] = True
        self._apply_lr()
        self._good = self._snapshot()
        return True

    # -- the run ------------------------------------------------------------------------------------
    def _on_signal(self, signum, frame) -> None:
        if self._finishing and self._stop_signal is not None:
            raise KeyboardInterrupt  # a second signal during the final write: the user insists
        self._stop_signal = signum

    def _claim_outputs(self, resume: bool) -> list[str]:
        """Take the output's lock (``self._lock``), recover leftovers of an interrupted write and
        check the output policy under it; returns the notes. On a refusal nothing is left held."""
        created = make_run_dir(self.run_dir)
        self._lock = OutputLock(self.run_dir)
        try:
            self._lock.acquire()
            notes = self._lock.notes + recover_leftovers(self.out)
            notes += check_outputs(self.out, self.config, resume, self.overwrite, locked=True)
        except BaseException:
            self._lock.release()
            if created:
                clean_run_dir(self.run_dir)
            raise
        if not resume and self.checkpoint_path.is_file():  # --overwrite: the pending run is discarded
            self.checkpoint_path.unlink()
        return notes

    def run(self, resume: bool = False, stop_after: int | None = None) -> Path:
        """Optimise and write the bundle to ``out``; returns its path.

        ``stop_after``: stop (checkpointed, like a signal) once this many iterations are done.
        """
        c = self.config
        policy = self._claim_outputs(resume)
        try:
            return self._run(resume, stop_after, policy)
        finally:
            self._lock.release()

    def _run(self, resume: bool, stop_after: int | None, policy: list[str]) -> Path:
        c = self.config
        if resume and not self.load_checkpoint():
            self.notes.append("--resume: no checkpoint found, starting from the beginning")
        for note in policy + self.notes:  # the output policy's notes are not the avatar's: not in the bundle
            self.progress({"event": "note", "message": note})
        self.prepare_guidance()
        self._finishing = False
        handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)} \
            if _main_thread() else {}
        total = c.schedule.iterations
        start_time, start_iter = time.perf_counter(), self.iteration
        try:
            while self.iteration < total:
                losses = self.step()
                i = self.iteration
                # every state that leaves the loop (a log line, preview, checkpoint, the end) is checked first
                if (i % c.run.log_every == 0 or i % c.run.preview_every == 0 or i % c.run.checkpoint_every == 0
                        or i == total or i == stop_after or self._stop_signal is not None):
                    losses, good = self.check_finite(losses)
                    if good:  # a rolled-back state is a note, not a point of the history
                        self.history.append(losses)
                    rate = (i - start_iter) / max(time.perf_counter() - start_time, 1e-9)
                    self.progress({"event": "progress", "iteration": i, "total": total,
                                   "phase": self.schedule.phase(i - 1), "losses": losses,
                                   "it_per_s": rate, "eta_s": (total - i) / max(rate, 1e-9),
                                   "preview": self.latest_preview, **self.stability()})
                    if self.iteration != i:  # an overflowed budget: the iterations since are redone
                        if self._stop_signal is None:
                            continue
                        i = self.iteration
                if i % c.run.preview_every == 0 and i < total:
                    self.latest_preview = str(self.write_preview(self.run_dir / "previews" / f"iter_{i:06d}.png"))
                if i % c.run.checkpoint_every == 0 or self._stop_signal is not None or i == stop_after:
                    self.save_checkpoint()
                if self._stop_signal is not None or i == stop_after:
                    raise RunInterrupted(f"stopped at iteration {i} of {total}; checkpoint {self.checkpoint_path}")
            # the final write (seconds): a signal now is deferred until the bundle is complete, so that
            # a finished run is never lost to it (a second signal interrupts; the write then restores
            # the old bundle, or the next run does)
            self._finishing = True
            self.save_checkpoint()
            bundle = self.write_bundle()
            # the run folder (checkpoint, previews so far) has served its purpose
            for note in clean_run_dir(self.run_dir):
                self.progress({"event": "note", "message": note})
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
            self._finishing = False
        if self._stop_signal is not None:
            self.progress({"event": "note", "message": f"signal {signal.Signals(self._stop_signal).name} arrived "
                           "during the final write; the bundle was completed first"})
        self.progress({"event": "done", "iteration": self.iteration, "total": total, "bundle": str(bundle)})
        return bundle

    # -- outputs --------------------------------------------------------------------------------------
    @torch.no_grad()
    def preview_grid(self) -> np.ndarray:
        """Decoded views (top) and textureless views (bottom), neutral and one sampled expression."""
        R = self.config.render.render_size
        azimuths = [-30.0, 0.0, 30.0]
        grey = torch.full((3, 3, R, R), 0.5, device=self.device)
        images, _, _, _, _ = self.reference_views(azimuths, grey, decode_backgrounds=False)
        cam = self.renderer.camera(azimuths, 0.0, device=self.device)
        rest = self.avatar.vertices().expand(3, -1, -1)
        shade = self.renderer.shading(rest, self.avatar.head.faces, cam, size=images.shape[-1])
        shaded = composite(shade.image, shade.alpha, grey[:, :, : images.shape[-2], : images.shape[-1]])
        rows = [torch.cat(list(images), dim=2), torch.cat(list(shaded), dim=2)]
        grid = torch.cat(rows, dim=1).clamp(0, 1)
        return (grid.permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)

    def write_preview(self, path: Path) -> Path:
        from PIL import Image

        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as fh:
            Image.fromarray(self.preview_grid()).save(fh, format="PNG")
        return path

    def write_bundle(self) -> Path:
        from ..bundle.bake import bake_agreement, bake_texture
        from ..bundle.format import write_bundle
        from .plot import loss_plot

        c = self.config
        texture_rgb = bake_texture(self.avatar, self.renderer, self.guidance.decode, c.run.bake_size,
                                   c.run.bake_azimuths, c.run.bake_elevations)
        psnr = bake_agreement(self.avatar, self.renderer, self.guidance.decode, texture_rgb,
                              c.run.bake_azimuths, c.run.bake_elevations)
        rig = self.avatar.export_rig()
        latent = self.avatar.texture.detach()[0].cpu().numpy()
        from .. import __version__
        from ..bundle.format import SD1_LATENT_TO_RGB

        meta = {
            "prompt": c.prompt,
            "full_prompt": f"{c.guidance.prompt_prefix}{c.prompt}",
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "generator": f"diffhead {__version__}",
            "config": c.to_dict(),
            "counts": {"vertices": int(rig["v_template"].shape[0]), "faces": int(rig["f"].shape[0]),
                       "uvs": int(rig["vt"].shape[0]), "expression_components": int(rig["shapedirs"].shape[2]),
                       "joints": int(rig["kintree_table"].shape[1]), "iterations": self.iteration},
            "joint_names": list(self.avatar.head.joint_names),
            "units": "metres", "up": "+Y", "forward": "+Z",
            "latent_to_rgb": [list(r) for r in SD1_LATENT_TO_RGB],
            "texture_bake": {"size": c.run.bake_size, "psnr_vs_decoded_renders_db": round(psnr, 2),
                             "azimuths": list(c.run.bake_azimuths), "elevations": list(c.run.bake_elevations)},
            "stability": self.stability(),
            "notes": self.notes,
        }
        previews = {"final": self.preview_grid(), "losses": loss_plot(self.history)}
        return write_bundle(self.out, meta, rig, texture_rgb, latent, previews)


def check_outputs(out: str | Path, config: TrainConfig, resume: bool | None = False,
                  overwrite: bool = False, locked: bool = False) -> list[str]:
    """The output policy for a run into ``out`` (docs/bundle.md, "Output policy"); read-only, so
    the CLI calls it before anything loads. Raises :class:`~optimizer.outputs.OutputError`
    (exit 2) naming what was found; returns notes.

    ``resume`` None: not known yet (the pending-checkpoint rule is left to the later check);
    ``locked``: the caller holds the output's lock (else a run holding it is refused here).
    """
    out = Path(out)
    notes = check_bundle_target(out, config.prompt, config.run.seed, overwrite)
    run_dir = run_dir_of(out)
    check_run_dir(run_dir)
    if not locked:  # the caller is not the lock's holder: is anybody?
        OutputLock(run_dir).check_free()
    pending = run_dir / "checkpoint.pt"
    if resume is False and pending.is_file():
        where = _describe_checkpoint(pending)
        if not overwrite:
            raise OutputError(f"{pending}: a pending run ({where}) would be overwritten; continue it with --resume, or "
                              "pass --overwrite to discard it")
        notes.append(f"--overwrite: discarding the pending run in {pending} ({where})")
    return notes


def _describe_checkpoint(path: Path) -> str:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        config = state["config"]
        return (f"{config.get('prompt')!r}, seed {config['run']['seed']}, at iteration {state['iteration']} of "
                f"{config['schedule']['iterations']}")
    except Exception as exc:  # an unreadable checkpoint is still somebody's: describe, do not judge
        return f"unreadable: {type(exc).__name__}"


#: settings a resumed run may change: where it runs and how often it reports, not what it computes
RESUMABLE_SETTINGS = frozenset({"run.device", "run.checkpoint_every", "run.preview_every", "run.log_every"})


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_settings(saved: dict, now: dict) -> list[str]:
    """``"key: checkpoint X, now Y"`` for every setting (dotted key) that differs between two
    configs (``TrainConfig.to_dict``), except ``RESUMABLE_SETTINGS``."""
    a, b = _flatten(saved), _flatten(now)
    missing = object()
    return [f"{k}: checkpoint {a.get(k, 'unset')!r}, now {b.get(k, 'unset')!r}"
            for k in sorted(set(a) | set(b))
            if k not in RESUMABLE_SETTINGS and a.get(k, missing) != b.get(k, missing)]


def _adam(parameters, lr: float) -> torch.optim.Adam:
    """Adam as one fused kernel per step: its step counts stay on the device (the default
    implementation reads them on the host every step)."""
    return torch.optim.Adam(parameters, lr=lr, fused=True)


def _accepts_context(guidance) -> bool:
    import inspect

    try:
        return "context" in inspect.signature(guidance.loss).parameters
    except (TypeError, ValueError):
        return False


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def write_json_line(event: dict) -> None:
    print(json.dumps(event, default=float), flush=True)
