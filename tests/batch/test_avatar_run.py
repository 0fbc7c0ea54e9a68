"""One avatar of a batch (``optimizer/batch/avatar_run.py``): what it records from its optimiser's events."""

from __future__ import annotations

import json
import os
import socket
import sys


def test_the_device_recorded_is_the_one_the_run_used(tmp_path):
    """Issue 28 #9: the manifest said ``host: auto`` (the --device asked for); the optimiser's
    progress and done events say which device it runs on (``device``), and that is recorded.
    The child here is an interpreter that answers as ``python -m optimizer generate --progress
    json`` does (the protocol's events), on a GPU this machine does not have."""
    from optimizer.batch.avatar_run import AvatarJob, run_avatar

    bundle = tmp_path / "wizard"
    child = tmp_path / "python"
    child.write_text(
        f"#!{sys.executable}\n"
        + "\n".join(
            [
                "import json",
                "print(json.dumps({'event': 'progress', 'iteration': 1, 'total': 2, 'phase': 'texture', 'losses': {}, "
                "'it_per_s': 1.0, 'eta_s': 1.0, 'preview': None, 'device': 'cuda:1'}), flush=True)",
                f"print(json.dumps({{'event': 'done', 'iteration': 2, 'total': 2, 'bundle': {json.dumps(str(bundle))}, "
                f"'device': 'cuda:1'}}), flush=True)",
            ]
        )
        + "\n"
    )
    os.chmod(child, 0o755)
    result = run_avatar(
        AvatarJob("a wizard", 0, str(bundle), ("--device", "auto"), python=str(child))
    )
    assert result.status == "done" and result.device == f"{socket.gethostname()}: cuda:1", result
