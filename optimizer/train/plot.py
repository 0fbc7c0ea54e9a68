"""A loss plot as a PNG image, drawn with Pillow (no plotting library)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["loss_plot"]

_COLOURS = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
]


#: the plot's margins in pixels: the y axis's labels on the left, the legend in a column on the right
#: (so that the legend does not sit over the curves, and there is a y axis)
LEFT, LEGEND_WIDTH, TOP, BOTTOM = 64, 190, 10, 30


def loss_plot(
    history: list[dict[str, float]],
    keys=("sds", "seg", "offset", "laplacian", "prior"),
    size=(800, 360),
) -> np.ndarray:
    """``(H, W, 3)`` uint8: each loss on a log scale over the iterations, each normalised to its
    own range (the y axis runs from each loss's minimum to its maximum; the legend gives both,
    and the last value, beside the plot)."""
    from PIL import Image, ImageDraw

    W, H = size
    image = Image.new("RGB", size, (255, 255, 255))
    draw = ImageDraw.Draw(image)
    left, right, top, bottom = LEFT, W - LEGEND_WIDTH, TOP, H - BOTTOM
    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    for fraction, label in (
        (0.0, "min"),
        (0.5, "geo. mean"),
        (1.0, "max"),
    ):  # the axis: log-scaled, per loss
        y = bottom - (bottom - top) * fraction
        draw.line([(left - 4, y), (left, y)], fill=(0, 0, 0))
        draw.text((4, y - 6), label, fill=(0, 0, 0))
    iters = [h.get("iteration", i) for i, h in enumerate(history)]
    span = max(max(iters, default=1) - min(iters, default=0), 1)
    legend_y = top + 4
    for key, colour in zip(keys, _COLOURS):
        points = [
            (it, h[key])
            for it, h in zip(iters, history)
            if key in h and math.isfinite(h[key]) and h[key] > 0
        ]
        if len(points) < 2:
            continue
        logs = [math.log10(v) for _, v in points]
        lo, hi = min(logs), max(logs)
        scale = (hi - lo) or 1.0
        xy = [
            (
                left + (right - left) * (it - min(iters)) / span,
                bottom - (bottom - top) * (lv - lo) / scale,
            )
            for (it, _), lv in zip(points, logs)
        ]
        draw.line(xy, fill=colour, width=2)
        draw.text((right + 10, legend_y), f"{key}: {points[-1][1]:.3g}", fill=colour)
        draw.text((right + 18, legend_y + 12), f"{10**lo:.2g} .. {10**hi:.2g}", fill=colour)
        legend_y += 30
    draw.text(
        (left, bottom + 8),
        f"iterations {min(iters, default=0)}..{max(iters, default=0)} "
        "(each loss log-scaled from its min to its max)",
        fill=(0, 0, 0),
    )
    return np.asarray(image)
