"""Operators and menu entries."""

from __future__ import annotations

import time

import bpy
from bpy.props import StringProperty

from .bundle_format import BundleError, read_bundle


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
        from .build_rig import build_avatar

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


def _menu_import(self, context):
    self.layout.operator(DIFFHEAD_OT_import_avatar.bl_idname, text="diffhead Avatar (folder)")


CLASSES = (DIFFHEAD_OT_import_avatar,)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)


def unregister():
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
