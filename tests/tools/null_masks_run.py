"""The null test's variants (issue 26): how far L_seg alone moves a mesh whose masks are its own.

``tests/train/test_geometry_growth.py``'s null run (the real Trainer's dual step on the real FLAME
topology, no SDS, the regularisers off, reference masks made from the initial mesh itself) with
a choice of silhouette size, geometry learning rate, iteration count and masks:

- ``--masks hard`` (the test's): the initial mesh's hard rasterised outline;
- ``--masks soft``: the initial mesh's *soft* silhouette as the loss computes it, at 0.5 (the
  helper's ``as_the_loss_sees_it``): the mesh is then on the loss's own level set, so whatever
  moves it is L_seg's pull towards a binary silhouette, not a mismatch between the soft
  silhouette (fatter than the hard one, 1.5 mm at FLAME's outline) and the hard outline.

One line per run: the distance of the final vertices to the initial *surface* (trimesh's closest
point), mean / 99th percentile / max, and the silhouette IoU.

    PYTHONPATH=$PWD python tests/tools/null_masks_run.py --silhouette-size mask --masks soft

Needs the real FLAME extract in ../shared (``tests/conftest.py``'s ``FLAME_PARTIAL``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from optimizer.head.mesh import vertex_normals


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument(
        "--lr", type=float, default=2e-3, help="optim.geometry_lr (the test's 2e-3)"
    )
    parser.add_argument(
        "--silhouette-size", default="mask", help="render.silhouette_size: pixels or 'mask'"
    )
    parser.add_argument(
        "--render-size",
        type=int,
        default=None,
        help="render.render_size, the masks' resolution (the smoke preset's 128; the paper's 512)",
    )
    parser.add_argument("--masks", choices=("hard", "soft"), default="hard")
    parser.add_argument(
        "--weights",
        choices=("seg-alone", "paper"),
        default="seg-alone",
        help="the regularisers off (the null test's) or at the paper's weights",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the CPU is shared)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from optimizer.head.regions import derive_regions
    from tests.conftest import FLAME_PARTIAL, real_flame_arrays
    from tests.train.test_geometry_growth import (
        L_SEG_ALONE,
        null_run,
        seen_by_the_views,
        write_flame_file,
    )

    if not FLAME_PARTIAL.is_file():
        print(
            f"null_masks_run: error: {FLAME_PARTIAL}: the real FLAME extract is not there",
            file=sys.stderr,
        )
        return 2
    size = args.silhouette_size if args.silhouette_size == "mask" else int(args.silhouette_size)
    weights = {} if args.weights == "paper" else L_SEG_ALONE
    sizes = (
        {}
        if args.render_size is None
        else {"render.render_size": args.render_size, "render.latent_size": args.render_size // 8}
    )
    with np.load(FLAME_PARTIAL) as z, tempfile.TemporaryDirectory() as tmp:
        arrays = real_flame_arrays({k: z[k] for k in z.files})
        flame_file = write_flame_file(arrays, Path(tmp) / "flame_partial.npz")
        run = null_run(
            Path(tmp),
            flame_file,
            size,
            args.iterations,
            args.masks == "soft",
            **weights,
            **sizes,
            **{"optim.geometry_lr": args.lr},
        )
    print(
        run.line(
            f"{args.masks} masks, {args.weights}, {args.iterations} iterations at lr {args.lr:g}"
        ),
        flush=True,
    )
    # where the shape moved: by region, and over the vertices some view's outline can hold
    start = run.start.double().numpy()
    faces = run.trainer.recipe.template.head.faces
    regions = derive_regions(start, faces)
    normals = torch.as_tensor(vertex_normals(start, faces), dtype=torch.float32)
    regions["on an outline"] = (
        seen_by_the_views(normals, run.trainer.recipe.mask_azimuths).numpy() & ~regions["eyeballs"]
    )
    regions["off every outline"] = ~regions["on an outline"] & ~regions["eyeballs"]
    for name in (
        "eyeballs",
        "face",
        "forehead",
        "scalp",
        "neck",
        "on an outline",
        "off every outline",
    ):
        d = run.distance[regions[name]]
        print(
            f"  {name:>18}: {len(d):5d} vertices, distance mean {1e3 * d.mean():.2f}, p99 "
            f"{1e3 * np.quantile(d, 0.99):.2f}, max {1e3 * d.max():.2f} mm",
            flush=True,
        )
    worst = int(np.argmax(run.distance))
    print(
        f"  worst vertex {worst} at {np.round(1e3 * start[worst]).astype(int).tolist()} mm: "
        f"{', '.join(n for n, m in regions.items() if m[worst])}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
