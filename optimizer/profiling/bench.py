"""``diffhead bench``: per-stage timings and peak memory, printed (and as JSON).

``--stages iteration`` (the default) times the real training iteration (``Recipe.step``) of a
preset on the stand-in head, with the tiny offline models or SD 1.5-sized random-weight
models (``--size sd15``: Stable Diffusion 1.5's UNet, VAE and text tower, SAM ViT-H; the
real models' speed and memory without a download), per stage (``optimizer/profiling/timing.py``
synchronises at stage boundaries while profiling): draw (the host's random draws), upload
(cameras, expressions and backgrounds on the device), render_features (hard render +
downsample), render_shading, shading_encode, sds_guidance (the classifier-free-guidance
UNet pass with the SDS arithmetic), backward, soft_silhouette, geometry_losses,
optimizer_step, and the mask refresh (61 decoded views segmented) amortised over the
iterations between refreshes. It reports texture-only and dual (texture + geometry)
iterations, iterations/s measured without profiling (no synchronisation inside the loop),
``overhead_share`` = share of the profiled iteration spent outside the UNet pass, the preset's whole
schedule projected from these, and peak memory. One more iteration of each kind runs under
the host-sync audit (``optimizer/profiling/host_sync.py``: every call that would make the host wait
for a GPU, with its source line; on CUDA also the count ``set_sync_debug_mode`` reports) and
torch's FLOP counter, and a count of the operators dispatched (about one GPU kernel launch
each), per stage: device-independent figures, measurable on a CPU.

The renderer and guidance stages alone (``--stages render,guidance``):

- ``features_512_to_64``: hard rasterisation at 512 x 512, UV interpolation, latent texture
  lookup (4 channels, 512 x 512 texture), anti-aliased downsampling to 64 x 64, forward and
  backward (to the texture);
- ``shading_512_to_64``: the textureless Lambert render at 512, downsampled to 64;
- ``soft_silhouette_64`` / ``soft_silhouette_512``: forward and backward (to the vertices);

all on the stand-in head's optimiser template (lower neck removed, subdivided), one view.
Times are medians over ``repeats`` runs after one warm-up, in milliseconds per frame.
Peak memory: ``torch.cuda.max_memory_allocated`` on CUDA, the process's peak resident set
size on the CPU.
"""

from __future__ import annotations

import copy
import json
import platform
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from .timing import HOST_STAGES, StageTimer

__all__ = ["bench_render", "bench_guidance", "bench_iteration", "bench_precision", "main"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _seconds(fn: Callable[[], object], device: torch.device) -> float:
    """Wall time of one call of ``fn``, the device's queued work included."""
    _sync(device)
    begin = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - begin


def _time(fn: Callable[[], None], device: torch.device, repeats: int) -> float:
    fn()  # warm-up
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return statistics.median(times)


def _peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA {torch.version.cuda}, torch {torch.__version__})"
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads (torch {torch.__version__})"


def _template_mesh(device: torch.device):
    from ..head import load_head_model, prepare_template
    from ..head.standin import write_standin_head

    with tempfile.TemporaryDirectory() as tmp:
        head = load_head_model(write_standin_head(Path(tmp) / "head.pkl"))
    t = prepare_template(head.arrays)
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32, device=device)[None]
    f = torch.as_tensor(t.head.faces, device=device)
    uv = torch.as_tensor(t.head.uv_coords, dtype=torch.float32, device=device)
    uvf = torch.as_tensor(t.head.uv_faces, device=device)
    return v, f, uv, uvf


def bench_render(device: torch.device, repeats: int = 5) -> dict:
    """Renderer stage timings (ms per frame) and peak memory for one view."""
    from ..render import RenderConfig, Renderer

    v, f, uv, uvf = _template_mesh(device)
    renderer = Renderer(RenderConfig())
    camera = renderer.camera(10.0, device=device)
    texture = torch.randn(1, 4, 512, 512, device=device, requires_grad=True)
    results: dict[str, float] = {}

    def features():
        out = renderer.features(v, f, uv, uvf, texture, camera)
        out.image.square().mean().backward()

    def shading():
        renderer.shading(v, f, camera)

    def silhouette(size):
        vertices = v.detach().requires_grad_()

        def run():
            renderer.silhouette(vertices, f, camera, size=size).mean().backward()

        return run

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    results["features_512_to_64"] = _time(features, device, repeats)
    results["shading_512_to_64"] = _time(shading, device, repeats)
    results["soft_silhouette_64"] = _time(silhouette(64), device, repeats)
    render_peak = _peak_memory_mb(device)
    results["soft_silhouette_512"] = _time(silhouette(512), device, max(1, repeats // 2))
    return {
        "device": device_description(device),
        "faces": int(f.shape[0]),
        "vertices": int(v.shape[1]),
        "ms": results,
        "peak_memory_mb_without_512_silhouette": render_peak,
        "peak_memory_mb": _peak_memory_mb(device),
    }


def bench_guidance(
    device: torch.device, size: str = "tiny", repeats: int = 5, batch: int = 1
) -> dict:
    """One SDS step: the classifier-free-guidance UNet pass (2 x ``batch`` samples at 64 x 64)
    and the whole step (noise, UNet, gradient, surrogate backward), in ms.

    ``size="tiny"`` uses the offline tiny model (written to a temporary folder and loaded
    through the public path); ``"sd15"`` a random-weight UNet of SD 1.5's architecture (no
    download: the same speed as the real model), in the dtype the guidance would use.
    """
    from ..device import resolve_dtype
    from ..guidance.offline_models import sd15_unet, sd_alphas_cumprod, write_tiny_stable_diffusion
    from ..guidance.sds import (
        GuidanceConfig,
        StableDiffusionGuidance,
        UNetNoisePredictor,
        sds_gradient,
        sds_surrogate_loss,
    )

    if size == "tiny":
        with tempfile.TemporaryDirectory() as tmp:
            guidance = StableDiffusionGuidance(
                GuidanceConfig(model=str(write_tiny_stable_diffusion(Path(tmp) / "sd"))), device
            )
            uncond, cond = guidance.text_embeddings("a zombie")
        predictor = guidance.predictor
    else:
        dtype = resolve_dtype("auto", device)
        unet = sd15_unet(dtype).to(device).eval().requires_grad_(False)
        if device.type == "cuda":
            unet = unet.to(memory_format=torch.channels_last)
        predictor = UNetNoisePredictor(unet, sd_alphas_cumprod())
        uncond = torch.randn(1, 77, 768, device=device)
        cond = torch.randn(1, 77, 768, device=device)
    latents = torch.randn(batch, 4, 64, 64, device=device, requires_grad=True)
    t = torch.full((batch,), 500, device=device, dtype=torch.long)
    noise = torch.randn(batch, 4, 64, 64, device=device)
    embeddings = torch.cat([uncond.expand(batch, -1, -1), cond.expand(batch, -1, -1)])

    def unet_pass():
        predictor(torch.cat([latents.detach()] * 2), torch.cat([t, t]), embeddings)

    def sds_step():
        g = sds_gradient(predictor, latents, t, noise, uncond, cond, 100.0)
        sds_surrogate_loss(latents, g).backward()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    return {
        "device": device_description(device),
        "model": "tiny offline SD" if size == "tiny" else "SD 1.5 architecture, random weights",
        "dtype": str(predictor.unet.dtype),
        "batch": batch,
        "ms": {
            "unet_cfg_pass": _time(unet_pass, device, repeats),
            "sds_step": _time(sds_step, device, repeats),
        },
        "peak_memory_mb": _peak_memory_mb(device),
    }


PRECISIONS = {  # name -> (weights dtype, autocast dtype)
    "float16": (torch.float16, None),
    "bfloat16": (torch.bfloat16, None),
    "float16_autocast": (torch.float32, torch.float16),
    "bfloat16_autocast": (torch.float32, torch.bfloat16),
}


def bench_precision(
    device: torch.device,
    size: str = "sd15",
    samples: int = 8,
    guidance_scale: float = 100.0,
    seed: int = 0,
) -> dict:
    """The SDS gradient in half precision against float32, on the same inputs.

    For ``samples`` draws (timesteps spread evenly over 20..980, latents, noise and text
    embeddings ``N(0, 1)``), ``g = eps_u + s (eps_c - eps_u) - eps`` at CFG ``s`` with w = 1
    (the paper's), from the float32 UNet and from each entry of ``PRECISIONS`` (half weights, or
    float32 weights under ``torch.autocast``). Reports per precision the relative error
    ``|g_half - g_32| / |g_32|`` (median, max over the draws), the same for the guided
    difference ``s (eps_c - eps_u)`` alone, and the cosine between the gradients. ``size``:
    ``"sd15"`` (SD 1.5's UNet architecture, random weights) or ``"tiny"``.
    """
    from ..guidance.offline_models import sd15_unet, sd_alphas_cumprod
    from ..guidance.sds import UNetNoisePredictor, guided_noise, noisy_latents

    g = torch.Generator().manual_seed(seed)
    if size == "sd15":
        torch.manual_seed(seed)
        unet32, width = sd15_unet().to(device).eval().requires_grad_(False), 768
    else:
        from diffusers import UNet2DConditionModel

        with tempfile.TemporaryDirectory() as tmp:
            from ..guidance.offline_models import write_tiny_stable_diffusion

            folder = write_tiny_stable_diffusion(Path(tmp) / "sd", seed)
            unet32 = (
                UNet2DConditionModel.from_pretrained(folder, subfolder="unet")
                .to(device)
                .eval()
                .requires_grad_(False)
            )
        width = int(unet32.config.cross_attention_dim)
    alphas = sd_alphas_cumprod()
    timesteps = torch.linspace(20, 980, samples).round().long()
    draws = [
        (
            torch.randn(1, 4, 64, 64, generator=g),
            torch.randn(1, 4, 64, 64, generator=g),
            torch.randn(1, 77, width, generator=g),
            torch.randn(1, 77, width, generator=g),
        )
        for _ in range(samples)
    ]

    def gradients(predictor) -> list[tuple[Tensor, Tensor]]:
        out = []
        for k, (z, eps, uncond, cond) in enumerate(draws):
            z, eps, uncond, cond = (x.to(device) for x in (z, eps, uncond, cond))
            t = timesteps[k : k + 1].to(device)
            x_t = noisy_latents(alphas.to(device)[t][:, None, None, None], z, eps)
            eps_u, eps_c = (e.double().cpu() for e in guided_noise(predictor, x_t, t, uncond, cond))
            diff = guidance_scale * (eps_c - eps_u)
            out.append(
                (eps_u + diff - eps.double().cpu(), diff)
            )  # w = 1: sds_gradient's arithmetic
        return out

    reference = gradients(UNetNoisePredictor(unet32, alphas))
    rows = {}
    for name, (weights, autocast) in PRECISIONS.items():
        unet = unet32 if weights == torch.float32 else copy.deepcopy(unet32).to(weights)
        start = time.perf_counter()
        half = gradients(UNetNoisePredictor(unet, alphas, autocast=autocast))
        seconds = (time.perf_counter() - start) / samples
        del unet
        rel = [float((h - r).norm() / r.norm()) for (h, _), (r, _) in zip(half, reference)]
        rel_diff = [float((h - r).norm() / r.norm()) for (_, h), (_, r) in zip(half, reference)]
        cos = [
            float(torch.nn.functional.cosine_similarity(h.flatten(), r.flatten(), dim=0))
            for (h, _), (r, _) in zip(half, reference)
        ]
        rows[name] = {
            "rel_error_median": statistics.median(rel),
            "rel_error_max": max(rel),
            "guided_difference_rel_error_median": statistics.median(rel_diff),
            "cosine_min": min(cos),
            "finite": all(bool(torch.isfinite(h).all()) for h, _ in half),
            "seconds_per_draw": seconds,
        }
    return {
        "device": device_description(device),
        "model": f"{size} UNet, random weights",
        "guidance_scale": guidance_scale,
        "samples": samples,
        "timesteps": timesteps.tolist(),
        "precisions": rows,
    }


def _print_precision(r: dict) -> None:
    print(
        f"SDS gradient in half precision vs float32: {r['model']}, CFG {r['guidance_scale']:g}, "
        f"{r['samples']} draws (t = {r['timesteps']}), on {r['device']}"
    )
    print(
        f"  {'precision':<20} {'rel err median':>15} {'rel err max':>12} {'s(eps_c-eps_u) median':>22} "
        f"{'cosine min':>11} {'s / draw':>9}"
    )
    for name, row in r["precisions"].items():
        print(
            f"  {name:<20} {row['rel_error_median']:15.2e} {row['rel_error_max']:12.2e} "
            f"{row['guided_difference_rel_error_median']:22.2e} {row['cosine_min']:11.6f} {row['seconds_per_draw']:9.1f}"
        )


def _stage_ms(timer, steps: int) -> dict[str, float]:
    return {name: 1e3 * sum(times) / steps for name, times in timer.seconds.items()}


def _cuda_syncs(step: Callable[[], None]) -> int:
    """Synchronisations CUDA itself reports during ``step`` (``set_sync_debug_mode``)."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum(1 for w in caught if "synchroniz" in str(w.message))


def _audit(step: Callable[[], object], recipe) -> dict:
    """One iteration under the host-sync audit and the FLOP counter (``optimizer/profiling/timing.py``)."""
    with recipe.timer.audit() as audit:
        step()
    out = {
        "host_syncs": audit.count(),
        "host_syncs_by_stage": audit.by_stage(),
        "host_sync_sites": [
            f"{stage} {kind} {where} x{n}" for stage, kind, where, n in audit.where()[:12]
        ],
        "gflop_by_stage": {k: round(v, 3) for k, v in recipe.timer.gflop.items() if v > 0},
        # the device's operators: the draw stage's are host arithmetic, launching nothing on a GPU
        "operators": sum(n for stage, n in recipe.timer.ops.items() if stage not in HOST_STAGES),
        "operators_by_stage": dict(recipe.timer.ops),
    }
    if recipe.device.type == "cuda":
        out["cuda_syncs_reported"] = _cuda_syncs(step)
    return out


def _iteration_figures(recipe, start: int, repeats: int) -> dict:
    """Profiled per-stage ms and unprofiled ms per iteration of the kind iteration ``start``
    is (every measured step is run as iteration ``start``, so a window never crosses into
    another phase of the schedule), and one audited iteration's sync points and FLOPs."""
    from ..train.guard import RunGuard

    device = recipe.device

    def step():
        return recipe.step(iteration=start)

    for _ in range(2):  # warm-up: allocations, lazy loading; the first sizes the rasteriser budgets
        step()  # and the second compiles what is to be compiled
    audit = _audit(step, recipe)
    recipe.timer.reset()
    recipe.timer.enabled = True
    for _ in range(repeats):
        step()
    recipe.timer.enabled = False
    stages = _stage_ms(recipe.timer, repeats)
    guard = RunGuard(recipe)
    _sync(device)
    begin = time.perf_counter()
    for _ in range(repeats):
        losses = step()
    guard.check(losses)  # the loop's one sync per log interval
    iteration_ms = 1e3 * (time.perf_counter() - begin) / repeats
    unet, profiled = stages.get("sds_guidance", 0.0), sum(stages.values())
    # from the profiled stages (one measurement): the unprofiled loop overlaps host and GPU work
    return {
        "stages_ms": stages,
        "profiled_ms": profiled,
        "iteration_ms": iteration_ms,
        "iterations_per_s": 1e3 / iteration_ms,
        "overhead_share": 1 - unet / profiled,
        **audit,
    }


def write_models(folder: Path, size: str = "tiny") -> tuple[Path, Path, Path]:
    """The Stable Diffusion, SAM and tiny-autoencoder folders the benchmark loads: tiny, or
    SD 1.5 / SAM ViT-H sized (TAESD is written at its real size either way)."""
    from ..guidance.offline_models import (
        write_random_sam,
        write_random_stable_diffusion,
        write_tiny_autoencoder,
        write_tiny_sam,
        write_tiny_stable_diffusion,
    )

    taesd = write_tiny_autoencoder(folder / "taesd")
    if size == "tiny":
        return write_tiny_stable_diffusion(folder / "sd"), write_tiny_sam(folder / "sam"), taesd
    return write_random_stable_diffusion(folder / "sd"), write_random_sam(folder / "sam"), taesd


def bench_iteration(
    device: torch.device,
    size: str = "tiny",
    preset: str = "paper",
    repeats: int = 5,
    overrides: list[str] | None = None,
    models: tuple[Path, Path, Path] | None = None,
) -> dict:
    """The training loop of ``preset`` (with ``section.key=value`` ``overrides``): per-stage
    times of texture-only and dual iterations, the mask refresh, and the whole schedule
    projected from them. ``models``: already written folders (:func:`write_models`)."""
    from ..head.standin import write_standin_head
    from ..train.config import build_config
    from ..train.recipe import Recipe
    from ..train.schedule import Schedule

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        start = time.perf_counter()
        sd, sam, taesd = models or write_models(tmp, size)
        write_s = time.perf_counter() - start
        config = build_config(
            "a zombie",
            preset,
            overrides=[
                f"inputs.flame={json.dumps(str(write_standin_head(tmp / 'head.pkl')))}",
                f"guidance.model={json.dumps(str(sd))}",
                f"segment.model={json.dumps(str(sam))}",
                f"guidance.tiny_vae={json.dumps(str(taesd))}",
                f"run.device={json.dumps(device.type)}",
                *(overrides or []),
            ],
        )
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        recipe = Recipe(config, timer=StageTimer(device))
        recipe.guidance.prepare(
            recipe.training_prompts()
        )  # loads the models; the text encoder is freed, as in a run
        schedule = Schedule(config.schedule)
        c = config.schedule
        iterations = range(c.iterations)
        dual = [i for i in iterations if schedule.geometry_step(i) is not None]
        refreshes = sum(1 for i in dual if schedule.refresh_masks(i))
        # the mask refresh: decoded neutral views, segmented (models loaded first, not timed)
        _ = (recipe.segmenter, recipe.guidance.vae)  # lazy properties: loading them is not timed
        if device.type == "cuda":
            recipe.masks.refresh()  # warm-up: kernel selection, allocator (too slow to repeat on a CPU)
        refresh_s = _seconds(recipe.masks.refresh, device)
        # drawn and encoded once per run: timed apart, like the refresh
        views = recipe.views
        pool_s = _seconds(views.background_pool, device) if views.pools_backgrounds else 0.0
        # a texture-only iteration past the alpha ramp (shading cue on), and a dual one
        texture_only = [i for i in iterations if schedule.geometry_step(i) is None]
        texture_start = next(
            (i for i in texture_only if i >= c.alpha_ramp), texture_only[0] if texture_only else 0
        )
        texture = _iteration_figures(recipe, texture_start, repeats) if texture_only else None
        dual_figures = _iteration_figures(recipe, dual[0] + 1, repeats) if dual else None
        n_texture = c.iterations - len(dual)
        total_s = (
            (
                n_texture * (texture["iteration_ms"] if texture else 0)
                + len(dual) * (dual_figures["iteration_ms"] if dual_figures else 0)
            )
            / 1e3
            + refreshes * refresh_s
            + pool_s
        )
        between = len(dual) / max(refreshes, 1)
        if dual_figures:
            dual_figures["mask_refresh_amortised_ms"] = 1e3 * refresh_s / between
        return {
            "device": device_description(device),
            "models": "tiny offline"
            if size == "tiny"
            else "SD 1.5 size, random weights (UNet, VAE, text tower); SAM ViT-H (the default facebook/sam-vit-huge)",
            "unet_dtype": str(recipe.guidance.predictor.unet.dtype),
            "preset": preset,
            "overrides": list(overrides or []),
            "shading_encoder": config.run.shading_encoder,
            "rasteriser_sizes": "fixed budget" if recipe.state.budgets else "exact",
            "mask_views": config.run.mask_views,
            "texture_iteration": texture,
            "dual_iteration": dual_figures,
            "mask_refresh_s": refresh_s,
            "background_pool_s": pool_s,
            "schedule": {
                "iterations": c.iterations,
                "texture_only": n_texture,
                "dual": len(dual),
                "mask_refreshes": refreshes,
            },
            "projected_run_s": total_s,
            "model_write_s": write_s,
            "peak_memory_mb": _peak_memory_mb(device),
        }


#: the speed targets for one H100 and the SD 1.5 architecture (docs/performance.md): (figure, limit, what)
TARGETS = (
    (
        "overhead_share",
        0.25,
        "share of a paper iteration outside the UNet pass (texture-only, dual)",
    ),
    ("paper_run_min", 6.0, "the paper preset's 20,000 iterations, projected, minutes"),
    ("peak_memory_gb", 6.0, "peak memory (CUDA: max allocated; CPU: resident set), GB"),
    ("mask_refresh_s", 5.0, "one mask refresh of the run's views (61 in the presets), seconds"),
)


def bench_targets(
    device: torch.device, size: str = "sd15", repeats: int = 5, overrides: list[str] | None = None
) -> dict:
    """The GPU check as one run: the ``paper`` and ``fast`` presets on the same written models
    (with ``size="tiny"`` TAESD is still real-sized, so it is slower than the tiny SD VAE),
    and on CUDA the paper preset with the UNet compiled to CUDA graphs and the renderer
    compiled, against
    :data:`TARGETS` (``overrides`` apply to every run)."""
    common = list(overrides or [])
    runs = {
        "paper": common,
        "paper, tiny_vae shading encoder": [*common, 'run.shading_encoder="tiny_vae"'],
        "fast": common,
    }
    if device.type == "cuda":
        runs["paper, compiled (UNet as CUDA graphs, renderer)"] = [
            *common,
            'guidance.compile="reduce-overhead"',
            "render.compile=true",
        ]
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        models = write_models(Path(tmp), size)
        write_s = time.perf_counter() - start
        results = {}
        for name, overrides in runs.items():
            if device.type == "cuda":
                torch.cuda.empty_cache()
            results[name] = bench_iteration(
                device, size, name.split(",")[0], repeats, overrides, models
            )
    paper = results["paper"]
    figures = {
        "overhead_share": max(
            paper[k]["overhead_share"]
            for k in ("texture_iteration", "dual_iteration")
            if paper[k] is not None
        ),
        "paper_run_min": paper["projected_run_s"] / 60,
        "peak_memory_gb": max(r["peak_memory_mb"] for r in results.values()) / 1024,
        "mask_refresh_s": paper["mask_refresh_s"],
    }
    targets = [
        {"figure": k, "value": figures[k], "limit": limit, "met": figures[k] <= limit, "what": what}
        for k, limit, what in TARGETS
    ]
    return {
        "device": device_description(device),
        "model_write_s": write_s,
        "targets": targets,
        "runs": results,
    }


def _print_targets(r: dict) -> None:
    print(f"targets on {r['device']}:")
    for t in r["targets"]:
        print(
            f"  {'met ' if t['met'] else 'MISS'} {t['figure']:<16} {t['value']:8.2f} (limit {t['limit']:g}): {t['what']}"
        )
    for name, run in r["runs"].items():
        kinds = [
            (k, run[f"{k}_iteration"])
            for k in ("texture", "dual")
            if run[f"{k}_iteration"] is not None
        ]
        times = ", ".join(
            f"{k} {it['iteration_ms']:.1f} ms ({it['host_syncs']} sync points)" for k, it in kinds
        )
        print(
            f"  {name}: {times}, refresh {run['mask_refresh_s']:.2f} s, "
            f"run {run['projected_run_s'] / 60:.1f} min projected, peak {run['peak_memory_mb']:.0f} MB"
        )


def _print_iteration(r: dict) -> None:
    print(
        f"training loop, preset {r['preset']}{' with ' + ' '.join(r['overrides']) if r['overrides'] else ''} "
        f"({r['models']}; UNet {r['unet_dtype']}, shading encoder {r['shading_encoder']}, "
        f"rasteriser sizes {r['rasteriser_sizes']}) on {r['device']}"
    )
    for kind in ("texture_iteration", "dual_iteration"):
        it = r[kind]
        if it is None:
            continue
        print(
            f"  {kind.replace('_', ' ')}: {it['iteration_ms']:.1f} ms ({it['iterations_per_s']:.2f} it/s), "
            f"overhead_share {it['overhead_share']:.2f}"
        )
        gflop, ops = it["gflop_by_stage"], it["operators_by_stage"]
        for stage, ms in sorted(it["stages_ms"].items(), key=lambda kv: -kv[1]):
            work = f"{gflop[stage]:10.3g} GFLOP" if stage in gflop else " " * 16
            print(f"    {stage:<22} {ms:9.1f} ms{work} {ops.get(stage, 0):6d} operators")
        if "mask_refresh_amortised_ms" in it:
            print(f"    {'mask refresh, amortised':<22} {it['mask_refresh_amortised_ms']:9.1f} ms")
        cuda = (
            f", {it['cuda_syncs_reported']} reported by CUDA" if "cuda_syncs_reported" in it else ""
        )
        print(f"    host-device sync points per iteration: {it['host_syncs']}{cuda}")
        for site in it["host_sync_sites"]:
            print(f"      {site}")
    s = r["schedule"]
    print(f"  mask refresh ({r['mask_views']} views): {r['mask_refresh_s']:.2f} s")
    print(
        f"  whole schedule ({s['iterations']} iterations: {s['texture_only']} texture-only, {s['dual']} dual, "
        f"{s['mask_refreshes']} mask refreshes): {r['projected_run_s'] / 60:.1f} min projected"
    )
    print(f"  peak memory {r['peak_memory_mb']:.0f} MB")


def main(
    device: str = "auto",
    as_json: bool = False,
    repeats: int = 5,
    size: str = "tiny",
    stages: tuple[str, ...] = ("iteration",),
    preset: str = "paper",
    overrides: list[str] | None = None,
) -> int:
    from ..device import resolve_device

    dev = resolve_device(device)
    unknown = set(stages) - {"iteration", "render", "guidance", "targets", "precision"}
    if unknown:
        raise ValueError(
            f"unknown bench stage(s) {', '.join(sorted(unknown))}: choose iteration, render, guidance, "
            "targets, precision"
        )
    report = {}
    if "targets" in stages:
        report["targets"] = bench_targets(dev, size, repeats, overrides)
    if "iteration" in stages:
        report["iteration"] = bench_iteration(dev, size, preset, repeats, overrides)
    if "render" in stages:
        report["render"] = bench_render(dev, repeats)
    if "guidance" in stages:
        report["guidance"] = bench_guidance(dev, size, repeats)
    if "precision" in stages:
        report["precision"] = bench_precision(dev, size, samples=repeats)
    if as_json:
        print(json.dumps(report, indent=2))
        return 0
    if "precision" in report:
        _print_precision(report["precision"])
    if "targets" in report:
        _print_targets(report["targets"])
    if "iteration" in report:
        _print_iteration(report["iteration"])
    if "render" in report:
        r = report["render"]
        print(f"device: {r['device']}")
        print(f"renderer, mesh: {r['vertices']} vertices, {r['faces']} faces (stand-in template)")
        for stage, ms in r["ms"].items():
            print(f"  {stage:<24} {ms:9.1f} ms / frame")
        print(
            f"  peak memory {r['peak_memory_mb']:.0f} MB "
            f"({r['peak_memory_mb_without_512_silhouette']:.0f} MB before the 512 px silhouette)"
        )
    if "guidance" in report:
        g = report["guidance"]
        print(f"guidance: {g['model']}, {g['dtype']}, batch {g['batch']}, on {g['device']}")
        for stage, ms in g["ms"].items():
            print(f"  {stage:<24} {ms:9.1f} ms")
        print(f"  peak memory {g['peak_memory_mb']:.0f} MB")
    return 0
