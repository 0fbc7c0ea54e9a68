"""The geometry loss terms at the first dual iteration, at the paper's sizes (issue 26): not a CI test.

The real Trainer of the ``paper`` preset (512 px renders and masks, 61 reference views, the
paper's weights 1000 / 0.5 / 5000 / 5000) on the real FLAME topology (16,227 vertices), its
geometry as at the start of the first dual block (the texture-only warm-up does not move it:
the initial avatar). The masks SAM would give there cannot be had on this machine, so two
analytic stand-ins (``TargetMeshSegmenter``): the mesh's own hard outline (``L_seg``'s floor,
what the upsampled silhouette cannot match) and the test's 3 cm hat (a hat the texture painted).
For each: every term raw, weighted, and the norm of the weighted term's gradient with respect
to the geometry parameters (beta, theta, C), which is what Adam's step direction mixes.
``L_SDS`` does not enter the geometry (its gradient goes to the texture only) and its size needs
the real UNet: it is not measured here.

    PYTHONPATH=$PWD:$PWD/blender_addon python tests/tools/loss_terms.py [--silhouette-size 64|mask]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--silhouette-size", default="64", help="render.silhouette_size: pixels or 'mask'"
    )
    parser.add_argument(
        "--prior-form", default="norm", choices=("norm", "squared"), help="loss.prior_form"
    )
    parser.add_argument("--mask-views", type=int, default=61)
    args = parser.parse_args(argv)

    from optimizer.train.config import build_config
    from optimizer.train.loop import Trainer
    from optimizer.train.losses import laplacian_loss, offset_loss, prior_loss, segmentation_loss
    from tests.conftest import FLAME_PARTIAL, real_flame_arrays
    from tests.train.helpers import NoGuidance, TargetMeshSegmenter
    from tests.train.test_geometry_growth import crown_growth, write_flame_file

    if not FLAME_PARTIAL.is_file():
        print(
            f"loss_terms: error: {FLAME_PARTIAL}: the real FLAME extract is not there",
            file=sys.stderr,
        )
        return 2
    size = args.silhouette_size if args.silhouette_size == "mask" else int(args.silhouette_size)
    with np.load(FLAME_PARTIAL) as z, tempfile.TemporaryDirectory() as tmp:
        flame_file = write_flame_file(
            real_flame_arrays({k: z[k] for k in z.files}), Path(tmp) / "flame.npz"
        )
        config = build_config(
            "a person wearing a hat",
            "paper",
            overrides={
                "inputs.flame": str(flame_file),
                "run.device": "cpu",
                "segment.kind": "background",
                "schedule.scheduled": False,
                "schedule.shading_cue": False,
                "run.shading_encoder": "linear",
                "run.mask_views": args.mask_views,
                "render.silhouette_size": size,
                "loss.prior_form": args.prior_form,
            },
        )
        w = config.loss
        trainer = Trainer(config, Path(tmp) / "run", guidance=NoGuidance())
        av = trainer.recipe.avatar
        with torch.no_grad():
            start = av.vertices()[0].clone()
        h, directions = crown_growth(trainer, 0.03)
        V, R = len(start), config.render.render_size
        print(
            f"paper preset: {V} vertices, masks {R} x {R} = {R * R} pixels, silhouette "
            f"{config.render.silhouette_pixels} px, {len(trainer.recipe.mask_azimuths)} reference views, weights "
            f"seg {w.seg:g} / off {w.offset:g} / lap {w.laplacian:g} / prior {w.prior:g}, prior {w.prior_form}"
        )
        params = [p for p in av.geometry_parameters() if p.requires_grad]
        for name, target in (("own outline", start), ("3 cm hat", start + h[:, None] * directions)):
            trainer.recipe._segmenter = TargetMeshSegmenter(trainer, target)
            trainer.recipe.state.reference_masks = None  # segment again for this target
            view = len(trainer.recipe.mask_azimuths) // 2  # the frontal view
            trainer.recipe.geometry_optim.zero_grad(set_to_none=True)
            values = trainer.recipe.geometry_losses(
                view, 0
            )  # the Trainer's own computation (and its backward)
            trainer.recipe.geometry_optim.zero_grad(set_to_none=True)
            rest = av.vertices()
            silhouette = trainer.recipe.renderer.silhouette(
                rest, av.head.faces, trainer.recipe.masks.cameras[view]
            )
            terms = {
                "seg": (
                    w.seg,
                    segmentation_loss(
                        trainer.recipe.masks.on_device()[view : view + 1], silhouette
                    ),
                ),
                "offset": (w.offset, offset_loss(av.rest_offsets())),
                "laplacian": (
                    w.laplacian,
                    laplacian_loss(trainer.recipe.objective.laplacian, rest[0]),
                ),
                "prior": (
                    w.prior,
                    prior_loss(
                        trainer.recipe.objective.laplacian,
                        rest[0],
                        trainer.recipe.objective.base_laplacian,
                        av.prior_weights,
                        w.prior_form,
                    ),
                ),
            }
            print(f"masks = {name} (view at {trainer.recipe.mask_azimuths[view]:+.0f} deg):")
            weighted = {}
            for key, (weight, value) in terms.items():
                assert torch.isclose(value.detach(), values[key], rtol=1e-5), (
                    key,
                    float(value),
                    float(values[key]),
                )
                grads = torch.autograd.grad(
                    weight * value, params, retain_graph=True, allow_unused=True
                )
                norm = torch.sqrt(sum((g.double() ** 2).sum() for g in grads if g is not None))
                weighted[key] = float(weight * value.detach())
                print(
                    f"  {key:9s} raw {float(value.detach()):.4e}  weighted {weighted[key]:.4e}  |grad| {float(norm):.4e}"
                )
            total = sum(weighted.values())
            print(
                "  shares of the weighted total: "
                + ", ".join(f"{k} {v / total:.1%}" for k, v in weighted.items())
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
