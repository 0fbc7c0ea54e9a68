"""The panels and menu entries (``blender_addon.panels``), drawn into a layout that records the calls
(headless Blender has no UI to draw into)."""

import types

from tests.blender_addon.helpers import import_avatar


class _Layout:
    """Stands in for ``bpy.types.UILayout``: every call recorded, rows and boxes are layouts too."""

    def __init__(self, calls):
        self.calls, self.enabled = calls, True

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            return _Layout(self.calls) if name in ("row", "box") else None

        return call


def _draw(draw, context):
    calls = []
    draw(types.SimpleNamespace(layout=_Layout(calls)), context)
    return calls


def _operators(calls):
    return [args[0] for name, args, _ in calls if name == "operator"]


def test_avatar_panel_shows_the_operators_sliders_and_joints(blender, smoke_bundle):
    from blender_addon import panels

    assert _operators(_draw(panels.DIFFHEAD_PT_avatar.draw, blender.context)) == ["diffhead.import_avatar"]
    import_avatar(blender, smoke_bundle)
    calls = _draw(panels.DIFFHEAD_PT_avatar.draw, blender.context)
    assert _operators(calls) == ["diffhead.import_avatar", "diffhead.reset_pose", "diffhead.random_pose",
                                 "diffhead.import_sequence", "diffhead.export_avatar"]
    assert ("label", (), {"text": "Prompt: a zombie"}) in calls
    sliders = [(args[1], kwargs["text"]) for name, args, kwargs in calls if name == "prop" and "index" in kwargs]
    assert sliders[:2] == [('["diffhead_expression"]', "Exp000"), ('["diffhead_expression"]', "Exp001")]
    assert len(sliders) == min(10, len(blender.context.object["diffhead_expression"]))
    assert [kwargs["text"] for name, args, kwargs in calls if name == "prop" and args[1] == "rotation_quaternion"] == \
        ["jaw", "neck", "left_eye", "right_eye"]


def test_generate_panel_preferences_and_menus(blender):
    from blender_addon import generation, panels, properties

    calls = _draw(panels.DIFFHEAD_PT_generate.draw, blender.context)
    assert [args[1] for name, args, _ in calls if name == "prop"] == \
        ["prompt", "preset", "seed", "iterations", "model", "sam", "flame", "output", "device"]
    assert _operators(calls) == ["diffhead.generate"]
    generation.State.status, generation.State.error = "failed", "first\nsecond"
    try:
        calls = _draw(panels.DIFFHEAD_PT_generate.draw, blender.context)
    finally:
        generation.State.status = generation.State.error = ""
    assert ("label", (), {"text": "failed"}) in calls and ("label", (), {"text": "second", "icon": "ERROR"}) in calls
    assert _operators(_draw(properties.DiffheadPreferences.draw, blender.context)) == ["diffhead.check_python"]
    assert _operators(_draw(panels.menu_import, blender.context)) == ["diffhead.import_avatar"]
    assert _operators(_draw(panels.menu_export, blender.context)) == ["diffhead.export_avatar"]
