"""Which mask background lets the background segmenter see the toy world's head.

For each uniform colour: the toy preset's mask views (5 of them here) at the start of a run,
rendered over it, decoded with the world's VAE and segmented by the background segmenter, as
``Trainer.refresh_masks`` does. Prints the render's coverage, the mask's, the decoded
difference outside the head (median, 90th percentile) and whether each view's mask passes the
plausibility guard (docs/toy_world.md, "The masks: every view fell back").

Run: ``python tests/tools/mask_backgrounds.py``
"""

import numpy as np
import torch

from optimizer.guidance.segment import plausible_masks
from optimizer.train.config import build_config
from optimizer.train.loop import Trainer
from optimizer.train.reference_views import decoded_views

COLOURS = [
    (0.5, 0.5, 0.5),
    (1.0, 1.0, 1.0),
    (0.0, 0.0, 0.0),
    (0.1, 0.1, 0.1),
    (0.2, 0.2, 0.2),
    (0.3, 0.3, 0.3),
    (0.9, 0.4, 0.7),
    (0.1, 0.8, 0.8),
]


def main(out="/tmp/diffhead-mask-backgrounds", views=5) -> None:
    torch.set_num_threads(1)
    config = build_config("a blue person wearing a hat", "toy", overrides={"run.device": "cpu"})
    trainer = Trainer(config, out)
    azimuths, size = list(np.linspace(-30, 30, views)), trainer.recipe.renderer.size
    for colour in COLOURS:
        background = torch.tensor(colour, dtype=torch.float32)[None, :, None, None]
        background = background.expand(views, 3, size, size).contiguous()
        with torch.no_grad():
            v = decoded_views(
                trainer.recipe.avatar,
                trainer.recipe.renderer,
                trainer.recipe.guidance.decode,
                trainer.recipe.to_latent,
                azimuths,
                background,
                4,
            )
        coverage = torch.nn.functional.interpolate(
            v.coverage, size=v.images.shape[-2:], mode="bilinear"
        )[:, 0]
        coverage = coverage > 0.5
        outside = (v.images - v.backgrounds).abs().amax(1)[~coverage]
        masks, _ = trainer.recipe.segmenter(v.images, v.centre, v.boxes, v.backgrounds)
        plausible = plausible_masks(masks, coverage, config.segment)
        print(
            f"{colour}: coverage {coverage.float().mean():.2f}, mask {masks.float().mean():.2f}, "
            f"difference outside the head median {outside.median():.3f} p90 "
            f"{outside.quantile(0.9):.3f}; plausible {int(plausible.sum())} of {views}"
        )


if __name__ == "__main__":
    main()
