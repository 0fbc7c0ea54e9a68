"""The joints as controls an animator can see and pick: bone shapes, colours, in front.

The joints' bones stay 1 cm long along FLAME's +Y with the identity rest orientation (a FLAME
axis-angle is their local rotation as it is); what the viewport draws is a custom shape per
joint, in armature units (``use_custom_shape_bone_size`` off), in a hidden widgets collection
beside the avatar, as Rigify keeps its widgets:

- the jaw: a line from the jaw's joint to the chin and a ring around the chin, so the control
  reads as the jaw (the bone itself points up);
- each eye: a ring in front of the eyeball;
- the neck and the root: rings around the neck;
- the expressions control (the bone that holds the expression coefficients): a bar in front
  of the forehead.

The armature is drawn in front of the mesh, and each control has a bone colour.
"""

from __future__ import annotations

import math

import bpy
import numpy as np

from ..names import EXPRESSION_BONE, JOINT_NAMES

#: bone colour palettes (Blender's theme sets): root red, neck green, jaw yellow, eyes blue
COLOURS = {
    "root": "THEME01",
    "neck": "THEME03",
    "jaw": "THEME09",
    "left_eye": "THEME04",
    "right_eye": "THEME04",
    EXPRESSION_BONE: "THEME06",
}
RING_SEGMENTS = 24


def _ring(radius: float, centre, plane: str) -> tuple[list, list]:
    """Vertices and edges of a circle of ``radius`` around ``centre`` in ``plane`` ("xy" or "xz")."""
    t = np.linspace(0.0, 2 * math.pi, RING_SEGMENTS, endpoint=False)
    a, b = radius * np.cos(t), radius * np.sin(t)
    zero = np.zeros_like(t)
    points = np.stack([a, b, zero] if plane == "xy" else [a, zero, b], 1) + np.asarray(
        centre, np.float64
    )
    edges = [(i, (i + 1) % RING_SEGMENTS) for i in range(RING_SEGMENTS)]
    return points.tolist(), edges


def _widget(name: str, parts, collection) -> bpy.types.Object:
    """A wire-only mesh object of ``parts`` (each ``(vertices, edges)``), linked to ``collection``."""
    vertices, edges = [], []
    for part_vertices, part_edges in parts:
        offset = len(vertices)
        vertices += part_vertices
        edges += [(a + offset, b + offset) for a, b in part_edges]
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(vertices, edges, [])
    obj = bpy.data.objects.new(name, mesh)
    collection.objects.link(obj)
    return obj


def chin_point(rig, jaw: int = 2) -> np.ndarray:
    """The chin ``(3,)`` in FLAME's frame: of the vertices the jaw moves most (weight > 0.5), the
    one furthest forward and down (largest ``z - y``)."""
    v = rig["v_template"].astype(np.float64)
    moved = rig["weights"][:, jaw] > 0.5
    candidates = v[moved] if moved.any() else v
    return candidates[np.argmax(candidates[:, 2] - candidates[:, 1])]


def widget_shapes(rig, joints: np.ndarray) -> dict[str, list]:
    """Each control's custom shape (the joints', the expressions control's) as parts
    ``(vertices, edges)`` relative to its bone (metres, FLAME's axes: a bone's space). Sizes from
    the head: the eyes' distance."""
    eye_distance = float(np.linalg.norm(joints[3] - joints[4])) or 0.06
    chin = chin_point(rig) - joints[2]
    w, h = 0.5 * eye_distance, 0.12 * eye_distance
    return {
        "root": [_ring(1.6 * eye_distance, (0.0, 0.0, 0.0), "xz")],
        "neck": [_ring(1.1 * eye_distance, (0.0, 0.0, 0.0), "xz")],
        "jaw": [
            ([[0.0, 0.0, 0.0], chin.tolist()], [(0, 1)]),
            _ring(0.15 * eye_distance, chin, "xz"),
        ],
        "left_eye": [_ring(0.22 * eye_distance, (0.0, 0.0, 0.35 * eye_distance), "xy")],
        "right_eye": [_ring(0.22 * eye_distance, (0.0, 0.0, 0.35 * eye_distance), "xy")],
        EXPRESSION_BONE: [
            (
                [[-w, -h, 0.0], [w, -h, 0.0], [w, h, 0.0], [-w, h, 0.0]],  # a bar
                [(0, 1), (1, 2), (2, 3), (3, 0)],
            )
        ],
    }


def add_controls(arm_obj, rig, joints: np.ndarray, collection, name: str) -> bpy.types.Collection:
    """Custom shapes, colours and in-front drawing for the joints of ``arm_obj``; the widget
    objects go into a hidden collection ``<name>_widgets`` inside ``collection`` (returned)."""
    widgets = bpy.data.collections.new(f"{name}_widgets")
    collection.children.link(widgets)
    widgets.hide_viewport = widgets.hide_render = True
    arm_obj.show_in_front = True
    for joint, parts in widget_shapes(rig, joints).items():
        pb = arm_obj.pose.bones[joint]
        pb.custom_shape = _widget(f"WGT-{name}_{joint}", parts, widgets)
        pb.use_custom_shape_bone_size = False  # the shape in metres, not in bone lengths
        pb.bone.color.palette = COLOURS[joint]
        pb.color.palette = COLOURS[joint]
    return widgets


def add_eye_target(arm_obj, distance: float = 0.5):
    """An empty the eyes look at, ``distance`` in front of them (FLAME's +Z), a child of the rig's
    object, and a Damped Track on each eye's control towards it (their +Z, FLAME's gaze axis;
    the eyes then turn through the FLAME joints, and the correctives follow). Returns the empty;
    a second call moves nothing and returns the one there is."""
    from ..names import EYE_TARGET_SUFFIX
    from .animation import joint_bones

    bones = dict(zip(JOINT_NAMES, joint_bones(arm_obj)))
    eyes = [bones["left_eye"], bones["right_eye"]]
    target = bpy.data.objects.get(f"{arm_obj.name}{EYE_TARGET_SUFFIX}")
    if target is None:
        target = bpy.data.objects.new(f"{arm_obj.name}{EYE_TARGET_SUFFIX}", None)
        target.empty_display_type = "SPHERE"
        target.empty_display_size = 0.02
        for collection in arm_obj.users_collection:
            collection.objects.link(target)
        target.parent = arm_obj  # armature space is FLAME's frame: the location is FLAME's point
        middle = (np.array(eyes[0].bone.head_local) + np.array(eyes[1].bone.head_local)) / 2
        target.location = tuple(middle + np.array([0.0, 0.0, distance]))
    for pb in eyes:
        constraint = next(
            (c for c in pb.constraints if c.type == "DAMPED_TRACK" and c.target == target), None
        )
        if constraint is None:
            constraint = pb.constraints.new("DAMPED_TRACK")
            constraint.name = "diffhead eye target"
        constraint.target, constraint.track_axis = target, "TRACK_Z"
    return target


__all__ = [
    "add_controls",
    "add_eye_target",
    "chin_point",
    "widget_shapes",
    "COLOURS",
    "JOINT_NAMES",
]
