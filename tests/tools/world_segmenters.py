"""Every segmenter on the world's heads as the avatar's mask views show them: fresh world draws
(indices the world's models never saw) over each mask background, through the world's VAE,
segmented with the paper's rule at the head's centre pixel; IoU with the world's own
head-plus-hat coverage, and how many views gave no mask. The raw renders (no VAE) as a
reference. Prints a markdown table (docs/toy_world.md, "The world's own segmenter").

    python tests/tools/world_segmenters.py [--model DIR] [--images 48]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from optimizer.guidance import SegmenterConfig, build_segmenter  # noqa: E402
from optimizer.render.rasterize import project  # noqa: E402
from optimizer.toy_world.segmenter import MASK_BACKGROUNDS  # noqa: E402
from optimizer.toy_world.world import ToyWorld  # noqa: E402
from optimizer.train.presets import TOY_WORLD_MODEL  # noqa: E402


@torch.no_grad()
def round_trip(vae, images):
    z = vae.encode(images * 2 - 1).latent_dist.mean
    return ((vae.decode(z).sample + 1) / 2).clamp(0, 1)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", default=str(TOY_WORLD_MODEL))
    parser.add_argument("--images", type=int, default=48)
    args = parser.parse_args()
    from diffusers import AutoencoderKL

    vae = AutoencoderKL.from_pretrained(Path(args.model) / "vae").eval()
    world = ToyWorld()
    samples = [world.sample(5, 3_000_000 + i) for i in range(args.images)]
    segmenters = {"background": build_segmenter(SegmenterConfig(kind="background"))}
    segmenters["unet"] = build_segmenter(
        SegmenterConfig(kind="unet", model=str(Path(args.model) / "segmenter"))
    )
    try:
        segmenters["selfie"] = build_segmenter(SegmenterConfig(kind="selfie"))
    except Exception as exc:  # the detector is not installed: measured without it
        print(f"selfie: {exc}")
    print("| Segmenter | Background | Images | IoU (decoded) | No mask (decoded) | IoU (renders) |")
    print("|---|---|---|---|---|---|")
    for rgb in MASK_BACKGROUNDS:
        S = world.config.image_size
        bg = torch.tensor(rgb)[None, :, None, None].expand(len(samples), 3, S, S).contiguous()
        out = world.render(samples, backgrounds=bg)
        truth = out["alpha"][:, 0] > 0.5
        cam = world.renderer.camera([s.azimuth for s in samples], [s.elevation for s in samples])
        vertices, _ = world.geometry(samples)
        centre_world = world.head.v_template.mean(0)[None, None].expand(len(samples), 1, 3)
        centre, _ = project(centre_world.float(), cam, S, S)
        centre = centre[:, 0].round().long()
        decoded, decoded_bg = round_trip(vae, out["image"]), round_trip(vae, bg)
        for name, segmenter in segmenters.items():
            row = []
            for images, backgrounds in ((decoded, decoded_bg), (out["image"], bg)):
                masks, found = segmenter(images, centre, torch.zeros(len(samples), 4), backgrounds)
                iou = [
                    float((m & t).sum() / (m | t).sum()) for m, t in zip(masks, truth) if t.any()
                ]
                row.append((np.mean(iou), int((~found).sum())))
            print(
                f"| {name} | {tuple(round(c, 2) for c in rgb)} | {len(samples)} | "
                f"{row[0][0]:.2f} | {row[0][1]} | {row[1][0]:.2f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
