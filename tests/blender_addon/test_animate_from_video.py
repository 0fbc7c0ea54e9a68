"""Animate from Video (the avatar panel): the tracker as a child process on the avatar's own
bundle, its progress, Cancel, and the sequence keyed on the avatar as an NLA strip."""

import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.blender_addon.helpers import ENV

ANIMATE_FROM_VIDEO = """
import sys
import bpy
import addon_utils
import numpy as np
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("blender_addon", default_set=True)
prefs = bpy.context.preferences.addons["blender_addon"].preferences
prefs.python = sys.executable
assert bpy.ops.diffhead.import_avatar(directory=sys.argv[1]) == {"FINISHED"}
arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
bpy.context.view_layer.objects.active = arm
bpy.context.scene.frame_set(5)
assert bpy.ops.diffhead.animate_from_video(filepath=sys.argv[2]) == {"FINISHED"}
from blender_addon.generation import State
from blender_addon.rig.animation import joint_bones, joint_rotation
tracks = arm.animation_data.nla_tracks
strip = tracks[0].strips[0]
print("status", State.status)
print("strip", len(tracks), strip.frame_start, arm.animation_data.action is None)
bpy.context.scene.frame_set(5)
print("neck", *joint_rotation(joint_bones(arm)[1]))
"""


def test_animate_from_video_keys_the_tracked_face_on_the_avatar(
    tmp_path, face_mesh, astronaut, flame_partial_arrays, flame_partial_embedding
):
    """The astronaut photograph (a one-frame video) tracked with the avatar's own bundle (the
    real FLAME topology with the FLAME site's embedding): the sequence lands beside the image,
    and the avatar gets it as an NLA strip at the current frame, its active action untouched;
    at that frame the neck is the tracked one."""
    pytest.importorskip("bpy")
    from tests.blender_addon.engine_reference import write_head_arrays_bundle

    bundle = write_head_arrays_bundle(
        flame_partial_arrays, tmp_path / "avatar", landmarks=flame_partial_embedding
    )
    photo = tmp_path / "astronaut.png"
    shutil.copy(astronaut, photo)
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run(
        [sys.executable, "-c", ANIMATE_FROM_VIDEO, str(bundle), str(photo)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    lines = {line.split()[0]: line.split()[1:] for line in result.stdout.splitlines() if line}
    assert "keyframed 1 samples" in " ".join(lines["status"]), lines["status"]
    assert lines["strip"] == ["1", "5.0", "True"]
    sequence = np.load(tmp_path / "astronaut.track.npz")
    tracked_neck = sequence["pose"].reshape(-1, 5, 3)[0, 1]
    assert np.allclose([float(x) for x in lines["neck"]], tracked_neck, atol=1e-4)


def test_cancelling_a_track_writes_nothing(tmp_path):
    """Cancel during the detection of a long folder of frames: the tracker ends as a cancel
    and no sequence (nor a partial file) is left."""
    from PIL import Image

    from blender_addon.diffhead_formats.protocol import CANCELLED_RETURNCODES
    from blender_addon.jobs import OptimiserJob, TrackRequest
    from optimizer.head.standin import standin_head_arrays
    from tests.blender_addon.engine_reference import write_head_arrays_bundle

    bundle = write_head_arrays_bundle(standin_head_arrays(0), tmp_path / "avatar")
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(400):
        Image.new("RGB", (64, 64), (k % 255, 90, 90)).save(frames / f"{k:04d}.png")
    out = tmp_path / "clip.npz"
    job = OptimiserJob(
        TrackRequest(str(frames), str(bundle), str(out), rig="rig", python=sys.executable)
    )
    job.start()
    deadline = time.monotonic() + 120
    while not job.latest and time.monotonic() < deadline and job.running:
        job.poll()
        time.sleep(0.05)
    assert job.latest.get("phase") in ("detect", "fit"), (job.latest, job.error)
    job.cancel()
    assert job.returncode in CANCELLED_RETURNCODES, job.error
    assert not out.exists() and not list(tmp_path.glob(".clip*"))
    assert Path(bundle, "avatar.json").is_file()
