"""Posing and animating an imported avatar: expression coefficients, bones, FLAME sequences."""

from __future__ import annotations

import numpy as np

from . import drivers_math
from ..names import EXPRESSION_PROPERTY, JOINT_NAMES


def find_rig(obj):
    """The diffhead armature of ``obj`` (itself, or the armature its mesh is parented to)."""
    if obj is None:
        return None
    if obj.type == "MESH" and obj.parent is not None:
        obj = obj.parent
    return obj if obj.type == "ARMATURE" and EXPRESSION_PROPERTY in obj else None


def avatar_mesh(rig):
    """The mesh of a diffhead armature (None if ``rig`` is None or has none)."""
    return next((c for c in rig.children if c.type == "MESH"), None) if rig is not None else None


def set_pose(rig, expression=None, pose=None) -> None:
    """Write FLAME coefficients ``(E',)`` and axis-angle pose ``(5, 3)`` into the rig."""
    if expression is not None:
        values = list(rig[EXPRESSION_PROPERTY])
        n = min(len(values), len(expression))
        values[:n] = [float(x) for x in expression[:n]]
        values[n:] = [0.0] * (len(values) - n)
        rig[EXPRESSION_PROPERTY] = values
    if pose is not None:
        for j, name in enumerate(JOINT_NAMES):
            rig.pose.bones[name].rotation_quaternion = drivers_math.axis_angle_to_quaternion(np.asarray(pose)[j])
    rig.update_tag()


def random_pose(rng: np.random.Generator, num_expression: int):
    """A plausible random face: the optimiser's built-in sampler's ranges (without torch)."""
    scale = np.where(np.arange(num_expression) < 10, 0.8, 0.3)
    expression = rng.normal(size=num_expression) * scale
    pose = np.zeros((5, 3))
    pose[1] = rng.normal(size=3) * 0.12
    pose[2, 0] = rng.uniform(0, 0.35)
    gaze = rng.normal(size=2) * 0.15
    pose[3, :2] = pose[4, :2] = gaze
    return expression, pose


def keyframe_sequence(rig, sequence, scene) -> str:
    """Keyframe a FlameSequence on the rig at the scene's frame rate; returns a report."""
    values = list(rig[EXPRESSION_PROPERTY])
    E, T = len(values), len(sequence.pose)
    fps_scene = scene.render.fps / scene.render.fps_base
    step = fps_scene / sequence.fps if sequence.fps else 1.0
    start = scene.frame_start
    for t in range(T):
        frame = start + t * step
        set_pose(rig, sequence.expression[t], sequence.pose[t].reshape(5, 3))
        rig.keyframe_insert(data_path=f'["{EXPRESSION_PROPERTY}"]', frame=frame)
        for name in JOINT_NAMES:
            rig.pose.bones[name].keyframe_insert("rotation_quaternion", frame=frame)
    scene.frame_end = max(scene.frame_end, int(round(start + (T - 1) * step)))
    given = sequence.expression.shape[1]
    note = ""
    if given > E:
        note = f"; the sequence has {given} expression components, the avatar {E}: the extra ones were dropped"
    elif given < E:
        note = f"; the sequence has {given} expression components, the avatar {E}: the rest are zero"
    return f"keyframed {T} frames from {sequence.source}" + note
