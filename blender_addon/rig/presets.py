"""Expression presets on an imported avatar: fitted to its own expression basis at import
(``diffhead_formats.expression_presets``), kept on the armature, and made pose assets.

Each preset becomes an Action ``<rig name>: <label>`` holding one key, at frame 1, of the
expressions control's coefficients and the jaw's rotation (in the jaw bone's rotation mode),
marked as an asset with a fake user: Blender's Pose Library (the Asset Browser, the pose
library side panel) lists it and applies it to the selected bones; select the expressions
control and the jaw, or apply it from the avatar's Presets panel, which needs no selection and
can key the current frame. Bundles without a landmark embedding get no presets (the panel says
how to add one).
"""

from __future__ import annotations

import json

import bpy
import numpy as np

from ..diffhead_formats.expression_presets import fit_presets
from ..names import EXPRESSION_PROPERTY, PRESETS_PROPERTY
from .animation import (
    EXPRESSION_GROUP,
    expression_owner,
    get_expression,
    joint_bones,
    rotation_property,
    set_joint_rotation,
    set_pose,
)

__all__ = ["add_presets", "rig_presets", "apply_preset", "preset_action_name", "NO_EMBEDDING"]

#: the panel's line for an avatar whose bundle has no landmark embedding
NO_EMBEDDING = (
    "no presets: the bundle has no landmark embedding (generate with --landmarks FILE, or run "
    "`diffhead landmarks embed --bundle DIR` and re-import)"
)
#: FLAME's jaw in the rig's joints
JAW = 2


def preset_action_name(rig_name: str, label: str) -> str:
    return f"{rig_name}: {label}"


def add_presets(arm_obj, bundle) -> int:
    """Fit the presets to ``bundle``'s basis through its landmark embedding, store them on
    ``arm_obj`` and make their pose assets; returns how many (0 without an embedding)."""
    landmarks = bundle.meta.get("landmarks")
    if not landmarks:
        return 0
    fitted = fit_presets(bundle.rig, landmarks)
    arm_obj[PRESETS_PROPERTY] = json.dumps(
        {
            f.preset.name: {
                "label": f.preset.label,
                "expression": [round(float(x), 6) for x in f.expression],
                "jaw": [round(float(x), 6) for x in f.jaw],
                "targets": f.targets,
            }
            for f in fitted
        }
    )
    for f in fitted:
        _pose_asset(arm_obj, f.preset.name, f.preset.label, f.expression, f.jaw)
    return len(fitted)


def rig_presets(rig) -> dict:
    """The presets stored on ``rig`` (name -> label, expression, jaw, targets); {} if none."""
    text = rig.get(PRESETS_PROPERTY)
    return json.loads(text) if text else {}


def apply_preset(rig, name: str, key_frame: int | None = None) -> str:
    """Set the rig's expression and jaw to preset ``name`` (the neck and eyes as they are); with
    ``key_frame`` also key both there. Returns the preset's label."""
    presets = rig_presets(rig)
    if name not in presets:
        raise ValueError(
            f"{rig.name} has no preset {name!r} (it has: {', '.join(presets) or 'none'})"
        )
    preset = presets[name]
    set_pose(rig, expression=preset["expression"])
    jaw = joint_bones(rig)[JAW]
    set_joint_rotation(jaw, np.asarray(preset["jaw"], np.float64))
    rig.update_tag()
    if key_frame is not None:
        owner = expression_owner(rig)
        owner.keyframe_insert(
            data_path=f'["{EXPRESSION_PROPERTY}"]',
            frame=key_frame,
            group=EXPRESSION_GROUP if owner == rig else owner.name,
        )
        jaw.keyframe_insert(rotation_property(jaw.rotation_mode), frame=key_frame)
    return preset["label"]


def _pose_asset(arm_obj, name: str, label: str, expression: np.ndarray, jaw: np.ndarray) -> None:
    """One preset's Action (one key at frame 1), marked as a pose asset. The rig's own action
    and pose are as they were afterwards."""
    data = arm_obj.animation_data_create()
    previous = data.action
    values = get_expression(arm_obj)
    jaw_bone = joint_bones(arm_obj)[JAW]
    prop = rotation_property(jaw_bone.rotation_mode)
    jaw_before = tuple(getattr(jaw_bone, prop))
    action = bpy.data.actions.new(preset_action_name(arm_obj.name, label))
    data.action = action
    try:
        set_pose(arm_obj, expression=expression)
        set_joint_rotation(jaw_bone, jaw)
        owner = expression_owner(arm_obj)
        owner.keyframe_insert(data_path=f'["{EXPRESSION_PROPERTY}"]', frame=1, group=owner.name)
        jaw_bone.keyframe_insert(prop, frame=1, group=jaw_bone.name)
    finally:
        data.action = previous
        set_pose(arm_obj, expression=values)
        setattr(jaw_bone, prop, jaw_before)
    action.use_fake_user = True
    action[PRESETS_PROPERTY] = name
    action.asset_mark()
    action.asset_data.description = (
        f"diffhead expression preset '{label}', fitted to {arm_obj.name}"
    )
    for tag in ("diffhead", "expression preset"):
        action.asset_data.tags.new(tag, skip_if_exists=True)
