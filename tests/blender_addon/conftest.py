import os
import sys

import pytest


@pytest.fixture
def blender():
    """bpy with an empty scene and the add-on registered (as the VRM add-on's tests do)."""
    bpy = pytest.importorskip("bpy")
    import blender_addon

    bpy.ops.wm.read_homefile(use_empty=True)
    blender_addon.register()
    yield bpy
    blender_addon.unregister()


# bpy 4.5 hangs at interpreter exit after a glTF export in a process that has run threaded torch
# code (here: the optimiser making the smoke bundle in the test process; Blender itself never
# loads torch). Reproduced without the add-on: `import torch; torch.randn(2000, 2000) @ ...;
# import bpy; bpy.ops.export_scene.gltf(...)` never exits on 4.5.18, exits on 5.0.1. So once
# pytest is done and has reported, such a process ends with os._exit and pytest's exit status.
_EXIT_STATUS = []


@pytest.hookimpl(trylast=True)
def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS.append(int(exitstatus))


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    bpy = sys.modules.get("bpy")
    if bpy is not None and "torch" in sys.modules and bpy.app.version < (5, 0, 0) and _EXIT_STATUS:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS[-1])
