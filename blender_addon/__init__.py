"""diffhead for Blender: import text-generated FLAME avatars as rigged heads.

This package never imports torch: it reads bundles with numpy (``diffhead_formats/``, the
shared layer the optimiser imports too) and builds scenes with bpy.
"""

bl_info = {
    "name": "diffhead",
    "author": "diffhead developers",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "File > Import > diffhead avatar; View3D > Sidebar > diffhead",
    "description": "Import text-generated FLAME head avatars as rigged, textured heads",
    "category": "Import-Export",
}

if "bpy" in locals():  # re-registration from Blender's add-on reload
    import importlib

    for _m in ("rig", "jobs", "operators", "ui_generate"):
        if _m in locals():
            importlib.reload(locals()[_m])

from . import operators, ui_generate  # noqa: E402


def register():
    operators.register()
    ui_generate.register()


def unregister():
    ui_generate.unregister()
    operators.unregister()
