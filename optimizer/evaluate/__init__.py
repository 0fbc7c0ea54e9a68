"""CLIP R-Precision evaluation of bundles (the paper's Table 1)."""
