"""The context an export runs in (bpy): the active object, the selection and the mode that
Blender's operators read, set for the export and put back afterwards, whatever the caller's
(an operator under ``context.temp_override``, a timer, a script, the mesh in Edit Mode)."""

from __future__ import annotations

import contextlib

import bpy

from .file_checks import ExportError

__all__ = ["select_only", "acting_on", "set_mode", "in_object_mode"]


def select_only(objects) -> None:
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]


def acting_on(objects):
    """A context whose active object is ``objects[0]`` and whose selection is ``objects``,
    whatever the caller's (an operator under ``context.temp_override``, a timer, a script):
    ``mode_set`` and the exporters read the context's members, the glTF exporter the view
    layer's selection, so both are set."""
    objects = list(objects)
    select_only(objects)
    return bpy.context.temp_override(
        active_object=objects[0],
        object=objects[0],
        selected_objects=objects,
        selected_editable_objects=objects,
        editable_objects=objects,
    )


def set_mode(obj, mode: str) -> None:
    if obj.mode != mode:
        with acting_on([obj]):
            bpy.ops.object.mode_set(mode=mode)
        if obj.mode != mode:
            raise ExportError(f"{obj.name} could not be set to {mode.title()} Mode for the export")


@contextlib.contextmanager
def in_object_mode(objects):
    """The avatar's objects in Object Mode (Edit Mode's changes written to the data, which the
    copies are made of), their modes and the view layer's selection back afterwards."""
    view_layer = bpy.context.view_layer
    active, selected = view_layer.objects.active, [o for o in view_layer.objects if o.select_get()]
    modes = {obj: obj.mode for obj in objects}
    try:
        for obj in objects:
            set_mode(obj, "OBJECT")
        yield
    finally:
        for obj, mode in modes.items():
            if mode != "OBJECT" and obj.name in view_layer.objects:
                try:
                    set_mode(obj, mode)
                except (RuntimeError, ExportError):
                    pass  # the export's outcome stands; the object stays in Object Mode
        for o in view_layer.objects:
            o.select_set(o in selected)
        view_layer.objects.active = active
