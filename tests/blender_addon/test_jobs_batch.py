import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from blender_addon.jobs import GenerateRequest, OptimiserJob, check_python

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}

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


def test_check_python():
    ok, message = check_python(sys.executable)
    assert ok and "torch" in message
    ok, message = check_python("/no/such/python")
    assert not ok and "no such interpreter" in message


def test_generate_from_the_panel_imports_the_result(tmp_path, offline_models):
    pytest.importorskip("bpy")
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run([sys.executable, "-c", GENERATE_FROM_UI, str(offline_models["sd"]),
                             str(offline_models["sam"]), str(tmp_path / "out")], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "objects ['ARMATURE', 'MESH']" in result.stdout
    assert (tmp_path / "out" / "a_zombie" / "avatar.json").is_file()


def test_cancel_ends_the_process_group_and_keeps_the_checkpoint(tmp_path, offline_models):
    out = tmp_path / "long"
    job = OptimiserJob(GenerateRequest(prompt="a zombie", out=str(out), preset="smoke", iterations=400,
                                       model=str(offline_models["sd"]), device="cpu",
                                       extra=["--segmenter", "background", "--set", "run.checkpoint_every=5"]))
    job.start()
    deadline = time.time() + 300
    while time.time() < deadline and job.latest.get("iteration", 0) < 6:
        job.poll()
        time.sleep(0.2)
    assert job.latest.get("iteration", 0) >= 6, job.error
    job.cancel()
    assert not job.running and job.returncode in (130, -15, 143)
    assert (tmp_path / "long.run" / "checkpoint.pt").is_file() and not out.exists()


def test_batch_import_writes_a_blend_and_a_render(tmp_path, smoke_bundle):
    pytest.importorskip("bpy")
    blend, png = tmp_path / "z.blend", tmp_path / "z.png"
    result = subprocess.run([sys.executable, "-m", "blender_addon.batch", "import", str(smoke_bundle), "--out",
                             str(blend), "--render", str(png)], env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert blend.stat().st_size > 100_000 and png.stat().st_size > 1000
    bad = subprocess.run([sys.executable, "-m", "blender_addon.batch", "import", str(tmp_path), "--out",
                          str(tmp_path / "x.blend")], env=ENV, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "avatar.json" in bad.stderr
