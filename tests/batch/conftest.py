"""The batch tests' shared fixture: the reference bundles of two prompts from the local engine."""

from __future__ import annotations

import time

import pytest

from optimizer.batch.engines import BatchSettings, run_batch
from optimizer.batch.rows import BatchRow
from tests.batch.helpers import ONE_THREAD, PROMPTS, smoke_args


@pytest.fixture(scope="session")
def local_batch(tmp_path_factory, offline_models, standin_path):
    """The first two prompts through the local engine (the reference for the others)."""
    out = tmp_path_factory.mktemp("local") / "out"
    rows = [BatchRow(p, 0) for p in PROMPTS[:2]]
    start = time.perf_counter()
    events: list[dict] = []
    manifest = run_batch(
        rows,
        BatchSettings(str(out), smoke_args(offline_models, standin_path), env=ONE_THREAD),
        report=events.append,
    )
    print(f"local engine: {len(rows)} avatars in {time.perf_counter() - start:.1f} s")
    return out, manifest, events
