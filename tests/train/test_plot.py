"""The loss plot (``optimizer/train/plot.py``): curves inside the frame, the legend beside it, a y axis."""

import numpy as np

from optimizer.train.plot import _COLOURS, BOTTOM, LEFT, LEGEND_WIDTH, TOP, loss_plot


def test_the_legend_sits_beside_the_curves_and_the_axis_is_labelled():
    """Issue 28 #10: the legend covered the curves and there was no y axis. Each loss's colour is
    drawn inside the plot (its curve) and in the legend column to its right; the left margin holds
    the axis labels (dark pixels)."""
    history = [
        {"iteration": i, "sds": 1.0 + np.exp(-i / 10), "seg": 10 * np.exp(-i / 30)}
        for i in range(60)
    ]
    image = loss_plot(history).astype(int)
    H, W = image.shape[:2]
    right = W - LEGEND_WIDTH
    for colour in _COLOURS[:2]:
        hits = np.abs(image - np.array(colour)).sum(-1) < 30
        assert hits[TOP : H - BOTTOM, LEFT:right].sum() > 50  # its curve
        assert hits[:, right + 2 :].sum() > 10  # its legend entry, beside the plot
    assert (image[:, : LEFT - 6] < 100).all(-1).sum() > 20  # the axis labels
