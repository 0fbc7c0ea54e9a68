"""Registering the add-on: its one ordered list of classes, the menu entries and the scene's settings.

``CLASSES`` is registered in order and unregistered in reverse: the property groups first
(what points to them comes after), then the operators, then the panels (the sidebar shows
them in this order).
"""

from __future__ import annotations

import bpy
from bpy.props import PointerProperty

from . import generation, operators, panels, properties
from .names import SCENE_SETTINGS

CLASSES = (
    properties.DiffheadPreferences,
    properties.DiffheadSettings,
    operators.DIFFHEAD_OT_import_avatar,
    operators.DIFFHEAD_OT_import_sequence,
    operators.DIFFHEAD_OT_reset_pose,
    operators.DIFFHEAD_OT_random_pose,
    operators.DIFFHEAD_OT_export_avatar,
    operators.DIFFHEAD_OT_check_python,
    operators.DIFFHEAD_OT_generate,
    operators.DIFFHEAD_OT_cancel,
    panels.DIFFHEAD_PT_avatar,
    panels.DIFFHEAD_PT_generate,
)

#: (``bpy.types`` menu, draw function appended to it)
MENUS = (
    ("TOPBAR_MT_file_import", panels.menu_import),
    ("TOPBAR_MT_file_export", panels.menu_export),
)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    setattr(bpy.types.Scene, SCENE_SETTINGS, PointerProperty(type=properties.DiffheadSettings))
    for menu, draw in MENUS:
        getattr(bpy.types, menu).append(draw)


def unregister():
    generation.stop()  # a running job checkpoints before the add-on goes
    for menu, draw in reversed(MENUS):
        getattr(bpy.types, menu).remove(draw)
    delattr(bpy.types.Scene, SCENE_SETTINGS)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
