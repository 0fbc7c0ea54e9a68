"""Wall time per named stage of the training loop, for ``diffhead bench``.

Off (the default) it costs nothing and never synchronises: the loop runs without waiting
for the GPU. On, it synchronises CUDA at each stage boundary, so each stage's time is its
own (the loop is then a little slower than unprofiled; the benchmark reports both).
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from typing import Iterator

import torch

__all__ = ["StageTimer"]


class StageTimer:
    def __init__(self, device: torch.device | str = "cpu", enabled: bool = False) -> None:
        self.device = torch.device(device)
        self.enabled = enabled
        self.seconds: dict[str, list[float]] = defaultdict(list)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        self._sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.seconds[name].append(time.perf_counter() - start)

    def reset(self) -> None:
        self.seconds.clear()
