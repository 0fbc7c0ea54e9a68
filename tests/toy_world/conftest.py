"""The toy world's tests share one torch thread per module."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread, as the training command uses: on a shared 2-core CPU two threads wait
    on each other (a step 5 to 10 times slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
