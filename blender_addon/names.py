"""The add-on's own names in Blender (bpy-free, standard library only).

The rig's properties and shape keys, its bones, the scene's settings, the preview image and
the operators' idnames are written here once; the modules that build, read, draw or export
them import these. What both halves spell is the shared layer's: avatar folder names
(:func:`.diffhead_formats.constants.avatar_folder_name`, :func:`~.diffhead_formats.constants.prompt_slug`),
FLAME's joint names (:data:`.diffhead_formats.constants.JOINT_NAMES`) and the bundle's file
names (:mod:`.diffhead_formats.layout`).
"""

from __future__ import annotations

from .diffhead_formats.constants import JOINT_NAMES

__all__ = [
    "JOINT_NAMES",
    "EXPRESSION_PROPERTY",
    "PROMPT_PROPERTY",
    "EXPRESSION_NAMES_PROPERTY",
    "FORMAT_VERSION_PROPERTY",
    "GENERATOR_PROPERTY",
    "BUNDLE_PROPERTY",
    "RIG_DESCRIPTION_PROPERTY",
    "EXPRESSION_KEY_SCALE_PROPERTY",
    "JOINT_PROPERTY",
    "PRESETS_PROPERTY",
    "joint_shift_property",
    "joint_shift_piece_property",
    "EXPRESSION_KEY_PREFIX",
    "POSE_KEY_PREFIX",
    "expression_key",
    "pose_key",
    "HELPER_BONE_PREFIX",
    "helper_bone",
    "DEFORM_BONE_PREFIX",
    "deform_bone",
    "OLD_HELPER_BONE_SUFFIX",
    "is_driven_bone",
    "SCENE_SETTINGS",
    "PREVIEW_IMAGE",
    "PANEL_CATEGORY",
    "OP_IMPORT_AVATAR",
    "OP_IMPORT_SEQUENCE",
    "OP_RESET_POSE",
    "OP_RANDOM_POSE",
    "OP_REMOVE_DRIVEN_KEYS",
    "OP_APPLY_PRESET",
    "OP_ANIMATE_FROM_VIDEO",
    "OP_EXPORT_AVATAR",
    "OP_EXPORT_SEQUENCE",
    "OP_CHECK_PYTHON",
    "OP_GENERATE",
    "OP_EDIT",
    "OP_CANCEL",
    "OP_ADD_EYE_TARGET",
    "OP_POSE_CORRECTIVES",
    "EYE_TARGET_SUFFIX",
    "EXPRESSION_BONE",
]

# -- custom properties of the imported objects -----------------------------------------------------
#: the FLAME expression coefficients, a property of the rig's ``EXPRESSION_BONE`` (the shape keys
#: and helper bones follow it by drivers); on rigs imported before, of the armature object
EXPRESSION_PROPERTY = "diffhead_expression"
#: the control bone that holds the expression: a pose bone's property is what Blender's Pose
#: Library, Copy / Paste Pose and the Whole Character keying set take (an object's is not)
EXPRESSION_BONE = "expressions"
#: the bundle's prompt, format version, generator and folder, on the armature and the mesh
PROMPT_PROPERTY = "diffhead_prompt"
#: the armature's names of its expression components (a JSON list), where the bundle has them
EXPRESSION_NAMES_PROPERTY = "diffhead_exp_names"
FORMAT_VERSION_PROPERTY = "diffhead_format_version"
GENERATOR_PROPERTY = "diffhead_generator"
BUNDLE_PROPERTY = "diffhead_bundle"
#: the scene property (JSON text) a command-line export of a bundle carries into a GLB's scene
#: ``extras``: the bundle's prompt, seed and creation time, unedited since, so that
#: ``diffhead view BUNDLE`` may show a GLB beside it instead of exporting again
EXPORT_SOURCE_PROPERTY = "diffhead_export_source"
#: on the armature: the distance (metres, armature space) between the neck's and the jaw's
#: joints at import. Apply Scale changes the bones' rest but not the joint shifts the drivers
#: hold in metres, so a changed distance is named (``rig.animation.rest_scale_warning``)
REST_SIZE_PROPERTY = "diffhead_rest_size"
#: an exported armature's description for engines (``diffhead_formats.engine_rig.rig_description``):
#: glTF ``extras["diffhead_rig"]`` on the armature node, an FBX custom property (JSON text)
RIG_DESCRIPTION_PROPERTY = "diffhead_rig"
#: on the mesh: each ``Exp###`` shape key holds this many times its component's blend shape and
#: is driven by coefficient / scale, because Blender clamps a shape key's value to +-10 (its
#: widest slider range): with 10 the rig follows coefficients to +-100. Absent (1) on rigs
#: imported before; the exports write plain morph targets (weight = coefficient) either way
EXPRESSION_KEY_SCALE_PROPERTY = "diffhead_exp_key_scale"

#: on the armature: the expression presets fitted at import (JSON: name -> label, expression,
#: jaw axis-angle, each target's residual; ``rig.presets``), and each preset's pose asset is an
#: Action named ``<rig name>: <label>``
PRESETS_PROPERTY = "diffhead_presets"


def joint_shift_property(joint: str) -> str:
    """The armature's 3-vector property: how far the expression moves ``joint`` (``dJ``)."""
    return f"diffhead_dJ_{joint}"


def joint_shift_piece_property(joint: str, axis: int, piece: int) -> str:
    """One driven piece of an axis of :func:`joint_shift_property` (driver expressions are short)."""
    return f"{joint_shift_property(joint)}_{'xyz'[axis]}{piece}"


# -- shape keys and bones --------------------------------------------------------------------------
EXPRESSION_KEY_PREFIX = "Exp"
POSE_KEY_PREFIX = "Pose"


def expression_key(k: int) -> str:
    """The shape key of expression component ``k``: ``Exp000``..."""
    return f"{EXPRESSION_KEY_PREFIX}{k:03d}"


def pose_key(p: int) -> str:
    """The shape key of pose corrective ``p``: ``Pose00``..."""
    return f"{POSE_KEY_PREFIX}{p:02d}"


#: the helper bone above a joint that carries its expression-dependent shift, and the bone below
#: it that takes the shift back and deforms the mesh (its vertex group): Rigify's prefixes, which
#: the Whole Character keying set and animators' tools pass over (rigs imported before named
#: the helper ``<joint>.offset`` and had no deform bone)
HELPER_BONE_PREFIX = "MCH-"
DEFORM_BONE_PREFIX = "DEF-"
OLD_HELPER_BONE_SUFFIX = ".offset"

#: on each joint's bone (armature data): the FLAME joint it is, so that a renamed bone is still found
JOINT_PROPERTY = "diffhead_joint"

#: the armature's bone collections: the five FLAME joints, and the (hidden) helper and deform bones
JOINT_BONE_COLLECTION = "FLAME joints"
HELPER_BONE_COLLECTION = "diffhead helpers"


def helper_bone(joint: str) -> str:
    return f"{HELPER_BONE_PREFIX}{joint}"


def deform_bone(joint: str) -> str:
    return f"{DEFORM_BONE_PREFIX}{joint}"


def is_driven_bone(name: str) -> bool:
    """A helper or deform bone (driven, never posed by hand), of this rig or an earlier one."""
    return name.startswith((HELPER_BONE_PREFIX, DEFORM_BONE_PREFIX)) or name.endswith(
        OLD_HELPER_BONE_SUFFIX
    )


# -- the UI ----------------------------------------------------------------------------------------
#: ``bpy.types.Scene`` attribute of the generate settings (``context.scene.diffhead``)
SCENE_SETTINGS = "diffhead"
#: the image that shows the running optimiser's latest preview in the generate panel
PREVIEW_IMAGE = "diffhead_preview"
#: the 3D view sidebar tab of the panels
PANEL_CATEGORY = "diffhead"

# operator idnames (``bpy.ops.diffhead.*``), used by the operators, panels, menus and preferences
OP_IMPORT_AVATAR = "diffhead.import_avatar"
OP_IMPORT_SEQUENCE = "diffhead.import_sequence"
OP_RESET_POSE = "diffhead.reset_pose"
OP_RANDOM_POSE = "diffhead.random_pose"
OP_EXPORT_AVATAR = "diffhead.export_avatar"
OP_EXPORT_SEQUENCE = "diffhead.export_sequence"
OP_CHECK_PYTHON = "diffhead.check_python"
OP_GENERATE = "diffhead.generate"
OP_EDIT = "diffhead.edit_avatar"
OP_CANCEL = "diffhead.cancel"
OP_ADD_EYE_TARGET = "diffhead.add_eye_target"
OP_POSE_CORRECTIVES = "diffhead.pose_correctives"
OP_REMOVE_DRIVEN_KEYS = "diffhead.remove_driven_bone_keys"
OP_APPLY_PRESET = "diffhead.apply_preset"
OP_ANIMATE_FROM_VIDEO = "diffhead.animate_from_video"

#: the empty the eyes look at (``<rig name><suffix>``), made by Add Eye Target
EYE_TARGET_SUFFIX = "_eye_target"
