"""Generating from the UI (``blender_addon.generation`` and its operators): the panel's Start
imports the result, and its Cancel shows saving until the checkpoint."""

import sys
import subprocess
import time

import pytest

from tests.blender_addon.helpers import ENV, stand_in

GENERATE_FROM_UI = """
import sys
import bpy
import addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("blender_addon", default_set=True)
prefs = bpy.context.preferences.addons["blender_addon"].preferences
prefs.python = sys.executable
s = bpy.context.scene.diffhead
s.prompt, s.preset, s.device = "a zombie", "smoke", "cpu"
s.model, s.sam, s.output = sys.argv[1], sys.argv[2], sys.argv[3]
assert bpy.ops.diffhead.check_python() == {"FINISHED"}
assert bpy.ops.diffhead.generate() == {"FINISHED"}
print("objects", sorted(o.type for o in bpy.data.objects))
"""


def test_generate_from_the_panel_imports_the_result(tmp_path, offline_models):
    pytest.importorskip("bpy")
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run([sys.executable, "-c", GENERATE_FROM_UI, str(offline_models["sd"]),
                             str(offline_models["sam"]), str(tmp_path / "out")], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "objects ['ARMATURE', 'MESH']" in result.stdout
    from blender_addon.diffhead_formats.constants import avatar_folder_name

    assert (tmp_path / "out" / avatar_folder_name("a zombie", 0) / "avatar.json").is_file()


def test_the_panels_cancel_shows_saving_until_the_checkpoint_then_cancelled(blender, tmp_path):
    from blender_addon import generation

    job = stand_in(tmp_path, "0.2,2")
    generation.State.job = job
    try:
        assert blender.ops.diffhead.cancel() == {"FINISHED"}
        assert blender.ops.diffhead.cancel() == {"CANCELLED"}  # SIGTERM once
        seen = set()
        while generation.poll_timer() is not None:
            seen.add(generation.State.status.split(" (")[0])
            time.sleep(0.1)
        assert seen == {"saving checkpoint..."}, seen
        assert generation.State.status.startswith("cancelled (the checkpoint is kept") and not generation.State.error
        assert job.returncode == 130 and (tmp_path / "checkpoint").is_file()
    finally:
        if job.running:
            job._kill()
        generation.State.job = None
