"""Operators and menu entries."""

from __future__ import annotations

import time

import bpy
from bpy.props import StringProperty

from .diffhead_formats.bundle import BundleError, read_bundle
from .names import EXPRESSION_PROPERTY, PROMPT_PROPERTY, expression_key


class DIFFHEAD_OT_import_avatar(bpy.types.Operator):
    """Import a diffhead avatar bundle as a rigged FLAME head"""

    bl_idname = "diffhead.import_avatar"
    bl_label = "Import diffhead Avatar"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(name="Bundle folder", subtype="DIR_PATH")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from .rig.build import build_avatar

        start = time.perf_counter()
        try:
            bundle = read_bundle(self.directory)  # validate everything before touching the scene
        except BundleError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        if context.object is not None and context.object.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        arm, mesh, how = build_avatar(bundle)
        for obj in context.selected_objects:
            obj.select_set(False)
        mesh.select_set(True)
        arm.select_set(True)
        context.view_layer.objects.active = arm
        self.report({"INFO"}, f"diffhead: imported '{bundle.prompt}' ({len(bundle.rig['v_template'])} vertices, "
                              f"{bundle.num_expression} expressions; {how}) in {time.perf_counter() - start:.1f} s")
        return {"FINISHED"}


class DIFFHEAD_OT_import_sequence(bpy.types.Operator):
    """Keyframe a FLAME parameter sequence (.npz: expression (T, E), pose (T, 15)) on the active avatar"""

    bl_idname = "diffhead.import_sequence"
    bl_label = "Import FLAME Sequence"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(name="Sequence", subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from .rig.animation import find_rig, keyframe_sequence
        from .diffhead_formats.sequence import load_sequence

        rig = find_rig(context.object)
        if rig is None:
            self.report({"ERROR"}, "diffhead: select an imported avatar (its mesh or armature) first")
            return {"CANCELLED"}
        try:
            sequence = load_sequence(self.filepath)
        except ValueError as exc:
            self.report({"ERROR"}, f"diffhead: {exc}")
            return {"CANCELLED"}
        self.report({"INFO"}, "diffhead: " + keyframe_sequence(rig, sequence, context.scene))
        return {"FINISHED"}


class DIFFHEAD_OT_reset_pose(bpy.types.Operator):
    """Neutral expression and rest pose"""

    bl_idname = "diffhead.reset_pose"
    bl_label = "Reset"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        from .rig.animation import find_rig, set_pose

        rig = find_rig(context.object)
        if rig is None:
            return {"CANCELLED"}
        set_pose(rig, [0.0] * len(rig[EXPRESSION_PROPERTY]), [[0.0] * 3] * 5)
        return {"FINISHED"}


class DIFFHEAD_OT_random_pose(bpy.types.Operator):
    """A random plausible expression and pose"""

    bl_idname = "diffhead.random_pose"
    bl_label = "Random"
    bl_options = {"REGISTER", "UNDO"}

    seed: bpy.props.IntProperty(name="Seed", default=0)

    def execute(self, context):
        import numpy as np

        from .rig.animation import find_rig, random_pose, set_pose

        rig = find_rig(context.object)
        if rig is None:
            return {"CANCELLED"}
        expression, pose = random_pose(np.random.default_rng(self.seed or None), len(rig[EXPRESSION_PROPERTY]))
        set_pose(rig, expression, pose)
        return {"FINISHED"}


class DIFFHEAD_OT_export_avatar(bpy.types.Operator):
    """Export the active avatar: rigged GLB or FBX (morph targets, five-joint skin), or the posed mesh as OBJ"""

    bl_idname = "diffhead.export_avatar"
    bl_label = "Export diffhead Avatar"

    filepath: StringProperty(name="File", subtype="FILE_PATH")
    file_format: bpy.props.EnumProperty(name="Format", items=(
        ("glb", "GLB", "glTF binary: mesh, texture, morph targets, skin (Unity, Unreal, web)"),
        ("fbx", "FBX", "FBX with the same content, through Blender's exporter"),
        ("obj", "OBJ", "the mesh as posed now, with its material and texture"),
    ), default="glb")
    correctives: bpy.props.BoolProperty(name="Pose correctives", default=True,
                                        description="GLB/FBX: include FLAME's pose correctives as morph targets")
    sequence: StringProperty(name="FLAME sequence", subtype="FILE_PATH", default="",
                             description="GLB/FBX: a FLAME parameter sequence (.npz) to carry as the file's animation")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        from pathlib import Path

        from .rig.animation import avatar_mesh, find_rig
        from .export import export_avatar

        rig = find_rig(context.object)
        mesh = avatar_mesh(rig)
        if mesh is None:
            self.report({"ERROR"}, "diffhead: select an imported avatar (its mesh or armature) first")
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath or "//"))
        if self.filepath.endswith(("/", "\\")) or path.is_dir():  # a folder: name the file after the avatar
            path = path / mesh.name
        path = path.with_suffix(f".{self.file_format}")
        if context.object.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        active, selected = context.view_layer.objects.active, list(context.selected_objects)
        try:
            sequence = None
            if self.sequence:
                from .diffhead_formats.sequence import load_sequence

                sequence = load_sequence(bpy.path.abspath(self.sequence))
            out = export_avatar(rig, mesh, self.file_format, path, self.correctives, sequence)
        except (RuntimeError, OSError, ValueError) as exc:
            self.report({"ERROR"}, f"diffhead: export failed: {exc}")
            return {"CANCELLED"}
        finally:
            for obj in context.view_layer.objects:
                obj.select_set(obj in selected)
            context.view_layer.objects.active = active
        self.report({"INFO"}, f"diffhead: wrote {out}")
        return {"FINISHED"}


class DIFFHEAD_PT_avatar(bpy.types.Panel):
    bl_label = "diffhead Avatar"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "diffhead"

    def draw(self, context):
        from .rig.animation import find_rig

        layout = self.layout
        layout.operator(DIFFHEAD_OT_import_avatar.bl_idname, icon="IMPORT")
        rig = find_rig(context.object)
        if rig is None:
            layout.label(text="Select an imported avatar to animate it")
            return
        layout.label(text=f"Prompt: {rig.get(PROMPT_PROPERTY, '')}")
        row = layout.row(align=True)
        row.operator(DIFFHEAD_OT_reset_pose.bl_idname, icon="LOOP_BACK")
        row.operator(DIFFHEAD_OT_random_pose.bl_idname, icon="MOD_NOISE")
        layout.operator(DIFFHEAD_OT_import_sequence.bl_idname, icon="ACTION")
        layout.operator(DIFFHEAD_OT_export_avatar.bl_idname, icon="EXPORT")
        box = layout.box()
        box.label(text="Expressions")
        for k in range(min(10, len(rig[EXPRESSION_PROPERTY]))):
            box.prop(rig, f'["{EXPRESSION_PROPERTY}"]', index=k, text=expression_key(k), slider=True)
        box = layout.box()
        box.label(text="Jaw, neck, eyes (quaternion)")
        for name in ("jaw", "neck", "left_eye", "right_eye"):
            box.prop(rig.pose.bones[name], "rotation_quaternion", text=name)


def _menu_import(self, context):
    self.layout.operator(DIFFHEAD_OT_import_avatar.bl_idname, text="diffhead Avatar (folder)")


def _menu_export(self, context):
    self.layout.operator(DIFFHEAD_OT_export_avatar.bl_idname, text="diffhead Avatar (.glb/.fbx/.obj)")


CLASSES = (DIFFHEAD_OT_import_avatar, DIFFHEAD_OT_import_sequence, DIFFHEAD_OT_reset_pose,
           DIFFHEAD_OT_random_pose, DIFFHEAD_OT_export_avatar, DIFFHEAD_PT_avatar)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)
    bpy.types.TOPBAR_MT_file_export.append(_menu_export)


def unregister():
    bpy.types.TOPBAR_MT_file_export.remove(_menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
