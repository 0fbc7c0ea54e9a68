"""The hat test run long, at a chosen geometry learning rate (issue 26): not a CI test.

``tests/train/test_geometry_growth.py``'s 3 cm hat (the real Trainer's dual step on the real
FLAME topology, analytic masks of the target, no SDS, the paper's loss weights) for
``--iterations`` dual iterations at ``--lr`` (the paper's 1e-4 by default; the test runs 300 at
2e-3). Every ``--every`` iterations one line on stdout (and one JSON line in ``--json``): the
soft silhouette's IoU with the target and the outward growth over the grown vertices the
views see and over all grown vertices, as fractions of the target's growth there.

    PYTHONPATH=$PWD:$PWD/blender_addon python tests/tools/hat_growth_run.py --iterations 2000

Needs the real FLAME extract in ../shared (``tests/conftest.py``'s ``FLAME_PARTIAL``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--every", type=int, default=500)
    parser.add_argument(
        "--lr", type=float, default=1e-4, help="optim.geometry_lr (the paper's: 1e-4)"
    )
    parser.add_argument("--peak", type=float, default=0.03, help="the hat's height in metres")
    parser.add_argument(
        "--silhouette-size", default="64", help="render.silhouette_size: pixels or 'mask'"
    )
    parser.add_argument(
        "--prior-form", default="norm", choices=("norm", "squared"), help="loss.prior_form"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the CPU is shared)")
    parser.add_argument(
        "--json", type=Path, default=None, help="append one JSON line per report here"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    from tests.conftest import FLAME_PARTIAL, real_flame_arrays
    from tests.train.helpers import TargetMeshSegmenter
    from tests.train.test_geometry_growth import (
        crown_growth,
        geometry_trainer,
        growth,
        silhouette_iou,
        write_flame_file,
    )

    if not FLAME_PARTIAL.is_file():
        print(
            f"hat_growth_run: error: {FLAME_PARTIAL}: the real FLAME extract is not there",
            file=sys.stderr,
        )
        return 2
    size = args.silhouette_size if args.silhouette_size == "mask" else int(args.silhouette_size)
    with np.load(FLAME_PARTIAL) as z, tempfile.TemporaryDirectory() as tmp:
        arrays = real_flame_arrays({k: z[k] for k in z.files})
        flame_file = write_flame_file(arrays, Path(tmp) / "flame_partial.npz")
        trainer = geometry_trainer(
            Path(tmp),
            flame_file,
            size,
            **{
                "optim.geometry_lr": args.lr,
                "schedule.iterations": args.iterations,
                "schedule.mask_every": 10 * args.iterations,
                "run.log_every": args.iterations,
                "loss.prior_form": args.prior_form,
            },
        )
        w = trainer.config.loss
        assert (w.seg, w.offset, w.laplacian, w.prior) == (
            1000,
            0.5,
            5000,
            5000,
        )  # the paper's weights
        with torch.no_grad():
            start = trainer.recipe.avatar.vertices()[0].clone()
        h, directions = crown_growth(trainer, args.peak)
        target = start + h[:, None] * directions
        trainer.recipe._segmenter = TargetMeshSegmenter(trainer, target)

        def report(iteration: int, seconds: float, losses: dict | None) -> None:
            fraction, outward, grown, seen = growth(
                trainer, start, target, h, directions, args.peak
            )
            row = {
                "iteration": iteration,
                "lr": args.lr,
                "peak": args.peak,
                "silhouette_size": args.silhouette_size,
                "prior_form": args.prior_form,
                "iou": silhouette_iou(trainer, target),
                "seen": fraction["seen"],
                "grown": fraction["grown"],
                "seen_cm": 100 * float(outward[seen].mean()),
                "seen_target_cm": 100 * float(h[seen].mean()),
                "seconds": seconds,
            }
            if losses is not None:
                row.update({k: float(losses[k]) for k in ("seg", "offset", "laplacian", "prior")})
            print(
                f"{iteration:6d} it: IoU {row['iou']:.4f}, outward growth seen {row['seen']:.1%} "
                f"({row['seen_cm']:.2f} of {row['seen_target_cm']:.2f} cm), grown {row['grown']:.1%}; "
                f"{seconds:.0f} s",
                flush=True,
            )
            if args.json is not None:
                with args.json.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")

        began = time.perf_counter()
        report(0, 0.0, None)
        for i in range(1, args.iterations + 1):
            losses = trainer.recipe.step()
            if i % args.every == 0 or i == args.iterations:
                report(i, time.perf_counter() - began, losses)
    return 0


if __name__ == "__main__":
    sys.exit(main())
