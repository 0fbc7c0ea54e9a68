"""How much work the soft silhouette is at each size (issue 26): not a CI test.

For the real FLAME template (enlarged, 16,227 vertices / 32,392 faces) seen from the paper's
reference views (elevation 0, azimuth -30, 0, +30 degrees), at silhouette sizes 64, 128, 256
and 512 px: the (face, pixel) candidate pairs of the faces' blur-padded bounding boxes (what
``CandidateBudget`` sizes, x ``render.budget_headroom`` = 1.5, on CUDA: every pair goes through
both passes there, fixed sizes) and the pairs kept for the backward pass (within the blur
radius, at most 75 per pixel). Device-independent counts, no timing.

    PYTHONPATH=$PWD:$PWD/blender_addon python tests/tools/silhouette_pairs.py
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--time", type=int, default=0, help="rounds of timing (0: counts only)")
    args = parser.parse_args(argv)
    from optimizer.head.template import prepare_template
    from optimizer.render import RenderConfig, Renderer
    from optimizer.render.rasterize import CandidateBudget, _boxes, project
    from optimizer.render.silhouette import blur_radius_for
    from tests.conftest import FLAME_PARTIAL, real_flame_arrays

    if not FLAME_PARTIAL.is_file():
        print(
            f"silhouette_pairs: error: {FLAME_PARTIAL}: the real FLAME extract is not there",
            file=sys.stderr,
        )
        return 2
    with np.load(FLAME_PARTIAL) as z:
        t = prepare_template(real_flame_arrays({k: z[k] for k in z.files}))
    v = torch.as_tensor(t.enlarged_vertices, dtype=torch.float32)[None]
    faces = torch.as_tensor(t.head.faces)
    config = RenderConfig()
    renderer = Renderer(config)
    radius = blur_radius_for(config.sigma)
    print(
        f"{v.shape[1]} vertices, {len(faces)} faces, sigma {config.sigma:g}, blur radius {radius:.3g} (NDC^2)"
    )
    for azimuth in (-30.0, 0.0, 30.0):
        camera = renderer.camera(azimuth)
        for size in (64, 128, 256, 512):
            screen, w = project(v, camera, size, size)
            corners = screen[0][faces]
            valid = (w[0][faces] > camera.znear).all(1)
            pad = math.sqrt(radius) * size / 2
            counts = _boxes(corners, valid, size, size, pad)[3]
            pairs = int(counts.sum())
            budget = CandidateBudget(config.budget_headroom)
            budgeted = budget.size_for(torch.tensor(pairs))
            print(
                f"azimuth {azimuth:+4.0f}, {size:3d} px: {pairs:>10,d} box pairs ({pairs / size**2:6.1f} a pixel), "
                f"budget {budgeted:>10,d}; {pairs / len(faces):7.1f} a face, pad {pad:.2f} px"
            )
    if args.time:
        sizes, camera = (64, 128, 512), renderer.camera(0.0)
        seconds: dict[int, list[float]] = {size: [] for size in sizes}
        for _ in range(args.time + 1):  # the first round warms up and is dropped
            for size in sizes:
                vertices = v.clone().requires_grad_()
                began = time.perf_counter()
                renderer.silhouette(vertices, faces, camera, size=size).square().mean().backward()
                seconds[size].append(time.perf_counter() - began)
        print(
            f"CPU, {torch.get_num_threads()} threads, frontal view, forward + backward, {args.time} rounds:"
        )
        for size, times in seconds.items():
            kept = times[1:]
            print(
                f"  {size:3d} px: median {1e3 * statistics.median(kept):8.0f} ms "
                f"(range {1e3 * min(kept):.0f}-{1e3 * max(kept):.0f})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
