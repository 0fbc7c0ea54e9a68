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
import time
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--lr", type=float, default=2e-3, help="optim.geometry_lr (the test's 2e-3)")
    parser.add_argument("--silhouette-size", default="mask", help="render.silhouette_size: pixels or 'mask'")
    parser.add_argument("--masks", choices=("hard", "soft"), default="hard")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the CPU is shared)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    import trimesh

    from tests.conftest import FLAME_PARTIAL, real_flame_arrays
    from tests.train.helpers import TargetMeshSegmenter
    from tests.train.test_geometry_growth import L_SEG_ALONE, geometry_trainer, silhouette_iou, write_flame_file

    if not FLAME_PARTIAL.is_file():
        print(f"null_masks_run: error: {FLAME_PARTIAL}: the real FLAME extract is not there", file=sys.stderr)
        return 2
    size = args.silhouette_size if args.silhouette_size == "mask" else int(args.silhouette_size)
    with np.load(FLAME_PARTIAL) as z, tempfile.TemporaryDirectory() as tmp:
        arrays = real_flame_arrays({k: z[k] for k in z.files})
        flame_file = write_flame_file(arrays, Path(tmp) / "flame_partial.npz")
        trainer = geometry_trainer(Path(tmp), flame_file, size, **L_SEG_ALONE, **{
            "optim.geometry_lr": args.lr, "schedule.iterations": args.iterations,
            "schedule.mask_every": 10 * args.iterations, "run.log_every": args.iterations})
        with torch.no_grad():
            start = trainer.avatar.vertices()[0].clone()
        trainer._segmenter = TargetMeshSegmenter(trainer, start, as_the_loss_sees_it=args.masks == "soft")
        before = silhouette_iou(trainer, start)
        began = time.perf_counter()
        for _ in range(args.iterations):
            trainer.step()
        seconds = time.perf_counter() - began
        with torch.no_grad():
            end = trainer.avatar.vertices()[0]
        surface = trimesh.Trimesh(start.double().numpy(), trainer.template.head.faces, process=False)
        _, distance, _ = trimesh.proximity.closest_point(surface, end.double().numpy())
        print(f"silhouette {trainer.config.render.silhouette_pixels} px, {args.masks} masks at "
              f"{trainer.config.render.render_size} px, L_seg alone, lr {args.lr:g}, {args.iterations} iterations: "
              f"distance to the initial surface mean {1e3 * distance.mean():.2f}, p99 "
              f"{1e3 * np.quantile(distance, 0.99):.2f}, max {1e3 * distance.max():.2f} mm; IoU with the hard outline "
              f"{before:.3f} -> {silhouette_iou(trainer, start):.3f} ({seconds:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
