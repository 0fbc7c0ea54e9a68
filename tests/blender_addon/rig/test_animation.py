"""Posing and animating an imported avatar (``blender_addon.rig.animation`` and its operators)."""

import numpy as np

from diffhead_formats.bundle import load_avatar
from tests.blender_addon.helpers import import_avatar


def test_sequence_becomes_keyframes_at_the_scene_frame_rate(blender, smoke_bundle, tmp_path):
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    rng = np.random.default_rng(3)
    T = 5
    expression = rng.normal(size=(T, E + 6))  # longer than the avatar's: reported and cut
    pose = rng.normal(size=(T, 15)) * 0.2
    np.savez(tmp_path / "seq.npz", expression=expression, pose=pose, fps=12.5)
    bpy.context.view_layer.objects.active = mesh
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = 25, 1.0
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.import_sequence(filepath=str(tmp_path / "seq.npz")) == {"FINISHED"}
    start = bpy.context.scene.frame_start
    bpy.context.scene.frame_set(start + 2 * 2)  # frame of the third sample (25 fps / 12.5 fps = 2)
    assert np.allclose(list(arm["diffhead_expression"]), expression[2, :E], atol=1e-5)
    from blender_addon.rig import drivers_math

    for j, name in enumerate(("root", "neck", "jaw", "left_eye", "right_eye")):
        assert np.allclose(tuple(arm.pose.bones[name].rotation_quaternion),
                           drivers_math.axis_angle_to_quaternion(pose[2, 3 * j:3 * j + 3]), atol=1e-5)
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.reset_pose() == {"FINISHED"}
        assert bpy.ops.diffhead.random_pose(seed=1) == {"FINISHED"}
    assert any(abs(x) > 0 for x in arm["diffhead_expression"])
