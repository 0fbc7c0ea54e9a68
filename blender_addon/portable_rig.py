"""The portable rig: what GLB and FBX carry of an imported avatar (bpy).

Engines drive a file without Blender's drivers, so an export works on a copy of the rig
(:func:`portable_copy`) stripped to what a file holds (:func:`strip_to_portable_rig`): the
mesh with one morph target per expression component and the pose correctives, a skin of the
five joints with identity rest rotations and rest translations ``J0_j - J0_parent``, and the
rig description (:func:`rig_description`: the joints' expression basis, ``docs/engines.md``)
that tells an engine how the expression moves the joints; a FLAME sequence becomes keyframes
on it (:func:`keyframe_portable_rig`). The user's objects are never changed: the copies are
removed and every name put back (:func:`restore`). ``export.py`` writes the files.
"""

from __future__ import annotations

import re

import bpy
import numpy as np

from .diffhead_formats.bundle import axis_angle_to_matrix
from .diffhead_formats.engine_rig import (
    NEGATIVE_SUFFIX,
    POSE_MORPH_SCALE,
    POSITIVE_SUFFIX,
    RIG_DESCRIPTION_VERSION,
    expression_morph_scales,
    joint_shifts,
    morph_description,
    pose_feature,
    signed_pair_weights,
)
from .export_context import set_mode
from .file_checks import ExportError
from .names import (
    BUNDLE_PROPERTY,
    EXPRESSION_KEY_PREFIX,
    EXPRESSION_KEY_SCALE_PROPERTY,
    EXPRESSION_PROPERTY,
    JOINT_NAMES,
    POSE_KEY_PREFIX,
    deform_bone,
    expression_key,
    is_driven_bone,
    joint_shift_piece_property,
    joint_shift_property,
    pose_key,
)
from .rig import drivers_math
from .rig.animation import (
    expression_names,
    expression_owner,
    fcurves_of,
    find_rig,
    get_expression,
    joint_bones,
    joint_name_of,
    write_keys,
)

__all__ = [
    "MAX_INFLUENCES",
    "MIN_INFLUENCE",
    "rig_description",
    "influence_warning",
    "strip_to_portable_rig",
    "keyframe_portable_rig",
    "portable_copy",
    "restore",
]

#: joints per vertex that Blender's glTF exporter keeps (the largest), and the weights it drops
MAX_INFLUENCES = 4
MIN_INFLUENCE = 1e-4


def _joint_expression_basis(arm_obj, num_expression: int) -> np.ndarray:
    """``(E, J, 3)`` the imported rig's joint-shift basis, read from the drivers that sum it
    (``rig.build._add_joint_offset_drivers``: terms ``c*e{k}``, written with 9 digits); joints
    without a shift driver do not move with the expression."""
    drivers = {
        fc.data_path: fc.driver
        for fc in (arm_obj.animation_data.drivers if arm_obj.animation_data else ())
    }
    term = re.compile(r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\*e(\d+)")
    basis = np.zeros((num_expression, len(JOINT_NAMES), 3))
    for j, joint in enumerate(JOINT_NAMES):
        for axis in range(3):
            piece = 0
            while (
                driver := drivers.get(f'["{joint_shift_piece_property(joint, axis, piece)}"]')
            ) is not None:
                for coefficient, k in term.findall(driver.expression):
                    if int(k) >= num_expression:
                        raise ExportError(
                            f"{arm_obj.name}: the driver of {joint}'s expression shift reads "
                            f"component {k}, the rig has {num_expression}"
                        )
                    basis[int(k), j, axis] += float(coefficient)
                piece += 1
    return basis


def rig_description(arm_obj, animation=None) -> dict:
    """The imported rig's :func:`.diffhead_formats.engine_rig.rig_description` (what an export
    carries), from the Blender data: the rest joints are the bones' heads (armature space is
    FLAME's frame), the basis the joint-shift drivers' coefficients; the morph scales reach as
    far as the export's ``animation (T, E')`` expression coefficients, if any
    (:func:`~.diffhead_formats.engine_rig.expression_morph_scales`)."""
    if find_rig(arm_obj) is None or EXPRESSION_PROPERTY not in expression_owner(arm_obj):
        raise ExportError(f"{arm_obj.name} is not a diffhead rig (no {EXPRESSION_PROPERTY})")
    try:
        bones = [
            pb.bone for pb in joint_bones(arm_obj)
        ]  # renamed bones too: FLAME's names in the file
    except ValueError as exc:
        raise ExportError(str(exc)) from None

    def joint_parent(bone) -> int:
        parent = bone.parent
        while parent is not None and joint_name_of(parent) is None:  # the helpers above the joints
            parent = parent.parent
        return JOINT_NAMES.index(joint_name_of(parent)) if parent is not None else -1

    E = len(get_expression(arm_obj))
    rest = np.array([bone.head_local for bone in bones], np.float64)
    scales = expression_morph_scales(E, animation)
    return {
        "version": RIG_DESCRIPTION_VERSION,
        "joints": list(JOINT_NAMES),
        "parents": [joint_parent(bone) for bone in bones],
        "rest_joints": [float(x) for x in rest.reshape(-1)],
        "expression_count": E,
        "joint_expression_basis": [
            float(x) for x in _joint_expression_basis(arm_obj, E).reshape(-1)
        ],
        **morph_description(EXPRESSION_KEY_PREFIX, POSE_KEY_PREFIX, scales),
        **({"expression_names": names[:E]} if (names := expression_names(arm_obj)) else {}),
    }


def influence_warning(
    mesh_obj,
    fmt: str,
    limit: int = MAX_INFLUENCES,
    floor: float = MIN_INFLUENCE,
    joint_names=JOINT_NAMES,
) -> str | None:
    """A warning when the skin of ``mesh_obj`` holds what ``fmt`` cannot carry, None otherwise.

    Blender's glTF exporter keeps a vertex's ``limit`` largest joint weights above ``floor`` and
    renormalises them; its FBX exporter keeps every weight, but engines' FBX importers commonly
    keep 4 (Unity's default). Says how many vertices lose influences and the largest weight lost."""
    joints = {
        g.index for g in mesh_obj.vertex_groups if g.name in joint_names
    }  # the joints' bones' names
    over = tiny = 0
    largest_over = largest_tiny = 0.0
    for vertex in mesh_obj.data.vertices:
        weights = sorted(
            (g.weight for g in vertex.groups if g.group in joints and g.weight > 0), reverse=True
        )
        if len(weights) > limit:
            over += 1
            largest_over = max(largest_over, weights[limit])
        small = [w for w in weights[:limit] if w <= floor]
        if small:
            tiny += 1
            largest_tiny = max(largest_tiny, small[0])
    problems = []
    if over:
        problems.append(
            f"{over:,} vertices have more than {limit} joint influences (the largest weight beyond the "
            f"{limit} largest: {largest_over:.3g}); "
            + (
                f"GLB keeps the {limit} largest"
                if fmt == "glb"
                else f"FBX keeps them, but engines' FBX importers commonly keep {limit}"
            )
        )
    if tiny and fmt == "glb":
        problems.append(
            f"{tiny:,} vertices have joint weights <= {floor:g} (the largest {largest_tiny:.3g}), which "
            "Blender's glTF exporter drops"
        )
    if not problems:
        return None
    return (
        f"{mesh_obj.name}: "
        + "; ".join(problems)
        + " (the rest is renormalised; the skin differs there)"
    )


def _bake_object_transform(arm_obj, mesh_obj) -> None:
    """The objects' world transforms moved into their data (bones, vertices, shape keys): both
    objects at the identity, the mesh where it was."""
    arm_obj.data.transform(arm_obj.matrix_world)
    mesh_obj.data.transform(mesh_obj.matrix_world, shape_keys=True)
    for obj in (arm_obj, mesh_obj):
        obj.matrix_world.identity()
    bpy.context.view_layer.update()


def _flame_joint_names(arm_obj) -> None:
    """The joints' bones under FLAME's names again (an animator may have renamed them; the
    vertex groups of the mesh it deforms follow): what engines and the rig description name."""
    bones = [pb.bone for pb in joint_bones(arm_obj)]
    if [b.name for b in bones] == list(JOINT_NAMES):
        return
    for k, bone in enumerate(bones):  # through unique names first: the user may have swapped two
        bone.name = f"diffhead_joint_{k}_renaming"
    for bone, name in zip(bones, JOINT_NAMES):
        taken = arm_obj.data.bones.get(name)
        if (
            taken is not None
        ):  # a bone of the user's has the name: it gives way in the export's copy
            taken.name = f"{name}.user"
        bone.name = name


def strip_to_portable_rig(
    arm_obj,
    mesh_obj,
    correctives: bool = True,
    bake_transform: bool = False,
    expression_scales=None,
) -> None:
    """Turn an imported rig into one without drivers, constraints or helper bones, at the neutral pose.

    Each of the avatar's shape keys becomes a signed pair of plain morph targets (value 0:
    ``NAME_pos`` and ``NAME_neg``, ``+-S`` times its direction, :func:`_signed_pairs`;
    ``expression_scales`` the expression components' ``S``, :data:`POSE_MORPH_SCALE` the
    correctives'), a key of the user's own stays as it is; the joints'
    helper parents and deform children are removed (their rest transforms are the identity, so
    nothing moves), the joints deform the mesh themselves (the vertex groups named after them); the
    joints get tails exactly along FLAME's +Y and roll 0, so that their rest orientation is
    FLAME's frame without rounding. ``bake_transform``: the objects' transforms go into the data
    (:func:`_bake_object_transform`).
    """
    # the copy's animation first: a copied object shares the user's action, and renaming its
    # bones below rewrites the F-curve paths of every action its object uses, so a renamed
    # joint's keys in the user's own action were renamed to FLAME's name and stopped moving
    # it (a GLB exported from such a scene, then an FBX of it, had the jaw at rest)
    arm_obj.animation_data_clear()
    mesh_obj.animation_data_clear()
    _flame_joint_names(arm_obj)
    key = mesh_obj.data.shape_keys
    if key is not None:
        # the drivers first: Object.shape_key_remove frees a driven key's driver without telling
        # the depsgraph, whose next evaluation then reads freed memory (docs/blender.md, "Scripting the rig");
        # animation_data_clear does tell it
        key.animation_data_clear()
        for block in list(key.key_blocks[1:]):
            if not correctives and block.name.startswith(POSE_KEY_PREFIX):
                mesh_obj.shape_key_remove(block)
        _signed_pairs(mesh_obj, expression_scales)
    # a skinned mesh must be a root node in glTF (its parent's transform would be ignored)
    world = mesh_obj.matrix_world.copy()
    mesh_obj.parent = None
    mesh_obj.matrix_world = world
    for pb in arm_obj.pose.bones:
        for constraint in list(
            pb.constraints
        ):  # an animator's gaze target: the animation carries its effect
            pb.constraints.remove(constraint)
        pb.location = (0.0, 0.0, 0.0)
        pb.scale = (1.0, 1.0, 1.0)
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
    for name in JOINT_NAMES:  # the deform bone's vertex group becomes its joint's
        group = mesh_obj.vertex_groups.get(deform_bone(name))
        if group is not None:
            group.name = name
            arm_obj.data.bones[name].use_deform = True
    # the rig's own properties (expression, its driven joint shifts) and the bundle's local path stay home
    for obj in (arm_obj, mesh_obj):
        for name in [
            k
            for k in obj.keys()
            if k in (EXPRESSION_PROPERTY, BUNDLE_PROPERTY, EXPRESSION_KEY_SCALE_PROPERTY)
            or k.startswith(joint_shift_property(""))
        ]:
            del obj[name]
    owner = expression_owner(arm_obj)
    controls = (
        {owner.name} if owner != arm_obj else set()
    )  # the expressions control: not a joint, not exported
    flame_up = np.array(arm_obj.matrix_world.to_3x3()) @ np.array(
        [0.0, 1.0, 0.0]
    )  # FLAME's +Y in armature space
    if bake_transform:
        _bake_object_transform(arm_obj, mesh_obj)
    else:
        flame_up = np.array([0.0, 1.0, 0.0])
    flame_up = np.round(flame_up)  # an axis: the avatar's objects turn by quarter turns
    set_mode(arm_obj, "EDIT")
    try:
        bones = arm_obj.data.edit_bones
        for helper in [b for b in bones if is_driven_bone(b.name) or b.name in controls]:
            for child in helper.children:
                child.parent = helper.parent
            bones.remove(helper)
        for bone in bones:
            bone.tail = bone.head + type(bone.head)(flame_up * bone.length)
            bone.roll = 0.0
    finally:
        set_mode(arm_obj, "OBJECT")


def _signed_pairs(mesh_obj, expression_scales) -> None:
    """Replace each ``Exp###`` / ``Pose##`` key by its signed pair ``NAME_pos`` (basis
    ``+ S d``) and ``NAME_neg`` (basis ``- S d``), ``d`` the key's own direction (the rig's
    ``Exp`` keys hold ``EXPRESSION_KEY_SCALE_PROPERTY`` times theirs), in the keys' order:
    every weight an engine sets is then in [0, 1] (``docs/engines.md``, Morph targets). Other
    keys (the user's own) stay plain targets at value 0."""
    key = mesh_obj.data.shape_keys
    held = float(mesh_obj.get(EXPRESSION_KEY_SCALE_PROPERTY, 1.0))
    basis = np.zeros(3 * len(mesh_obj.data.vertices), np.float32)
    key.key_blocks[0].data.foreach_get("co", basis)
    basis = basis.astype(np.float64)
    # the avatar's own keys; a key the user added keeps its name, value 0 and meaning
    blocks = [
        b
        for b in key.key_blocks[1:]
        if _number(b.name, EXPRESSION_KEY_PREFIX) is not None
        or _number(b.name, POSE_KEY_PREFIX) is not None
    ]
    for block in key.key_blocks[1:]:
        block.value = 0.0
    if expression_scales is None:  # the static default for every component the keys number
        numbers = [_number(b.name, EXPRESSION_KEY_PREFIX) for b in blocks]
        expression_scales = expression_morph_scales(
            1 + max((n for n in numbers if n is not None), default=-1)
        )
    directions, names = [], []
    for block in blocks:
        co = np.zeros(len(basis), np.float32)
        block.data.foreach_get("co", co)
        k = _number(block.name, EXPRESSION_KEY_PREFIX)
        if k is not None:
            directions.append((co - basis) / held * float(expression_scales[k]))
        else:
            directions.append((co - basis) * POSE_MORPH_SCALE)
        names.append(block.name)
    for block in blocks:  # undriven now (the caller cleared the drivers): removing them is safe
        mesh_obj.shape_key_remove(block)
    for name, direction in zip(names, directions):
        for suffix, sign in ((POSITIVE_SUFFIX, 1.0), (NEGATIVE_SUFFIX, -1.0)):
            block = mesh_obj.shape_key_add(name=name + suffix, from_mix=False)
            block.data.foreach_set("co", (basis + sign * direction).astype(np.float32))
            block.value = 0.0


def _number(name: str, prefix: str) -> int | None:
    """The component ``Exp012`` numbers (12), or None for another name."""
    rest = name[len(prefix) :]
    return int(rest) if name.startswith(prefix) and rest.isdigit() else None


#: the exported animation's first frame: time 0 in both files (FBX stores frame / fps, and
#: Blender's glTF exporter slides the range to 0), so that every engine plays the sequence's
#: first frame at 0 s. Blender's own importers then place it at frame 0 (glTF) and at frame 1
#: (FBX: its Animation Offset, 1 by default)
FIRST_FRAME = 0


def keyframe_portable_rig(arm_obj, mesh_obj, sequence, description: dict) -> None:
    """Keyframe a FlameSequence on a stripped rig, one frame per sequence frame from frame 0
    (:data:`FIRST_FRAME`: the files' one timeline rule, the sequence's first frame at time 0 in
    GLB and FBX alike; the caller restores the scene's range): joint rotations (FLAME's
    axis-angles) and translations (``(I - R) dJ`` over the rest: the bones' frames are
    FLAME's), the ``Exp###`` pairs' weights from the coefficients and the ``Pose##`` pairs'
    from vec(R - I), each in [0, 1] (``description``'s scales). The scene is left at the first
    frame: the file's default state."""
    scene = bpy.context.scene
    if mesh_obj.data.shape_keys is None:  # removed by the user since the import
        raise ExportError(
            f"{mesh_obj.name} has no shape keys: an animation drives its expression and corrective "
            "morph targets (re-import the avatar, or export without the sequence)"
        )
    keys = mesh_obj.data.shape_keys.key_blocks
    pairs = [k.name[: -len(POSITIVE_SUFFIX)] for k in keys if k.name.endswith(POSITIVE_SUFFIX)]
    expression_keys = sorted(n for n in pairs if n.startswith(EXPRESSION_KEY_PREFIX))
    pose_keys = sorted(n for n in pairs if n.startswith(POSE_KEY_PREFIX))
    # each key is driven by the coefficient its name numbers, not by its place in the list: a user
    # who deleted some keys must not get the others' weights shifted onto the wrong morph targets
    expected_pose = [pose_key(p) for p in range(len(pose_keys))]
    expected_expression = [expression_key(k) for k in range(len(expression_keys))]
    if pose_keys != expected_pose or expression_keys != expected_expression:
        missing = sorted(
            set(expected_expression + expected_pose) - set(expression_keys + pose_keys)
        )
        raise ExportError(
            f"{mesh_obj.name}: its shape keys are not the avatar's numbered set (missing "
            f"{', '.join(missing[:5]) or 'none'}{', ...' if len(missing) > 5 else ''}; "
            f"{len(expression_keys)} {EXPRESSION_KEY_PREFIX}### and {len(pose_keys)} "
            f"{POSE_KEY_PREFIX}## keys): an animation would drive the wrong morph targets; re-import "
            "the avatar"
        )
    if sequence.fps:
        scene.render.fps, scene.render.fps_base = max(1, round(sequence.fps)), 1.0
    T, E = len(sequence), min(len(expression_keys), sequence.expression.shape[1])
    basis = np.asarray(description["joint_expression_basis"], np.float64).reshape(
        -1, len(JOINT_NAMES), 3
    )
    expression = np.asarray(sequence.expression[:, :E], np.float64)
    pose = np.asarray(sequence.pose, np.float64).reshape(T, len(JOINT_NAMES), 3)
    R = axis_angle_to_matrix(pose)
    shifts = joint_shifts(basis, expression, R)  # (T, J, 3)
    features = pose_feature(R)  # (T, 36)
    quaternions = drivers_math.axis_angles_to_quaternions(pose)  # (T, J, 4)
    start = scene.frame_start = FIRST_FRAME
    frames = np.arange(T, dtype=np.float64) + start
    # one key per channel through the API creates the F-curves where Blender wants them (action,
    # slot, groups); then every channel's keys are written as arrays (thousands of frames in
    # seconds, where a keyframe_insert per frame and channel took a minute for 3,000 frames)
    for j, name in enumerate(JOINT_NAMES):
        pb = arm_obj.pose.bones[name]
        pb.rotation_quaternion, pb.location = quaternions[0, j], shifts[0, j]
        pb.keyframe_insert("rotation_quaternion", frame=start)
        pb.keyframe_insert("location", frame=start)
    # the signed pairs' weights, each in [0, 1] (the export's scales: rig_description's)
    scales = np.asarray(description["expression_morph_scales"], np.float64)[: len(expression_keys)]
    coefficients = np.zeros((T, len(expression_keys)))
    coefficients[:, :E] = expression
    values = np.concatenate(
        [
            signed_pair_weights(coefficients, scales),
            signed_pair_weights(features[:, : len(pose_keys)], POSE_MORPH_SCALE),
        ],
        axis=1,
    )
    names = [
        name + suffix
        for name in expression_keys + pose_keys
        for suffix in (POSITIVE_SUFFIX, NEGATIVE_SUFFIX)
    ]
    for k, name in enumerate(names):
        keys[name].value = float(values[0, k])
        keys[name].keyframe_insert("value", frame=start)
    bones, shapes = fcurves_of(arm_obj), fcurves_of(mesh_obj.data.shape_keys)
    channels = [
        (bones, f'pose.bones["{name}"].rotation_quaternion', c, quaternions[:, j, c])
        for j, name in enumerate(JOINT_NAMES)
        for c in range(4)
    ]
    channels += [
        (bones, f'pose.bones["{name}"].location', c, shifts[:, j, c])
        for j, name in enumerate(JOINT_NAMES)
        for c in range(3)
    ]
    channels += [
        (shapes, f'key_blocks["{name}"].value', 0, values[:, k]) for k, name in enumerate(names)
    ]
    wm = bpy.context.window_manager
    wm.progress_begin(0, len(channels))
    try:
        for n, (fcurves, path, index, curve) in enumerate(channels):
            write_keys(fcurves.find(path, index=index), frames, curve)
            wm.progress_update(n + 1)
    finally:
        wm.progress_end()
    scene.frame_end = start + T - 1
    scene.frame_set(start)


def portable_copy(
    arm_obj, mesh_obj, correctives: bool, bake_transform: bool = False, expression_scales=None
):
    """Copies of the rig and mesh under the originals' names, stripped for export
    (:func:`strip_to_portable_rig`); the originals are parked under temporary names (Blender
    gives a taken name a suffix instead) until :func:`_restore` puts everything back."""
    names = [(obj, obj.name, obj.data.name) for obj in (arm_obj, mesh_obj)]
    try:
        for obj, name, data_name in names:
            obj.name = f"{name}.diffhead_original"
            if _renamable(obj.data):  # linked data (a library override's) keeps its name: it is the
                obj.data.name = (
                    f"{data_name}.diffhead_original"  # library's, a local copy may share it
                )
    except BaseException:
        _put_names_back(names)
        raise
    copies = []
    try:
        for original in (arm_obj, mesh_obj):
            data = original.data.copy()  # first: a copy in `copies` never holds the user's data
            copy = original.copy()
            copy.data = data
            copies.append(copy)
            if copy.override_library is not None:  # a library override's copy is one too, and an
                copy.make_local(clear_liboverride=True)  # override cannot enter Edit Mode
        arm, mesh = copies
        for copy, (_, name, data_name) in zip(copies, names):
            copy.name, copy.data.name = name, data_name
        collection = bpy.context.scene.collection
        collection.objects.link(arm)
        collection.objects.link(mesh)
        mesh.parent = arm
        mesh.matrix_parent_inverse = mesh_obj.matrix_parent_inverse.copy()
        for modifier in mesh.modifiers:
            if modifier.type == "ARMATURE":
                modifier.object = arm
        strip_to_portable_rig(arm, mesh, correctives, bake_transform, expression_scales)
    except BaseException:  # the user's objects under their own names again, no copies left
        restore(copies, names)
        raise
    return arm, mesh, names


def restore(copies, names) -> None:
    for obj in copies:
        if obj.mode != "OBJECT":
            set_mode(obj, "OBJECT")
        owners = (obj, obj.data, getattr(obj.data, "shape_keys", None))
        for action in {
            o.animation_data.action
            for o in owners
            if o is not None and o.animation_data and o.animation_data.action
        }:
            bpy.data.actions.remove(action)  # the export's animation, not the user's
        data = obj.data
        bpy.data.objects.remove(obj)
        (bpy.data.armatures if isinstance(data, bpy.types.Armature) else bpy.data.meshes).remove(
            data
        )
    _put_names_back(names)


def _renamable(block) -> bool:
    """Whether a datablock's name may change: not a linked one's (read-only: a
    library-overridden character's armature and mesh data are linked)."""
    return block.library is None


def _put_names_back(names) -> None:
    for obj, name, data_name in names:
        if obj.name != name:
            obj.name = name
        if obj.data.name != data_name and _renamable(obj.data):
            obj.data.name = data_name


# -- writing and checking the files ------------------------------------------------------------
