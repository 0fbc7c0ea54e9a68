"""Expression presets on an imported avatar (blender_addon/rig/presets.py): fitted at import
through the bundle's landmark embedding, applied by the panel's operator, and kept as pose
assets whose one key plays the same face. On the real FLAME topology with the FLAME site's
105-point embedding; every face is checked against the bundle's own articulation."""

import numpy as np
import pytest

from diffhead_formats.bundle import load_avatar
from diffhead_formats.expression_presets import PRESETS, fit_presets
from tests.blender_addon.engine_reference import write_head_arrays_bundle
from tests.blender_addon.helpers import import_avatar, mesh_now


def test_presets_are_fitted_at_import_and_play_as_the_bundle_articulates(
    blender, flame_partial_arrays, flame_partial_embedding, tmp_path
):
    bpy = blender
    from blender_addon.names import PRESETS_PROPERTY
    from blender_addon.rig.animation import get_expression, joint_bones
    from blender_addon.rig.presets import preset_action_name, rig_presets

    folder = write_head_arrays_bundle(
        flame_partial_arrays, tmp_path / "real", landmarks=flame_partial_embedding
    )
    result, arm, mesh = import_avatar(bpy, folder)
    assert result == {"FINISHED"}
    avatar = load_avatar(folder)
    expected = {f.preset.name: f for f in fit_presets(avatar.rig, avatar.meta["landmarks"])}
    stored = rig_presets(arm)
    assert list(stored) == [p.name for p in PRESETS]
    # the import leaves the rig as it was: rest pose, no action of its own
    assert not any(get_expression(arm)) and (
        arm.animation_data is None or arm.animation_data.action is None
    )
    rest = mesh_now(bpy, mesh)
    assert np.abs(rest - avatar.vertices()).max() < 1e-6
    worst = {}
    for name, fit in expected.items():
        assert np.allclose(stored[name]["expression"], fit.expression, atol=1e-5)
        assert bpy.ops.diffhead.apply_preset(preset=name) == {"FINISHED"}
        played = mesh_now(bpy, mesh)
        worst[name] = np.abs(played - avatar.vertices(fit.expression, fit.pose)).max()
        # its pose asset: one key at frame 1 of the same face
        action = bpy.data.actions[preset_action_name(arm.name, stored[name]["label"])]
        assert action.asset_data is not None and action.use_fake_user
        assert action[PRESETS_PROPERTY] == name
        # as Blender's pose library applies it (Pose.apply_pose_from_action: every bone when
        # none is selected), from the rest pose
        bpy.ops.diffhead.reset_pose()
        for pb in arm.pose.bones:  # 5.0 keeps the selection on the pose bone, 4.5 on the bone
            (pb if hasattr(pb, "select") else pb.bone).select = False
        arm.pose.apply_pose_from_action(action, evaluation_time=1.0)
        worst[name] = max(
            worst[name],
            np.abs(mesh_now(bpy, mesh) - avatar.vertices(fit.expression, fit.pose)).max(),
        )
    print({k: f"{v:.1e}" for k, v in worst.items()})
    assert max(worst.values()) < 1e-6
    bpy.ops.diffhead.reset_pose()
    data = arm.animation_data_create()
    fit = expected["viseme_aa"]
    data.action = bpy.data.actions[preset_action_name(arm.name, "AA")]
    if hasattr(data, "action_slot") and data.action_slot is None:  # 4.4+: the action's one slot
        data.action_slot = data.action.slots[0]
    bpy.context.scene.frame_set(1)
    assert np.abs(mesh_now(bpy, mesh) - avatar.vertices(fit.expression, fit.pose)).max() < 1e-6
    jaw = joint_bones(arm)[2].matrix_basis.to_quaternion().angle
    assert fit.jaw[0] > 0.1 and abs(jaw - np.linalg.norm(fit.jaw)) < 1e-5  # AA opens the jaw


def test_apply_with_key_keys_the_current_frame(
    blender, flame_partial_arrays, flame_partial_embedding, tmp_path
):
    bpy = blender
    from blender_addon.rig.animation import fcurves_of

    folder = write_head_arrays_bundle(
        flame_partial_arrays, tmp_path / "real", landmarks=flame_partial_embedding
    )
    _, arm, mesh = import_avatar(bpy, folder)
    bpy.context.scene.frame_set(7)
    assert bpy.ops.diffhead.apply_preset(preset="smile", key=True) == {"FINISHED"}
    fcurves = fcurves_of(arm)
    keyed = [fc for fc in fcurves if "diffhead_expression" in fc.data_path]
    assert keyed and all(fc.keyframe_points[0].co[0] == 7 for fc in keyed)
    assert any(fc.data_path.endswith(("rotation_quaternion", "rotation_euler")) for fc in fcurves)
    with pytest.raises(RuntimeError, match="has no preset 'no such preset'"):
        bpy.ops.diffhead.apply_preset(preset="no such preset")


def test_a_bundle_without_an_embedding_gets_no_presets_and_the_panel_says_why(
    blender, smoke_bundle
):
    bpy = blender
    from blender_addon.rig.presets import NO_EMBEDDING, rig_presets

    _, arm, _ = import_avatar(bpy, smoke_bundle)
    assert rig_presets(arm) == {}
    assert not [a for a in bpy.data.actions if a.asset_data is not None]
    assert "landmarks embed --bundle" in NO_EMBEDDING
