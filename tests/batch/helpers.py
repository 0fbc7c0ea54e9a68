"""The batch tests' common arguments: the smoke preset on the CPU with the tiny offline models.
Each optimiser runs single-threaded (``OMP_NUM_THREADS=1``) so that a run is bit-for-bit
reproducible, which comparing engines, resumes and retries on another node needs."""

from __future__ import annotations

import numpy as np

from diffhead_formats.bundle import read_bundle

PROMPTS = ["a zombie", "a ghost", "a witch", "a vampire"]
ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def smoke_args(offline_models, standin_path) -> tuple[str, ...]:
    return (
        "--preset",
        "smoke",
        "--flame",
        str(standin_path),
        "--model",
        str(offline_models["sd"]),
        "--segmenter",
        "background",
        "--device",
        "cpu",
    )


def same_bundle(a, b) -> bool:
    x, y = read_bundle(a), read_bundle(b)
    return all(np.array_equal(x.rig[k], y.rig[k]) for k in x.rig) and np.array_equal(
        x.texture_latent, y.texture_latent
    )
