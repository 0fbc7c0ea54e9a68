"""Posing and animating an imported avatar: expression coefficients, bones, FLAME sequences."""

from __future__ import annotations

import numpy as np

from ..diffhead_formats.sequence import MAX_FRAMES, FlameSequence
from ..names import (
    EXPRESSION_PROPERTY,
    FORMAT_VERSION_PROPERTY,
    JOINT_NAMES,
    JOINT_PROPERTY,
    deform_bone,
    is_driven_bone,
)
from . import drivers_math


def find_rig(obj):
    """The diffhead armature of ``obj`` (itself, or the armature its mesh is parented to)."""
    if obj is None:
        return None
    if obj.type == "MESH" and obj.parent is not None:
        obj = obj.parent
    return (
        obj
        if obj.type == "ARMATURE" and (FORMAT_VERSION_PROPERTY in obj or EXPRESSION_PROPERTY in obj)
        else None
    )


def expression_owner(rig):
    """What holds the rig's expression coefficients: its expressions control bone (the pose bone
    with ``EXPRESSION_PROPERTY``, whatever it is called now), or the armature object on rigs
    imported before."""
    for pb in rig.pose.bones:
        if EXPRESSION_PROPERTY in pb:
            return pb
    return rig


def expression_path(rig) -> str:
    """The data path of the expression property from the rig object (drivers, F-curves)."""
    owner = expression_owner(rig)
    return (
        f'["{EXPRESSION_PROPERTY}"]'
        if owner == rig
        else owner.path_from_id(f'["{EXPRESSION_PROPERTY}"]')
    )


def get_expression(rig) -> list[float]:
    return list(expression_owner(rig)[EXPRESSION_PROPERTY])


def set_expression(rig, values) -> None:
    expression_owner(rig)[EXPRESSION_PROPERTY] = [float(x) for x in values]


def joint_bones(rig) -> list:
    """The rig's FLAME joints' pose bones in FLAME's order (:data:`JOINT_NAMES`), found by the
    joint each bone says it is (``JOINT_PROPERTY``), so that a renamed bone is still its joint;
    rigs imported before that property, by name. Raises ``ValueError`` naming a joint no bone is
    (a deleted bone)."""
    found = {}
    for pb in rig.pose.bones:
        joint = pb.bone.get(JOINT_PROPERTY)
        if joint in JOINT_NAMES:
            found.setdefault(joint, pb)
    for name in JOINT_NAMES:
        if (
            name not in found
            and name in rig.pose.bones
            and JOINT_PROPERTY not in rig.pose.bones[name].bone
        ):
            found[name] = rig.pose.bones[name]
    missing = [name for name in JOINT_NAMES if name not in found]
    if missing:
        raise ValueError(
            f"{rig.name}: no bone is FLAME's {', '.join(missing)} joint (deleted?): re-import the avatar"
        )
    return [found[name] for name in JOINT_NAMES]


def joint_name_of(bone) -> str | None:
    """The FLAME joint a ``Bone`` is (None for a helper or a bone of the user's)."""
    joint = bone.get(JOINT_PROPERTY)
    return (
        joint
        if joint in JOINT_NAMES
        else (bone.name if bone.name in JOINT_NAMES and joint is None else None)
    )


def skin_group_names(rig) -> list[str]:
    """The vertex groups of the rig's joints in FLAME's order: a joint's deform bone's where it
    has one (the joints the expression moves), else its own bone's."""
    return [
        deform_bone(name) if deform_bone(name) in rig.pose.bones else pb.name
        for name, pb in zip(JOINT_NAMES, joint_bones(rig))
    ]


def set_joint_rotation(pb, axis_angle) -> None:
    """Set a joint's rotation to a FLAME axis-angle in the bone's own rotation mode (Euler
    angles the nearest to the bone's current ones)."""
    prop, values = rotation_channels(
        pb.rotation_mode, [drivers_math.axis_angle_to_quaternion(axis_angle)], pb.rotation_euler
    )
    setattr(pb, prop, tuple(values[0]))


def joint_rotation(pb) -> np.ndarray:
    """A joint's rotation channels (whatever its mode) as a FLAME axis-angle ``(3,)``."""
    return drivers_math.quaternions_to_axis_angles(tuple(pb.matrix_basis.to_quaternion()))


def avatar_mesh(rig):
    """The mesh of a diffhead armature (None if ``rig`` is None or has none)."""
    return next((c for c in rig.children if c.type == "MESH"), None) if rig is not None else None


def followed_rigs(mesh_obj) -> set:
    """The armature objects the mesh's shape-key drivers read (the rig whose expression and
    pose move the face)."""
    keys = mesh_obj.data.shape_keys if mesh_obj is not None else None
    data = keys.animation_data if keys is not None else None
    if data is None:
        return set()
    return {
        target.id
        for fc in data.drivers
        for variable in fc.driver.variables
        for target in variable.targets
        if target.id is not None and getattr(target.id, "type", None) == "ARMATURE"
    }


def rest_size(rig) -> float:
    """The distance between the neck's and the jaw's joints in armature space (metres)."""
    bones = dict(zip(JOINT_NAMES, joint_bones(rig)))
    neck, jaw = (np.array(bones[name].bone.head_local) for name in ("neck", "jaw"))
    return float(np.linalg.norm(jaw - neck))


def rest_scale_warning(rig) -> str | None:
    """A rig whose rest was scaled since the import (Apply Scale on the armature): the joint-shift
    drivers still hold the import's metres, so an expression moves the joints by the old amounts
    and the face no longer follows FLAME's (1.3 mm at a moderate expression after x2). The line
    says so and how to scale it instead."""
    from ..names import REST_SIZE_PROPERTY

    stored = rig.get(REST_SIZE_PROPERTY) if rig is not None else None
    if not stored:
        return None  # imported before the property existed
    try:
        ratio = rest_size(rig) / float(stored)
    except ValueError:  # a joint's bone was deleted: the pose panel says so
        return None
    if abs(ratio - 1.0) < 1e-4:
        return None
    return (
        f"{rig.name}'s rest was scaled x{ratio:.3g} since the import (Apply Scale): its face's "
        "joint shifts are still the import's metres, so expressions move the jaw and neck by the "
        "old amounts; undo Apply Scale and scale the object instead, or re-import the avatar"
    )


def expression_names(rig) -> list[str] | None:
    """The rig's expression components' names (from its bundle: the stand-in's "jaw_open",
    "smile", ...), or None where the head model gave none (FLAME's PCA components)."""
    import json

    from ..names import EXPRESSION_NAMES_PROPERTY

    text = rig.get(EXPRESSION_NAMES_PROPERTY) if rig is not None else None
    try:
        names = json.loads(text) if isinstance(text, str) else None
    except ValueError:
        return None
    return names if isinstance(names, list) and all(isinstance(n, str) for n in names) else None


def playing_actions(obj) -> list:
    """The actions that move ``obj``: its active action and those of its unmuted NLA strips."""
    data = obj.animation_data if obj is not None else None
    if data is None:
        return []
    actions = [data.action] if data.action is not None else []
    for track in data.nla_tracks:
        if not track.mute:
            actions += [s.action for s in track.strips if s.action is not None]
    return list(dict.fromkeys(actions))


def _fcurve_collections(action) -> list:
    """``action``'s F-curve collections: every slot's channel bag (4.4+), or its own list."""
    layers = getattr(action, "layers", None)
    if layers:
        return [
            bag.fcurves
            for layer in layers
            for strip in layer.strips
            for bag in getattr(strip, "channelbags", ())
        ]
    return [action.fcurves]


def _driven_bone_of(fcurve) -> str | None:
    """The bone an F-curve keys when it is one of the rig's driven bones (MCH-, DEF-)."""
    path = fcurve.data_path
    if not path.startswith('pose.bones["'):
        return None
    name = path[len('pose.bones["') :].split('"]', 1)[0]
    return name if is_driven_bone(name) else None


def driven_bone_keys(rig) -> list:
    """Every F-curve of the rig's actions that keys one of its driven bones."""
    return [
        fc
        for action in playing_actions(rig)
        for fcurves in _fcurve_collections(action)
        for fc in fcurves
        if _driven_bone_of(fc) is not None
    ]


def driven_bone_keys_warning(rig) -> str | None:
    """Keys on the helper and deform bones (MCH-, DEF-), which Bake Action writes with Only
    Selected off: the drivers override them, so the face is right, but other tools and
    exporters of the action read them. The line says so and how to remove them."""
    keys = driven_bone_keys(rig)
    if not keys:
        return None
    bones = sorted({_driven_bone_of(fc) for fc in keys})
    return (
        f"{rig.name}'s animation keys {len(bones)} driven bones ({', '.join(bones[:3])}"
        f"{', ...' if len(bones) > 3 else ''}; Bake Action with Only Selected off does this): "
        "their drivers override the keys, but other tools read them; Remove Driven-Bone Keys "
        "deletes them"
    )


def remove_driven_bone_keys(rig) -> int:
    """Delete the F-curves that key the rig's driven bones (:func:`driven_bone_keys`); returns
    how many. The face does not change: the drivers set those bones at every frame."""
    removed = 0
    for action in playing_actions(rig):
        for fcurves in _fcurve_collections(action):
            doomed = [fc for fc in fcurves if _driven_bone_of(fc) is not None]
            for fcurve in doomed:
                fcurves.remove(fcurve)
            removed += len(doomed)
    return removed


def linked_duplicate_warning(rig) -> str | None:
    """A rig whose mesh data is shared with another avatar (a linked duplicate, Alt+D) and whose
    face follows the other rig: the drivers live on the shared mesh's shape keys, so they read
    one rig for every copy. The line says so and how to make an avatar of its own (Shift+D)."""
    mesh = avatar_mesh(rig)
    if mesh is None or mesh.data.users < 2:
        return None
    others = sorted(r.name for r in followed_rigs(mesh) if r != rig)
    if not others:
        return None
    return (
        f"{mesh.name} shares its mesh with another object (a linked duplicate, Alt+D): its "
        f"expression and pose correctives follow the rig {', '.join(others)}, not {rig.name}; "
        "duplicate with Shift+D for an avatar of its own"
    )


def set_pose(rig, expression=None, pose=None) -> None:
    """Write FLAME coefficients ``(E',)`` and axis-angle pose ``(5, 3)`` into the rig."""
    if expression is not None:
        values = get_expression(rig)
        n = min(len(values), len(expression))
        values[:n] = [float(x) for x in expression[:n]]
        values[n:] = [0.0] * (len(values) - n)
        set_expression(rig, values)
    if pose is not None:
        for j, pb in enumerate(joint_bones(rig)):
            set_joint_rotation(pb, np.asarray(pose)[j])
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


def resample(sequence, fps_scene: float) -> tuple[np.ndarray, np.ndarray]:
    """The sequence on the scene's whole frames: ``(expression (K, E), quaternions (K, 5, 4))``.

    Scene frame ``k`` is at ``k / fps_scene`` s, between samples ``floor(u)`` and ``floor(u) + 1``
    of the sequence (``u = k * fps / fps_scene``): the expression is interpolated linearly, each
    joint's rotation by slerp. ``K`` covers the sequence's duration (its last sample at most
    one scene frame after frame ``K - 1``). A sequence without ``fps`` is one sample a frame.
    The quaternions keep one sign from frame to frame, so the keys interpolate the short way."""
    expression = np.asarray(sequence.expression, np.float64)
    T = len(expression)
    rate = sequence.fps / fps_scene if sequence.fps else 1.0  # samples per scene frame
    K = int(np.floor((T - 1) / rate + 1e-6)) + 1
    if K > MAX_FRAMES:
        raise ValueError(
            f"{sequence.source}: {T} frames at {sequence.fps:g} fps are {K} frames at the scene's "
            f"{fps_scene:g} fps, more than the {MAX_FRAMES} a sequence may have"
        )
    u = np.arange(K) * rate
    i0 = np.minimum(np.floor(u + 1e-9).astype(np.int64), T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = np.clip(u - i0, 0.0, 1.0)
    expression_k = expression[i0] * (1 - w)[:, None] + expression[i1] * w[:, None]
    q = drivers_math.axis_angles_to_quaternions(
        np.asarray(sequence.pose, np.float64).reshape(T, 5, 3)
    )
    q0, q1 = q[i0], q[i1]
    dot = np.einsum("kjc,kjc->kj", q0, q1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    small = theta < 1e-6
    sin = np.where(small, 1.0, np.sin(theta))
    wk = w[:, None]
    a = np.where(small, 1 - wk, np.sin((1 - wk) * theta) / sin)
    b = np.where(small, wk, np.sin(wk * theta) / sin)
    quaternions = a[..., None] * q0 + b[..., None] * q1
    quaternions /= np.linalg.norm(quaternions, axis=-1, keepdims=True)
    flips = (
        np.einsum("kjc,kjc->kj", quaternions[1:], quaternions[:-1]) < 0
    )  # one sign along the frames
    sign = np.concatenate([np.ones((1, 5)), np.cumprod(np.where(flips, -1.0, 1.0), axis=0)])
    return expression_k, quaternions * sign[..., None]


def fcurves_of(owner):
    """The F-curves of ``owner``'s action (4.4+ keeps them in the action slot's channel bag)."""
    data = owner.animation_data
    try:
        from bpy_extras.anim_utils import action_get_channelbag_for_slot
    except ImportError:  # Blender 4.2, 4.3
        return data.action.fcurves
    bag = action_get_channelbag_for_slot(data.action, data.action_slot)
    return bag.fcurves if bag is not None else data.action.fcurves


def write_keys(fcurve, frames: np.ndarray, values: np.ndarray) -> None:
    """Linear keys at ``frames``, replacing the F-curve's keys in their range, keeping the others."""
    n = len(fcurve.keyframe_points)
    old = np.zeros(2 * n)
    fcurve.keyframe_points.foreach_get("co", old)
    old = old.reshape(-1, 2)
    keep = (old[:, 0] < frames[0] - 0.5) | (old[:, 0] > frames[-1] + 0.5)
    kept_ipo = np.zeros(n, np.int32)
    fcurve.keyframe_points.foreach_get("interpolation", kept_ipo)
    co = np.concatenate([old[keep], np.stack([frames, values], 1)])
    ipo = np.concatenate([kept_ipo[keep], np.full(len(frames), LINEAR, np.int32)])
    order = np.argsort(co[:, 0], kind="stable")
    fcurve.keyframe_points.clear()
    fcurve.keyframe_points.add(len(co))
    fcurve.keyframe_points.foreach_set("co", co[order].ravel())
    fcurve.keyframe_points.foreach_set("interpolation", ipo[order])
    fcurve.update()


def rotation_property(mode: str) -> str:
    """The pose bone property that holds a rotation in ``mode`` (the one keyframes hold)."""
    return {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}.get(
        mode, "rotation_euler"
    )


def rotation_channels(
    mode: str, quaternions, euler_start=(0.0, 0.0, 0.0)
) -> tuple[str, np.ndarray]:
    """Rotations ``(K, 4)`` as the channels of rotation mode ``mode``: ``(property, (K, C)
    values)``: the quaternions themselves, axis-angles ``(angle, x, y, z)``, or Euler angles of
    that order, each the nearest to the one before (from ``euler_start``: no 360-degree jumps)."""
    from mathutils import Euler, Quaternion

    prop = rotation_property(mode)
    if mode == "QUATERNION":
        return prop, np.asarray(quaternions, np.float64)
    if mode == "AXIS_ANGLE":
        values = []
        for q in quaternions:
            axis, angle = Quaternion(q).to_axis_angle()
            values.append((angle, *axis))
        return prop, np.array(values)
    values, last = [], Euler(tuple(euler_start), mode)
    for q in quaternions:
        last = Quaternion(q).to_euler(mode, last)
        values.append(tuple(last))
    return prop, np.array(values)


LINEAR = 1  # the "LINEAR" item of a keyframe's interpolation, as foreach_set takes it
PROGRESS_EVERY = 20  # F-curves between two progress lines in background mode


#: the F-curve group of the expression coefficients (the joints' channels are grouped by bone)
EXPRESSION_GROUP = "Expression"
#: the muted NLA track an active action is kept on when a clip replaces it (Blender's own name)
STASH_TRACK = "[Action Stash]"


def clip_name(sequence) -> str:
    """A clip's Action name: its file's name without the extension."""
    return sequence.name or "FLAME sequence"


def keyframe_sequence(rig, sequence, scene, window_manager=None, as_strip: bool = False) -> str:
    """Keyframe a FlameSequence on the rig as an Action of its own, named after its file, on the
    scene's whole frames from the current frame (:func:`resample`: linear expression, slerped
    joints); returns a report.

    The clip becomes the rig's active action; the one it replaces is kept on a muted NLA track
    (``[Action Stash]``, as Blender's Action Editor does). With ``as_strip`` it goes onto an NLA
    track of its own instead, as a strip at the current frame, and the active action stays: so
    clips stack up on the NLA without replacing other keys. One key per frame and channel,
    written as arrays (``keyframe_points.foreach_set``: 20,000 frames in seconds). Progress goes
    to ``window_manager`` (the status bar's progress), and in background mode one line every
    :data:`PROGRESS_EVERY` channels for long sequences."""
    import bpy

    values = get_expression(rig)
    E, T = len(values), len(sequence.pose)
    fps_scene = scene.render.fps / scene.render.fps_base
    expression, quaternions = resample(sequence, fps_scene)
    K = len(expression)
    start = scene.frame_current
    frames = np.arange(K, dtype=np.float64) + start
    E_given = expression.shape[1]
    expression = np.concatenate([expression[:, :E], np.zeros((K, max(E - E_given, 0)))], 1)
    data = rig.animation_data_create()
    previous = data.action
    action = bpy.data.actions.new(clip_name(sequence))
    data.action = action
    # one key each through the API creates the F-curves in the right place (action, slot, groups)
    set_expression(rig, expression[0])
    owner = expression_owner(rig)
    owner.keyframe_insert(
        data_path=f'["{EXPRESSION_PROPERTY}"]',
        frame=start,
        group=EXPRESSION_GROUP if owner == rig else owner.name,
    )
    bones = joint_bones(rig)
    rotations = [
        rotation_channels(pb.rotation_mode, quaternions[:, j]) for j, pb in enumerate(bones)
    ]
    for pb, (prop, values) in zip(bones, rotations):  # each joint keyed in its own rotation mode
        setattr(pb, prop, tuple(values[0]))
        pb.keyframe_insert(prop, frame=start)
    fcurves = fcurves_of(rig)
    channels = [(expression_path(rig), k, expression[:, k]) for k in range(E)]
    channels += [
        (pb.path_from_id(prop), c, values[:, c])
        for pb, (prop, values) in zip(bones, rotations)
        for c in range(values.shape[1])
    ]
    verbose = bpy.app.background and K * len(channels) >= 200_000
    if window_manager is not None:
        window_manager.progress_begin(0, len(channels))
    try:
        for n, (path, index, curve) in enumerate(channels):
            write_keys(fcurves.find(path, index=index), frames, curve)
            if window_manager is not None:
                window_manager.progress_update(n + 1)
            if verbose and ((n + 1) % PROGRESS_EVERY == 0 or n + 1 == len(channels)):
                print(
                    f"diffhead: keyed {n + 1} of {len(channels)} channels ({K} frames)", flush=True
                )
    finally:
        if window_manager is not None:
            window_manager.progress_end()
    if as_strip:
        track = data.nla_tracks.new()
        track.name = action.name
        strip = track.strips.new(action.name, int(start), action)
        strip.extrapolation = (
            "NOTHING"  # a clip acts over its own frames (a first strip would hold over all)
        )
        data.action = previous
        where = f"on the NLA track '{track.name}'"
    else:
        if previous is not None:
            stash = data.nla_tracks.get(STASH_TRACK) or data.nla_tracks.new()
            stash.name, stash.mute = STASH_TRACK, True
            stash.strips.new(previous.name, int(previous.frame_range[0]), previous)
        where = "as the active action" + (
            f" (the previous one, '{previous.name}', kept on '{STASH_TRACK}')"
            if previous is not None
            else ""
        )
    scene.frame_end = max(scene.frame_end, start + K - 1)
    scene.frame_set(scene.frame_current)
    note = ""
    if E_given > E:
        note = f"; the sequence has {E_given} expression components, the avatar {E}: the extra ones were dropped"
    elif E_given < E:
        note = (
            f"; the sequence has {E_given} expression components, the avatar {E}: the rest are zero"
        )
    if sequence.fps and abs(sequence.fps - fps_scene) > 1e-9:
        note += f"; resampled from {sequence.fps:g} fps to the scene's {fps_scene:g} fps"
    return (
        f"keyframed {T} samples as {K} frames from frame {start} from {sequence.source}: Action '{action.name}' "
        f"{where}" + note
    )


def _fcurve_path(rig, frames: np.ndarray):
    """``(expression (K, E), quaternions (K, 5, 4))`` read off the rig's active action by
    evaluating its F-curves (a channel without one keeps its current value); None when
    something else moves the channels (NLA strips, drivers, non-quaternion bones), which only
    a scene evaluation sees."""
    data = rig.animation_data
    if data is not None and (any(not t.mute for t in data.nla_tracks) or data.drivers):
        return None
    bones = joint_bones(rig)
    if any(
        pb.rotation_mode != "QUATERNION"
        or any(c.enabled and c.influence > 0 for c in pb.constraints)
        for pb in bones
    ):
        return None
    fcurves = fcurves_of(rig) if data is not None and data.action is not None else None

    def channel(path: str, index: int, current: float) -> np.ndarray:
        fc = fcurves.find(path, index=index) if fcurves is not None else None
        if fc is None or fc.mute:
            return np.full(len(frames), current)
        return np.array([fc.evaluate(float(f)) for f in frames])

    values = get_expression(rig)
    expression = np.stack([channel(expression_path(rig), k, v) for k, v in enumerate(values)], 1)
    quaternions = np.stack(
        [
            np.stack(
                [
                    channel(pb.path_from_id("rotation_quaternion"), c, pb.rotation_quaternion[c])
                    for c in range(4)
                ],
                1,
            )
            for pb in bones
        ],
        1,
    )
    return expression, quaternions


def _scene_path(rig, scene, frames: np.ndarray):
    """The same by evaluating the scene at every frame (NLA, drivers, Euler bones, the joints'
    constraints: whatever Blender animates); each joint's rotation is its evaluated local
    rotation, constraints included (the channels alone would miss a gaze target's 18
    degrees). The current frame is restored."""
    import bpy

    current = scene.frame_current, scene.frame_subframe
    names = [pb.name for pb in joint_bones(rig)]
    expression, quaternions = [], []
    try:
        for f in frames:
            scene.frame_set(int(f))
            expression.append(get_expression(rig))
            evaluated = rig.evaluated_get(bpy.context.evaluated_depsgraph_get())
            quaternions.append(
                [
                    tuple(
                        evaluated.convert_space(
                            pose_bone=evaluated.pose.bones[n],
                            matrix=evaluated.pose.bones[n].matrix,
                            from_space="POSE",
                            to_space="LOCAL",
                        ).to_quaternion()
                    )
                    for n in names
                ]
            )
    finally:
        scene.frame_set(current[0], subframe=current[1])
    return np.array(expression, np.float64), np.array(quaternions, np.float64)


def sample_sequence(
    rig, scene, frame_start: int | None = None, frame_end: int | None = None
) -> tuple[FlameSequence, str]:
    """The rig's animation as a FLAME sequence, the way back of :func:`keyframe_sequence`:
    per whole scene frame in ``[frame_start, frame_end]`` (default: the scene's range) the
    expression coefficients ``(T, E)`` and the five joints' rotations as axis-angles ``(T, 15)``,
    ``fps`` the scene's. Returns ``(sequence, how)``: the F-curves of the active action are
    evaluated directly, anything else (NLA, drivers, Euler bones, constraints) by stepping the scene."""
    start = scene.frame_start if frame_start is None else int(frame_start)
    end = scene.frame_end if frame_end is None else int(frame_end)
    if end < start:
        raise ValueError(f"the frame range {start}..{end} is empty")
    if end - start + 1 > MAX_FRAMES:
        raise ValueError(
            f"frames {start}..{end} are {end - start + 1}, more than the {MAX_FRAMES} a sequence may have"
        )
    frames = np.arange(start, end + 1, dtype=np.float64)
    read = _fcurve_path(rig, frames)
    how = "the active action's F-curves"
    if read is None:
        read, how = _scene_path(rig, scene, frames), "the evaluated scene"
    expression, quaternions = read
    pose = drivers_math.quaternions_to_axis_angles(quaternions).reshape(len(frames), 15)
    fps = scene.render.fps / scene.render.fps_base
    data = rig.animation_data
    name = (
        data.action.name if data is not None and data.action is not None else scene.name
    )  # the clip's name
    return FlameSequence(
        expression.astype(np.float32), pose.astype(np.float32), "", fps, name=name
    ), how
