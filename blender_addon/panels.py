"""What the add-on draws: the sidebar panels (avatar, generate) and the File > Import / Export entries."""

from __future__ import annotations

import bpy

from . import names
from .generation import State, preview_image
from .properties import JOINT_ROTATION, settings


class _Sidebar:
    """Where the panels are: the 3D view's sidebar, in the add-on's tab."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = names.PANEL_CATEGORY


def _rig(context):
    from .rig.animation import find_rig

    return find_rig(context.object)


class DIFFHEAD_PT_avatar(_Sidebar, bpy.types.Panel):
    """The selected avatar: import, pose and export (its subpanels: expressions, pose, edit)."""

    bl_label = "Avatar"

    def draw(self, context):
        layout = self.layout
        layout.operator(names.OP_IMPORT_AVATAR, icon="IMPORT")
        rig = _rig(context)
        if rig is None:
            layout.label(text="Select an imported avatar to animate it")
            return
        layout.label(text=f"Prompt: {rig.get(names.PROMPT_PROPERTY, '')}")
        from .rig.animation import (
            driven_bone_keys_warning,
            linked_duplicate_warning,
            rest_scale_warning,
        )

        for warning in (linked_duplicate_warning(rig), rest_scale_warning(rig)):
            if warning:
                layout.label(text=warning, icon="ERROR")
        if (keys := driven_bone_keys_warning(rig)) is not None:
            layout.label(text=keys, icon="ERROR")
            layout.operator(names.OP_REMOVE_DRIVEN_KEYS, icon="TRASH")
        row = layout.row(align=True)
        row.operator(names.OP_RESET_POSE, icon="LOOP_BACK")
        row.operator(names.OP_RANDOM_POSE, icon="MOD_NOISE")
        layout.operator(names.OP_IMPORT_SEQUENCE, icon="ACTION")
        _animate_from_video(layout)
        row = layout.row(align=True)
        row.operator(names.OP_EXPORT_AVATAR, icon="EXPORT")
        row.operator(names.OP_EXPORT_SEQUENCE, icon="ACTION", text="Export Sequence")


def _animate_from_video(layout) -> None:
    """Animate from Video, and while a track runs its progress and Cancel."""
    from .jobs import TrackRequest

    job = State.job
    row = layout.row()
    row.enabled = job is None
    row.operator(names.OP_ANIMATE_FROM_VIDEO, icon="FILE_MOVIE")
    if job is not None and isinstance(job.request, TrackRequest):
        layout.progress(factor=State.progress, text=State.status or "tracking")
        row = layout.row()
        row.enabled = not job.cancelling
        row.operator(names.OP_CANCEL, icon="CANCEL", text="Cancel Tracking")
    elif State.status.startswith(("tracking", "done: keyframed")):
        layout.label(text=State.status)


class _AvatarSubpanel(_Sidebar):
    bl_parent_id = "DIFFHEAD_PT_avatar"

    @classmethod
    def poll(cls, context):
        return _rig(context) is not None


class DIFFHEAD_PT_avatar_expressions(_AvatarSubpanel, bpy.types.Panel):
    """Every expression component of the selected avatar, as sliders on its expressions control."""

    bl_label = "Expressions"

    def draw(self, context):
        from .rig.animation import expression_names, expression_owner

        layout = self.layout
        layout.use_property_split = True
        rig = _rig(context)
        owner = expression_owner(rig)
        labels = expression_names(rig) or []
        column = layout.column(align=True)
        for k in range(len(owner[names.EXPRESSION_PROPERTY])):
            column.prop(
                owner,
                f'["{names.EXPRESSION_PROPERTY}"]',
                index=k,
                # what the component does where the head model says (the stand-in's names)
                text=labels[k] if k < len(labels) else names.expression_key(k),
                slider=True,
            )


class DIFFHEAD_PT_avatar_presets(_AvatarSubpanel, bpy.types.Panel):
    """The avatar's expression presets (fitted at import: neutral, jaw open, smile, ... and the
    visemes), a button each; with Key on, the button also keys the current frame. They are
    pose assets too (the Asset Browser's Actions)."""

    bl_label = "Expression Presets"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        from .rig.presets import NO_EMBEDDING, rig_presets

        layout = self.layout
        presets = rig_presets(_rig(context))
        if not presets:
            layout.label(text=NO_EMBEDDING, icon="INFO")
            return
        state = settings(context)
        layout.prop(state, "preset_key")
        grid = layout.grid_flow(columns=2, align=True)
        for name, preset in presets.items():
            op = grid.operator(names.OP_APPLY_PRESET, text=preset["label"])
            op.preset, op.key = name, state.preset_key


class DIFFHEAD_PT_avatar_pose(_AvatarSubpanel, bpy.types.Panel):
    """The jaw, neck and eyes: FLAME's axis-angle in degrees, the bone's own keyable channels, the eye target."""

    bl_label = "Pose and Gaze"

    def draw(self, context):
        from .rig.animation import joint_bones, rotation_property
        from .rig.build import pose_correctives_on

        layout = self.layout
        rig = _rig(context)
        row = layout.row(align=True)
        row.operator(names.OP_ADD_EYE_TARGET, icon="HIDE_OFF")
        on = pose_correctives_on(rig)
        row.operator(
            names.OP_POSE_CORRECTIVES,
            text="Pose Correctives",
            icon="CHECKBOX_HLT" if on else "CHECKBOX_DEHLT",
            depress=on,
        ).enable = not on
        try:
            bones = dict(zip(names.JOINT_NAMES, joint_bones(rig)))
        except ValueError as exc:  # a joint's bone was deleted
            layout.label(text=str(exc), icon="ERROR")
            return
        for name in ("jaw", "neck", "left_eye", "right_eye"):
            pb = bones[name]
            column = layout.column(align=True)
            column.prop(pb, JOINT_ROTATION, text=pb.name)
            # the bone's own channels in its mode: what I over a field keys (the FLAME view cannot be keyed)
            column.prop(pb, rotation_property(pb.rotation_mode), text="")


class DIFFHEAD_PT_avatar_edit(_AvatarSubpanel, bpy.types.Panel):
    """A new prompt for the selected avatar (diffhead edit), imported as a new avatar."""

    bl_label = "Edit with Prompt"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        s = settings(context)
        layout.prop(s, "edit_prompt", text="Prompt")
        layout.prop(s, "edit_keep")
        row = layout.row()
        row.enabled = State.job is None
        row.operator(names.OP_EDIT, icon="GREASEPENCIL")


class DIFFHEAD_PT_generate(_Sidebar, bpy.types.Panel):
    """Generate an avatar from a prompt with the optimiser (a separate process), with progress and a preview."""

    bl_label = "Generate"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        s = settings(context)
        for name in ("prompt", "preset", "seed", "iterations"):
            layout.prop(s, name)
        row = layout.row()
        row.enabled = State.job is None
        row.operator(names.OP_GENERATE, icon="PLAY")
        if State.job is not None:
            layout.progress(factor=State.progress, text=State.status or "running")
            row = layout.row()
            row.enabled = not State.job.cancelling
            row.operator(names.OP_CANCEL, icon="CANCEL")
            if State.job.cancelling:
                layout.label(text=State.job.cancel_message, icon="FILE_TICK")
        elif State.status:
            layout.label(text=State.status)
        if State.error:
            box = layout.box()
            for line in State.error.splitlines()[-4:]:
                box.label(text=line, icon="ERROR")
        image = preview_image()
        if image is not None and image.preview is not None:
            layout.template_icon(icon_value=image.preview.icon_id, scale=8)


class DIFFHEAD_PT_generate_advanced(_Sidebar, bpy.types.Panel):
    """The models, the FLAME file, the output folder and the device (empty: the preferences')."""

    bl_label = "Advanced"
    bl_parent_id = "DIFFHEAD_PT_generate"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        s = settings(context)
        for name in ("model", "sam", "flame", "output", "device"):
            layout.prop(s, name)


def menu_import(self, context):
    self.layout.operator(names.OP_IMPORT_AVATAR, text="diffhead Avatar (folder)")


def menu_export(self, context):
    self.layout.operator(names.OP_EXPORT_AVATAR, text="diffhead Avatar (.glb/.fbx/.obj)")
    self.layout.operator(names.OP_EXPORT_SEQUENCE, text="FLAME Sequence (.npz)")
