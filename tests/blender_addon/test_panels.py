"""The panels and menu entries (``blender_addon.panels``), drawn into a layout that records the calls
(headless Blender has no UI to draw into)."""

import types

import pytest

from tests.blender_addon.helpers import import_avatar


class _Layout:
    """Stands in for ``bpy.types.UILayout``: every call recorded, rows and boxes are layouts too."""

    def __init__(self, calls):
        self.calls, self.enabled = calls, True

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            if name == "operator":  # UILayout.operator gives the operator's properties to set
                return types.SimpleNamespace()
            return _Layout(self.calls) if name in ("row", "box", "column") else None

        return call


def _draw(draw, context):
    calls = []
    draw(types.SimpleNamespace(layout=_Layout(calls)), context)
    return calls


def _operators(calls):
    return [args[0] for name, args, _ in calls if name == "operator"]


def test_avatar_panel_shows_the_operators_sliders_and_joints(blender, smoke_bundle):
    """The Avatar panel and its subpanels (issue 27, UI by Blender's conventions): titles without
    the tab's name, Expressions with every component, Pose with the joints, Edit with Prompt."""
    from blender_addon import panels

    assert _operators(_draw(panels.DIFFHEAD_PT_avatar.draw, blender.context)) == [
        "diffhead.import_avatar"
    ]
    assert not panels.DIFFHEAD_PT_avatar_expressions.poll(blender.context)  # nothing selected
    import_avatar(blender, smoke_bundle)
    assert all(
        p.poll(blender.context)
        for p in (
            panels.DIFFHEAD_PT_avatar_expressions,
            panels.DIFFHEAD_PT_avatar_pose,
            panels.DIFFHEAD_PT_avatar_edit,
        )
    )
    assert [
        p.bl_label
        for p in (
            panels.DIFFHEAD_PT_avatar,
            panels.DIFFHEAD_PT_avatar_expressions,
            panels.DIFFHEAD_PT_avatar_pose,
            panels.DIFFHEAD_PT_avatar_edit,
            panels.DIFFHEAD_PT_generate,
            panels.DIFFHEAD_PT_generate_advanced,
        )
    ] == ["Avatar", "Expressions", "Pose and Gaze", "Edit with Prompt", "Generate", "Advanced"]
    calls = _draw(panels.DIFFHEAD_PT_avatar.draw, blender.context)
    assert _operators(calls) == [
        "diffhead.import_avatar",
        "diffhead.reset_pose",
        "diffhead.random_pose",
        "diffhead.import_sequence",
        "diffhead.animate_from_video",
        "diffhead.export_avatar",
        "diffhead.export_sequence",
    ]
    assert ("label", (), {"text": "Prompt: a zombie"}) in calls
    calls = _draw(panels.DIFFHEAD_PT_avatar_expressions.draw, blender.context)
    sliders = [
        (args[1], kwargs["text"])
        for name, args, kwargs in calls
        if name == "prop" and "index" in kwargs
    ]
    assert sliders[:2] == [
        ('["diffhead_expression"]', "jaw_open"),
        ('["diffhead_expression"]', "smile"),
    ]  # on the expressions bone, named as the stand-in head names its components
    E = len(blender.context.object.pose.bones["expressions"]["diffhead_expression"])
    assert len(sliders) == E > 10  # every component, not only the first 10
    calls = _draw(panels.DIFFHEAD_PT_avatar_pose.draw, blender.context)
    assert _operators(calls) == ["diffhead.add_eye_target", "diffhead.pose_correctives"]
    assert [
        kwargs["text"]
        for name, args, kwargs in calls
        if name == "prop" and args[1] == "diffhead_rotation"
    ] == ["jaw", "neck", "left_eye", "right_eye"]
    # beside each, the bone's own channels, which I over the field keys (issue 27 #2)
    channels = [
        (args[0].name, args[1])
        for name, args, kwargs in calls
        if name == "prop" and args[1].startswith("rotation_")
    ]
    assert channels == [
        (j, "rotation_quaternion") for j in ("jaw", "neck", "left_eye", "right_eye")
    ]
    arm = blender.context.object
    assert arm.pose.bones["jaw"].bl_rna.properties["rotation_quaternion"].is_animatable
    arm.pose.bones["jaw"].rotation_mode = "XYZ"
    calls = _draw(panels.DIFFHEAD_PT_avatar_pose.draw, blender.context)
    assert ("jaw", "rotation_euler") in [
        (args[0].name, args[1]) for name, args, kwargs in calls if name == "prop"
    ]
    arm.pose.bones["jaw"].keyframe_insert("rotation_euler", frame=1)  # what keying the field does
    assert arm.animation_data.action is not None
    assert _operators(_draw(panels.DIFFHEAD_PT_avatar_edit.draw, blender.context)) == [
        "diffhead.edit_avatar"
    ]


def test_operator_labels_stand_alone(blender):
    """In F3 search and Undo History an operator's label is all there is (issue 27, UI)."""
    labels = {
        name: getattr(blender.types, cls).bl_label
        for name, cls in (
            ("generate", "DIFFHEAD_OT_generate"),
            ("cancel", "DIFFHEAD_OT_cancel"),
            ("reset", "DIFFHEAD_OT_reset_pose"),
            ("random", "DIFFHEAD_OT_random_pose"),
        )
    }
    assert labels == {
        "generate": "Generate Avatar",
        "cancel": "Cancel Generation",
        "reset": "Reset Pose",
        "random": "Random Pose",
    }


def test_joint_controls_are_flame_axis_angles_shown_in_degrees(blender, smoke_bundle):
    import math

    import numpy as np

    from blender_addon.rig import drivers_math

    _, arm, _ = import_avatar(blender, smoke_bundle)
    rna = blender.types.PoseBone.bl_rna.properties["diffhead_rotation"]
    assert (
        rna.unit == "ROTATION" and not rna.is_animatable
    )  # the UI shows degrees; the quaternion is keyed
    jaw = arm.pose.bones["jaw"]
    jaw.diffhead_rotation = (math.radians(20), 0.0, math.radians(-5))
    assert np.allclose(
        tuple(jaw.rotation_quaternion),
        drivers_math.axis_angle_to_quaternion((math.radians(20), 0.0, math.radians(-5))),
        atol=1e-6,
    )
    jaw.rotation_quaternion = drivers_math.axis_angle_to_quaternion((0.1, 0.2, -0.3))
    assert np.allclose(tuple(jaw.diffhead_rotation), (0.1, 0.2, -0.3), atol=1e-6)


def test_generate_panel_preferences_and_menus(blender):
    from blender_addon import generation, panels, properties

    calls = _draw(panels.DIFFHEAD_PT_generate.draw, blender.context)
    assert [args[1] for name, args, _ in calls if name == "prop"] == [
        "prompt",
        "preset",
        "seed",
        "iterations",
    ]
    advanced = _draw(panels.DIFFHEAD_PT_generate_advanced.draw, blender.context)
    assert [args[1] for name, args, _ in advanced if name == "prop"] == [
        "model",
        "sam",
        "flame",
        "output",
        "device",
    ]
    assert panels.DIFFHEAD_PT_generate_advanced.bl_options == {"DEFAULT_CLOSED"}
    assert _operators(calls) == ["diffhead.generate"]
    generation.State.status, generation.State.error = "failed", "first\nsecond"
    try:
        calls = _draw(panels.DIFFHEAD_PT_generate.draw, blender.context)
    finally:
        generation.State.status = generation.State.error = ""
    assert ("label", (), {"text": "failed"}) in calls and (
        "label",
        (),
        {"text": "second", "icon": "ERROR"},
    ) in calls
    assert _operators(_draw(properties.DiffheadPreferences.draw, blender.context)) == [
        "diffhead.check_python"
    ]
    assert _operators(_draw(panels.menu_import, blender.context)) == ["diffhead.import_avatar"]
    assert _operators(_draw(panels.menu_export, blender.context)) == [
        "diffhead.export_avatar",
        "diffhead.export_sequence",
    ]


def test_operators_poll_for_what_they_need(blender, smoke_bundle):
    from blender_addon import generation
    from tests.blender_addon.helpers import import_avatar

    bpy = blender
    needs_rig = ("reset_pose", "random_pose", "import_sequence", "export_avatar")
    assert not any(getattr(bpy.ops.diffhead, name).poll() for name in needs_rig)
    assert bpy.ops.diffhead.import_avatar.poll() and bpy.ops.diffhead.generate.poll()
    assert not bpy.ops.diffhead.cancel.poll()  # no job
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    for obj in (arm, mesh):
        with bpy.context.temp_override(object=obj, active_object=obj):
            assert all(getattr(bpy.ops.diffhead, name).poll() for name in needs_rig)
    assert generation.State.job is None


def test_the_scene_device_defers_to_the_preferences_with_a_real_item(blender, monkeypatch):
    """The scene's "Preferences" device is an item with an identifier (an empty one is a heading:
    warnings on every read and an error when set back); build_request resolves it, and starts the
    optimiser offline when Blender's online access is off."""
    from types import SimpleNamespace

    from blender_addon import generation

    s = blender.context.scene.diffhead
    assert s.device == "PREFERENCES"
    s.device = "cpu"
    s.device = "PREFERENCES"
    prefs = SimpleNamespace(
        python="/usr/bin/python3", output="/tmp/x/", model="", sam="", flame="", device="cuda"
    )
    monkeypatch.setattr(generation, "preferences", lambda context: prefs)
    for online in (True, False):
        monkeypatch.setattr(generation, "online_access", lambda online=online: online)
        request = generation.build_request(blender.context)
        assert request.device == "cuda" and request.offline is (not online)
    s.device = "cpu"
    assert generation.build_request(blender.context).device == "cpu"


def test_an_offline_request_starts_the_optimiser_offline(tmp_path):
    import sys

    from blender_addon.jobs import GenerateRequest, OptimiserJob

    script = tmp_path / "env.py"
    script.write_text(
        "import json, os\nprint(json.dumps({'event': 'done', 'bundle': os.environ.get('HF_HUB_OFFLINE', '-')}))\n"
    )
    seen = []
    for offline in (False, True):
        job = OptimiserJob(
            GenerateRequest(prompt="a zombie", out=str(tmp_path), offline=offline),
            command=[sys.executable, str(script)],
        )
        job.start()
        job.wait()
        seen.append(job.bundle)
    assert seen[1] == "1" and seen[0] in ("-", __import__("os").environ.get("HF_HUB_OFFLINE", "-"))


def test_a_disabled_operator_says_why(blender, smoke_bundle):
    """Issue 27 #8: each poll that fails sets its reason (``poll_message_set``: the tooltip of a
    greyed-out button, and the message of F3 search and of a script's ``RuntimeError``)."""
    from blender_addon.operators import SELECT_AN_AVATAR

    bpy = blender
    for name in (
        "reset_pose",
        "random_pose",
        "import_sequence",
        "export_avatar",
        "export_sequence",
        "edit_avatar",
    ):
        with pytest.raises(RuntimeError, match=SELECT_AN_AVATAR.split(" (")[0]):
            getattr(bpy.ops.diffhead, name)()
    with pytest.raises(RuntimeError, match="No generation is running"):
        bpy.ops.diffhead.cancel()
