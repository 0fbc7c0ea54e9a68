"""A loss plot as a PNG image, drawn with Pillow (no plotting library)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["loss_plot"]

_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def loss_plot(history: list[dict[str, float]], keys=("sds", "seg", "offset", "laplacian", "prior"),
              size=(640, 360)) -> np.ndarray:
    """``(H, W, 3)`` uint8: each loss on a log scale, normalised to its own range, over iterations."""
    from PIL import Image, ImageDraw

    W, H = size
    image = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(image)
    left, right, top, bottom = 50, W - 10, 10, H - 30
    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    iters = [h.get("iteration", i) for i, h in enumerate(history)]
    span = max(max(iters, default=1) - min(iters, default=0), 1)
    legend_y = top + 4
    for key, colour in zip(keys, _COLOURS):
        points = [(it, h[key]) for it, h in zip(iters, history) if key in h and math.isfinite(h[key]) and h[key] > 0]
        if len(points) < 2:
            continue
        logs = [math.log10(v) for _, v in points]
        lo, hi = min(logs), max(logs)
        scale = (hi - lo) or 1.0
        xy = [(left + (right - left) * (it - min(iters)) / span, bottom - (bottom - top) * (lv - lo) / scale)
              for (it, _), lv in zip(points, logs)]
        draw.line(xy, fill=colour, width=2)
        draw.text((right - 170, legend_y), f"{key}: {points[-1][1]:.3g}", fill=colour)
        legend_y += 14
    draw.text((left, bottom + 8), f"iterations {min(iters, default=0)}..{max(iters, default=0)} "
              "(each loss log-scaled to its own range)", fill=(0, 0, 0))
    return np.asarray(image)
