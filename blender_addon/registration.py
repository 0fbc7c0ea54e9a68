"""Registering the add-on: its one ordered list of classes, the menu entries and the scene's settings.

``CLASSES`` is registered in order and unregistered in reverse: the property groups first
(what points to them comes after), then the operators, then the panels (the sidebar shows
them in this order).
"""

from __future__ import annotations

import atexit

import bpy
from bpy.props import PointerProperty

from . import generation, operators, panels, properties
from .names import SCENE_SETTINGS

CLASSES = (
    properties.DiffheadPreferences,
    properties.DiffheadSettings,
    operators.DIFFHEAD_OT_import_avatar,
    operators.DIFFHEAD_OT_import_sequence,
    operators.DIFFHEAD_OT_animate_from_video,
    operators.DIFFHEAD_OT_reset_pose,
    operators.DIFFHEAD_OT_random_pose,
    operators.DIFFHEAD_OT_remove_driven_keys,
    operators.DIFFHEAD_OT_apply_preset,
    operators.DIFFHEAD_OT_add_eye_target,
    operators.DIFFHEAD_OT_pose_correctives,
    operators.DIFFHEAD_OT_export_avatar,
    operators.DIFFHEAD_OT_export_sequence,
    operators.DIFFHEAD_FH_avatar,
    operators.DIFFHEAD_OT_check_python,
    operators.DIFFHEAD_OT_generate,
    operators.DIFFHEAD_OT_edit_avatar,
    operators.DIFFHEAD_OT_cancel,
    panels.DIFFHEAD_PT_avatar,
    panels.DIFFHEAD_PT_avatar_expressions,
    panels.DIFFHEAD_PT_avatar_presets,
    panels.DIFFHEAD_PT_avatar_pose,
    panels.DIFFHEAD_PT_avatar_edit,
    panels.DIFFHEAD_PT_generate,
    panels.DIFFHEAD_PT_generate_advanced,
)

#: (``bpy.types`` menu, draw function appended to it)
MENUS = (
    ("TOPBAR_MT_file_import", panels.menu_import),
    ("TOPBAR_MT_file_export", panels.menu_export),
)


class _Registered:
    now = False
    #: the handle of the ``blender --command diffhead ...`` command line (Blender 4.2+)
    cli = None


def _batch_command(argv: list[str]) -> int:
    """``blender --command diffhead <import|generate|export> ...``: the batch commands of the
    installed extension (:mod:`.command_line`), with Blender's exit code."""
    from .command_line import main

    return main(argv)


def _at_exit() -> None:
    """At interpreter exit, unregister if nobody did: the bpy 4.5 module hangs at exit with
    classes registered, and a running optimiser child is ended (checkpointed) this way. Blender
    itself disables every add-on before Python ends, so there this finds nothing to do."""
    if _Registered.now:
        try:
            unregister()
        except Exception as exc:  # exiting anyway: say why, do not hang or raise
            print(f"diffhead: unregister at exit failed: {exc}")


@bpy.app.handlers.persistent
def _joints_renamed(scene, depsgraph) -> None:
    """After a change to an armature (a bone renamed among them), the drivers of the diffhead
    rigs using it that read the joints read their bones by their current names
    (:func:`.rig.build.retarget_joint_drivers`)."""
    from .rig.animation import find_rig
    from .rig.build import retarget_joint_drivers

    changed = {
        update.id.original
        for update in depsgraph.updates
        if isinstance(update.id, bpy.types.Armature)
    }
    if not changed:
        return
    for obj in scene.objects:
        if (
            obj.type == "ARMATURE"
            and obj.data in changed
            and find_rig(obj) is not None
            and obj.library is None
        ):
            try:
                retarget_joint_drivers(obj)
            except ValueError:  # a joint's bone deleted: the panel says so
                pass


def register():
    atexit.unregister(_at_exit)  # one entry, however often registered
    atexit.register(_at_exit)
    _Registered.now = True
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    setattr(bpy.types.Scene, SCENE_SETTINGS, PointerProperty(type=properties.DiffheadSettings))
    setattr(bpy.types.PoseBone, properties.JOINT_ROTATION, properties.joint_rotation)
    for menu, draw in MENUS:
        getattr(bpy.types, menu).append(draw)
    bpy.app.handlers.depsgraph_update_post.append(_joints_renamed)
    if hasattr(bpy.utils, "register_cli_command"):
        _Registered.cli = bpy.utils.register_cli_command("diffhead", _batch_command)


def unregister():
    """Undo :func:`register`; a second call does nothing. Blender disables every add-on at exit
    after Python's ``atexit`` hooks may already have run :func:`_at_exit`, so an installed
    extension is unregistered twice in one session's end."""
    if not _Registered.now:
        return
    _Registered.now = False
    atexit.unregister(_at_exit)
    generation.stop()  # a running job checkpoints before the add-on goes
    if _Registered.cli is not None:
        bpy.utils.unregister_cli_command(_Registered.cli)
        _Registered.cli = None
    for menu, draw in reversed(MENUS):
        getattr(bpy.types, menu).remove(draw)
    for handler in [
        h
        for h in bpy.app.handlers.depsgraph_update_post
        if getattr(h, "__name__", "") == "_joints_renamed"
    ]:
        bpy.app.handlers.depsgraph_update_post.remove(
            handler
        )  # this module's, and a reloaded one's
    delattr(bpy.types.PoseBone, properties.JOINT_ROTATION)
    delattr(bpy.types.Scene, SCENE_SETTINGS)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
