"""The add-on's stored settings: its preferences and the scene's generate settings."""

from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatVectorProperty, IntProperty, StringProperty

from .names import OP_CHECK_PYTHON, SCENE_SETTINGS

PRESETS = [
    ("paper", "Paper", "the paper's 20,000 iterations"),
    ("fast", "Fast", "5,000 iterations"),
    (
        "quality",
        "Quality",
        "the paper's 20,000 iterations with NFSD at CFG 7.5 and views all round the head",
    ),
    (
        "toy",
        "Toy world",
        "the miniature world's small trained models (docs/toy_world.md): its prompts, "
        'such as "a blue person wearing a hat", in about 2 minutes on a CPU',
    ),
    ("smoke", "Smoke", "tiny sizes, for a quick check"),
]
DEVICES = [("auto", "Auto", ""), ("cuda", "CUDA", ""), ("cpu", "CPU", "")]
#: the scene's device item that defers to the preferences (an empty identifier is a heading, not a value)
FROM_PREFERENCES = "PREFERENCES"
#: where avatars go when neither the scene nor the preferences name a folder
DEFAULT_OUTPUT = "//diffhead_avatars/"


def preferences(context):
    """The add-on's preferences (None when it is not enabled as an add-on)."""
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon is not None else None


def settings(context) -> DiffheadSettings:
    """The scene's generate settings (``context.scene.diffhead``)."""
    return getattr(context.scene, SCENE_SETTINGS)


class DiffheadPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    python: StringProperty(
        name="Optimiser Python",
        subtype="FILE_PATH",
        description="Interpreter of the environment where diffhead (and torch) is installed",
    )
    flame: StringProperty(
        name="FLAME model", subtype="FILE_PATH", description="Empty: the built-in stand-in head"
    )
    model: StringProperty(
        name="Diffusion model",
        default="",
        description="Hub id or folder; empty: stable-diffusion-v1-5/stable-diffusion-v1-5",
    )
    sam: StringProperty(
        name="Segment Anything",
        default="",
        description="Hub id or folder; empty: facebook/sam-vit-huge",
    )
    device: EnumProperty(name="Device", items=DEVICES, default="auto")
    output: StringProperty(name="Output folder", subtype="DIR_PATH", default=DEFAULT_OUTPUT)

    def draw(self, context):
        layout = self.layout
        for name in ("python", "flame", "model", "sam", "device", "output"):
            layout.prop(self, name)
        layout.operator(OP_CHECK_PYTHON, icon="CHECKMARK")


class DiffheadSettings(bpy.types.PropertyGroup):
    prompt: StringProperty(name="Prompt", default="a zombie")
    preset: EnumProperty(name="Preset", items=PRESETS, default="fast")
    seed: IntProperty(name="Seed", default=0, min=0)
    iterations: IntProperty(name="Iterations", default=0, min=0, description="0: the preset's")
    model: StringProperty(name="Model", description="Override the preferences' diffusion model")
    sam: StringProperty(name="SAM", description="Override the preferences' Segment Anything model")
    flame: StringProperty(
        name="FLAME", subtype="FILE_PATH", description="Override the preferences' FLAME model"
    )
    output: StringProperty(
        name="Output", subtype="DIR_PATH", description="Override the preferences' output folder"
    )
    device: EnumProperty(
        name="Device",
        items=[(FROM_PREFERENCES, "Preferences", "the add-on preferences' device")] + DEVICES,
        default=FROM_PREFERENCES,
    )
    edit_prompt: StringProperty(
        name="Edit Prompt",
        default="",
        description="Edit with Prompt: the new prompt for the selected avatar",
    )
    preset_key: BoolProperty(
        name="Key",
        default=False,
        description="Expression Presets: also key the expression and the jaw at the current frame",
    )
    edit_keep: EnumProperty(
        name="Keep",
        default="NONE",
        items=[
            ("NONE", "Nothing", "texture and geometry both change"),
            ("GEOMETRY", "Geometry", "only the texture changes"),
            (
                "TEXTURE",
                "Texture",
                "only the geometry is refitted (the prompt cannot move it without the texture)",
            ),
        ],
    )


# -- a joint's rotation as FLAME writes it, shown in degrees -------------------------------------
#: ``bpy.types.PoseBone`` attribute: the bone's rotation as FLAME's axis-angle vector
JOINT_ROTATION = "diffhead_rotation"


def _get_rotation(pose_bone):
    from .rig.animation import joint_rotation

    return tuple(joint_rotation(pose_bone))


def _set_rotation(pose_bone, value):
    from .rig.animation import set_joint_rotation

    set_joint_rotation(pose_bone, value)


#: a view of the bone's rotation channels in its own mode (they are what is keyed), so not animatable itself
joint_rotation = FloatVectorProperty(
    name="FLAME Rotation",
    size=3,
    subtype="EULER",
    unit="ROTATION",
    get=_get_rotation,
    set=_set_rotation,
    options=set(),
    description="The joint's FLAME axis-angle (direction: the axis; length: the angle), in degrees; "
    "it sets the bone's rotation in its own mode, which is what keyframes hold",
)
