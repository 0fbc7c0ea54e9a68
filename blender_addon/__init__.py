"""diffhead for Blender: import text-generated FLAME avatars as rigged heads.

This package never imports torch: it reads bundles with numpy (``diffhead_formats/``, the
shared layer the optimiser imports too) and builds scenes with bpy.

Modules by role: ``registration`` (the one list of classes, menus, scene settings),
``names`` (every name spelled in more than one place), ``properties`` (preferences and
settings), ``operators``, ``panels`` (and menu entries), ``generation`` (the UI's optimiser
job, around the bpy-free ``jobs``), ``rig/`` (building and posing the rig), ``export``
(GLB / FBX / OBJ, with ``portable_rig``, ``export_context`` and the bpy-free ``file_checks``)
and ``batch`` (the command line).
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

if "registration" in locals():  # re-registration from Blender's add-on reload: every module afresh
    import sys

    for _name in [n for n in sys.modules if n.startswith(__name__ + ".")]:
        del sys.modules[_name]
        globals().pop(
            _name[len(__name__) + 1 :], None
        )  # else `from . import x` would keep the old one

from . import registration  # noqa: E402


def register():
    registration.register()


def unregister():
    registration.unregister()
