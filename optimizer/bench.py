"""``diffhead bench``: per-stage timings and peak memory, printed (and as JSON).

Stages measured so far (the renderer; guidance and the full iteration join as they land):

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

import json
import platform
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import torch

__all__ = ["bench_render", "main"]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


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
    from .head import load_head_model, prepare_template
    from .head.standin import write_standin_head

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
    from .render import RenderConfig, Renderer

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


def main(device: str = "auto", as_json: bool = False, repeats: int = 5) -> int:
    dev = torch.device("cuda" if device == "auto" and torch.cuda.is_available() else
                       ("cpu" if device == "auto" else device))
    report = {"render": bench_render(dev, repeats)}
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        r = report["render"]
        print(f"device: {r['device']}")
        print(f"mesh: {r['vertices']} vertices, {r['faces']} faces (stand-in template)")
        for stage, ms in r["ms"].items():
            print(f"  {stage:<24} {ms:9.1f} ms / frame")
        print(f"  peak memory {r['peak_memory_mb']:.0f} MB "
              f"({r['peak_memory_mb_without_512_silhouette']:.0f} MB before the 512 px silhouette)")
    return 0
