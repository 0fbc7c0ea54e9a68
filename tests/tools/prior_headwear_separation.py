"""How far apart the world's prior holds "a hat" and "a tall hat": the text tower's hidden
states for the two captions (and for a hat against none), as a share of the norm, and the
UNet's noise predictions for the same noisy latents under each caption at several timesteps.
Prints the figures docs/toy_world.md quotes ("A prior that draws the tall hat").

    python tests/tools/prior_headwear_separation.py [MODEL_DIR]
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from optimizer.train.presets import TOY_WORLD_MODEL  # noqa: E402

CAPTIONS = (
    "a textureless render of a head wearing a hat",
    "a textureless render of a head wearing a tall hat",
    "a textureless render of a head",
    "a red person wearing a hat",
    "a red person wearing a tall hat",
    "a red person",
)


@torch.no_grad()
def main() -> int:
    from diffusers import StableDiffusionPipeline

    torch.set_num_threads(1)
    model = sys.argv[1] if len(sys.argv) > 1 else str(TOY_WORLD_MODEL)
    pipe = StableDiffusionPipeline.from_pretrained(model, safety_checker=None)
    tok = pipe.tokenizer
    ids = tok(
        list(CAPTIONS), padding="max_length", max_length=tok.model_max_length, return_tensors="pt"
    ).input_ids
    hidden = pipe.text_encoder(ids)[0]

    def apart(a: int, b: int, values) -> float:
        return float((values[a] - values[b]).norm() / values[b].norm())

    print(f"text tower, hidden states apart (share of the norm) in {model}:")
    print(
        f"  textureless: tall hat vs hat {apart(0, 1, hidden):.2f}, hat vs none {apart(0, 2, hidden):.2f}"
    )
    print(
        f"  red:         tall hat vs hat {apart(3, 4, hidden):.2f}, hat vs none {apart(3, 5, hidden):.2f}"
    )
    latents = torch.randn(4, 4, 16, 16, generator=torch.Generator().manual_seed(0))
    print("UNet noise predictions apart, same latents (textureless | red):")
    for t in (999, 800, 600, 400, 200):
        steps = torch.full((4,), t)
        eps = [
            pipe.unet(latents, steps, hidden[i : i + 1].expand(4, -1, -1)).sample for i in range(6)
        ]
        print(
            f"  t={t}: tall hat vs hat {apart(0, 1, eps):.4f}, hat vs none {apart(0, 2, eps):.4f} | "
            f"tall hat vs hat {apart(3, 4, eps):.4f}, hat vs none {apart(3, 5, eps):.4f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
