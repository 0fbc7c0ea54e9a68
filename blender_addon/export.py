"""Exports of an imported avatar for other tools: GLB and FBX (rigged, morph targets), OBJ (static).

Blender's own exporters write the files; this module prepares what they see and reads every
file back before it takes its final name.

- **GLB / FBX**: a copy of the rig that engines drive without Blender's drivers: the mesh with
  UVs and its texture, one morph target per expression component ``Exp000``..., the pose
  correctives ``Pose00``... (FLAME's ``posedirs``, one per entry of ``R - I`` of the neck, jaw
  and eyes), and a skin with the five joints ``root neck jaw left_eye right_eye``. Every joint's
  rest rotation is the identity and its rest translation ``J0_j - J0_parent`` (the neutral
  joints), so one rule drives every joint, the root included: rotation = the quaternion of
  FLAME's axis-angle, translation = ``(J0_j - J0_parent) + (I - R_j) dJ_j(expression)``, the
  second term being how FLAME's expression moves its joints. The per-joint expression basis of
  ``dJ`` travels in the file (:data:`~.names.RIG_DESCRIPTION_PROPERTY`: glTF ``extras`` of the
  armature node, an FBX custom property holding JSON); ``docs/engines.md`` gives the formula.
  A static file's default state is the neutral face at rest.
- With a FLAME sequence, GLB and FBX also carry it as one animation: per frame the five joints'
  rotations and translations (by the formula above) and every morph weight (expression, and
  the correctives' ``R - I`` entries), so an engine that plays the clip reproduces FLAME
  exactly with no FLAME code. The file's default state is frame 0 (weights and bones).
- **OBJ / MTL**: the posed mesh at one expression and pose (the full rig evaluated), with
  the texture copied beside it.

Coordinates: the files hold FLAME's own frame (metres, +Y up, face towards +Z). For glTF the
copy's object rotation (Blender's +Z up) is baked into its data, so that the armature and
mesh nodes are the identity after the exporter's +Y-up conversion; FBX's exporter applies the
axis conversion to the objects, so there the copy keeps the avatar's layout (and the file's
unit is the metre, so that no unit scale sits on the nodes). Skin weights a file cannot carry
are reported (:func:`influence_warning`): Blender's glTF exporter keeps 4 per vertex, above 1e-4.

Exports run in a context of their own (active object, selection, Object Mode), so a call
under ``context.temp_override``, from a timer or with the mesh in Edit Mode exports the avatar,
and every file is read back for its content (mesh, joints, morph targets, animation) before it
is kept: an exporter that wrote something else is an :class:`ExportError`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import shutil
import tempfile
from pathlib import Path

import bpy
import numpy as np

from .diffhead_formats.bundle import axis_angle_to_matrix
from .diffhead_formats.engine_rig import RIG_DESCRIPTION_VERSION, joint_shifts, pose_feature
from .file_checks import (ExportError, Expected, fbx_summary, nonempty, referenced, verify_fbx, verify_glb, verify_mtl,
                          verify_obj, verify_png)
from .names import (BUNDLE_PROPERTY, EXPRESSION_KEY_PREFIX, EXPRESSION_KEY_SCALE_PROPERTY, EXPRESSION_PROPERTY,
                    JOINT_NAMES, POSE_KEY_PREFIX, RIG_DESCRIPTION_PROPERTY, deform_bone, expression_key,
                    is_driven_bone, joint_shift_piece_property, joint_shift_property, pose_key)
from .rig import drivers_math
from .rig.animation import (expression_owner, fcurves_of, find_rig, get_expression, joint_bones, joint_name_of,
                             skin_group_names, write_keys)

__all__ = ["FORMATS", "MAX_INFLUENCES", "MIN_INFLUENCE", "ExportError", "ExportResult", "export_target",
           "check_replaceable", "exporter_failure", "strip_to_portable_rig",
           "rig_description", "influence_warning", "export_avatar", "fbx_summary"]

FORMATS = ("glb", "fbx", "obj")
#: joints per vertex that Blender's glTF exporter keeps (the largest), and the weights it drops
MAX_INFLUENCES = 4
MIN_INFLUENCE = 1e-4


@dataclasses.dataclass(frozen=True)
class ExportResult:
    """What an export wrote: ``path``, and ``warnings`` about what the file could not carry."""

    path: Path
    warnings: tuple[str, ...] = ()

    def __fspath__(self) -> str:
        return str(self.path)


def export_target(filepath: str | Path, fmt: str, avatar_name: str) -> Path:
    """The file an export of ``fmt`` writes for ``filepath``.

    A folder (an existing one, or a path ending in a separator) gets ``<avatar_name>.<fmt>``,
    the whole name kept (``a_zombie.001`` -> ``a_zombie.001.glb``: a second avatar never takes
    the first one's file). A file name keeps its stem: another export format's extension is
    replaced (``head.fbx`` -> ``head.glb``), any other suffix is part of the name
    (``take.001`` -> ``take.001.glb``)."""
    text = str(filepath)
    path = Path(text)
    if text.endswith(("/", "\\")) or path.is_dir():
        return path / f"{avatar_name}.{fmt}"
    if path.suffix.lower() in {f".{f}" for f in FORMATS}:
        return path.with_suffix(f".{fmt}")
    return path.with_name(f"{path.name}.{fmt}")


def check_replaceable(path: str | Path, overwrite: bool, allow: str) -> None:
    """The one rule for a file the add-on writes under a name the user gave (the panel's
    exports, ``blender_addon.batch``'s exports, .blend and render): whatever is at ``path`` (a
    file, or a link, even a dangling one) is replaced only with ``overwrite``, and a folder
    never is. ``allow`` says how to allow it (``"turn on Overwrite"``, ``"give --overwrite"``).
    Raises ``FileExistsError`` (one line, naming ``path``); checked before anything is read or
    written, so a refusal changes nothing."""
    path = Path(path)
    if path.is_dir():
        raise FileExistsError(f"{path} is a folder: name the file to write")
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise FileExistsError(f"{path} exists: not replaced ({allow}, or choose another name)")


def exporter_failure(report: str) -> str:
    """The line that says why one of Blender's exporters failed, out of the ``RuntimeError``
    text ``bpy.ops`` raises for it: for a Python exporter that text is the whole traceback
    (``Error: Python: Traceback ...``, ``OSError: [Errno 28] No space left on device``,
    ``Location: .../ops.py:109``), whose last exception line is the reason; a one-line report
    (``Error: Cannot open file ...``) is kept, less its ``Error:``."""
    lines = [l.rstrip() for l in report.strip().splitlines() if l.strip()]
    exception = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)(: .*)?$")
    reasons = [l for l in lines if exception.match(l) and not l.startswith("Error: Python:")]
    if reasons:
        return reasons[-1]
    first = lines[0] if lines else "no reason given"
    return first[len("Error: "):] if first.startswith("Error: ") else first


# -- the context an export runs in --------------------------------------------------------------
def _select_only(objects) -> None:
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]


def _acting_on(objects):
    """A context whose active object is ``objects[0]`` and whose selection is ``objects``,
    whatever the caller's (an operator under ``context.temp_override``, a timer, a script):
    ``mode_set`` and the exporters read the context's members, the glTF exporter the view
    layer's selection, so both are set."""
    objects = list(objects)
    _select_only(objects)
    return bpy.context.temp_override(active_object=objects[0], object=objects[0], selected_objects=objects,
                                     selected_editable_objects=objects, editable_objects=objects)


def _set_mode(obj, mode: str) -> None:
    if obj.mode != mode:
        with _acting_on([obj]):
            bpy.ops.object.mode_set(mode=mode)
        if obj.mode != mode:
            raise ExportError(f"{obj.name} could not be set to {mode.title()} Mode for the export")


@contextlib.contextmanager
def _in_object_mode(objects):
    """The avatar's objects in Object Mode (Edit Mode's changes written to the data, which the
    copies are made of), their modes and the view layer's selection back afterwards."""
    view_layer = bpy.context.view_layer
    active, selected = view_layer.objects.active, [o for o in view_layer.objects if o.select_get()]
    modes = {obj: obj.mode for obj in objects}
    try:
        for obj in objects:
            _set_mode(obj, "OBJECT")
        yield
    finally:
        for obj, mode in modes.items():
            if mode != "OBJECT" and obj.name in view_layer.objects:
                try:
                    _set_mode(obj, mode)
                except (RuntimeError, ExportError):
                    pass  # the export's outcome stands; the object stays in Object Mode
        for o in view_layer.objects:
            o.select_set(o in selected)
        view_layer.objects.active = active


# -- the portable rig ---------------------------------------------------------------------------
def _joint_expression_basis(arm_obj, num_expression: int) -> np.ndarray:
    """``(E, J, 3)`` the imported rig's joint-shift basis, read from the drivers that sum it
    (``rig.build._add_joint_offset_drivers``: terms ``c*e{k}``, written with 9 digits); joints
    without a shift driver do not move with the expression."""
    drivers = {fc.data_path: fc.driver for fc in (arm_obj.animation_data.drivers if arm_obj.animation_data else ())}
    term = re.compile(r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\*e(\d+)")
    basis = np.zeros((num_expression, len(JOINT_NAMES), 3))
    for j, joint in enumerate(JOINT_NAMES):
        for axis in range(3):
            piece = 0
            while (driver := drivers.get(f'["{joint_shift_piece_property(joint, axis, piece)}"]')) is not None:
                for coefficient, k in term.findall(driver.expression):
                    if int(k) >= num_expression:
                        raise ExportError(f"{arm_obj.name}: the driver of {joint}'s expression shift reads "
                                          f"component {k}, the rig has {num_expression}")
                    basis[int(k), j, axis] += float(coefficient)
                piece += 1
    return basis


def rig_description(arm_obj) -> dict:
    """The imported rig's :func:`.diffhead_formats.engine_rig.rig_description` (what an export
    carries), from the Blender data: the rest joints are the bones' heads (armature space is
    FLAME's frame), the basis the joint-shift drivers' coefficients."""
    if find_rig(arm_obj) is None or EXPRESSION_PROPERTY not in expression_owner(arm_obj):
        raise ExportError(f"{arm_obj.name} is not a diffhead rig (no {EXPRESSION_PROPERTY})")
    try:
        bones = [pb.bone for pb in joint_bones(arm_obj)]  # renamed bones too: FLAME's names in the file
    except ValueError as exc:
        raise ExportError(str(exc)) from None

    def joint_parent(bone) -> int:
        parent = bone.parent
        while parent is not None and joint_name_of(parent) is None:  # the helpers above the joints
            parent = parent.parent
        return JOINT_NAMES.index(joint_name_of(parent)) if parent is not None else -1

    E = len(get_expression(arm_obj))
    rest = np.array([bone.head_local for bone in bones], np.float64)
    return {
        "version": RIG_DESCRIPTION_VERSION,
        "joints": list(JOINT_NAMES),
        "parents": [joint_parent(bone) for bone in bones],
        "rest_joints": [float(x) for x in rest.reshape(-1)],
        "expression_count": E,
        "joint_expression_basis": [float(x) for x in _joint_expression_basis(arm_obj, E).reshape(-1)],
        "expression_morph_prefix": EXPRESSION_KEY_PREFIX,
        "pose_morph_prefix": POSE_KEY_PREFIX,
    }


def influence_warning(mesh_obj, fmt: str, limit: int = MAX_INFLUENCES, floor: float = MIN_INFLUENCE,
                      joint_names=JOINT_NAMES) -> str | None:
    """A warning when the skin of ``mesh_obj`` holds what ``fmt`` cannot carry, None otherwise.

    Blender's glTF exporter keeps a vertex's ``limit`` largest joint weights above ``floor`` and
    renormalises them; its FBX exporter keeps every weight, but engines' FBX importers commonly
    keep 4 (Unity's default). Says how many vertices lose influences and the largest weight lost."""
    joints = {g.index for g in mesh_obj.vertex_groups if g.name in joint_names}  # the joints' bones' names
    over = tiny = 0
    largest_over = largest_tiny = 0.0
    for vertex in mesh_obj.data.vertices:
        weights = sorted((g.weight for g in vertex.groups if g.group in joints and g.weight > 0), reverse=True)
        if len(weights) > limit:
            over += 1
            largest_over = max(largest_over, weights[limit])
        small = [w for w in weights[:limit] if w <= floor]
        if small:
            tiny += 1
            largest_tiny = max(largest_tiny, small[0])
    problems = []
    if over:
        problems.append(f"{over:,} vertices have more than {limit} joint influences (the largest weight beyond the "
                        f"{limit} largest: {largest_over:.3g}); "
                        + (f"GLB keeps the {limit} largest" if fmt == "glb"
                           else f"FBX keeps them, but engines' FBX importers commonly keep {limit}"))
    if tiny and fmt == "glb":
        problems.append(f"{tiny:,} vertices have joint weights <= {floor:g} (the largest {largest_tiny:.3g}), which "
                        "Blender's glTF exporter drops")
    if not problems:
        return None
    return f"{mesh_obj.name}: " + "; ".join(problems) + " (the rest is renormalised; the skin differs there)"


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
        if taken is not None:  # a bone of the user's has the name: it gives way in the export's copy
            taken.name = f"{name}.user"
        bone.name = name


def strip_to_portable_rig(arm_obj, mesh_obj, correctives: bool = True, bake_transform: bool = False) -> None:
    """Turn an imported rig into one without drivers, constraints or helper bones, at the neutral pose.

    The shape keys keep their names and become plain morph targets (value 0); the joints'
    helper parents and deform children are removed (their rest transforms are the identity, so
    nothing moves), the joints deform the mesh themselves (the vertex groups named after them); the
    joints get tails exactly along FLAME's +Y and roll 0, so that their rest orientation is
    FLAME's frame without rounding. ``bake_transform``: the objects' transforms go into the data
    (:func:`_bake_object_transform`).
    """
    _flame_joint_names(arm_obj)
    key = mesh_obj.data.shape_keys
    if key is not None:
        key.animation_data_clear()
        scale = float(mesh_obj.get(EXPRESSION_KEY_SCALE_PROPERTY, 1.0))
        basis = np.zeros(3 * len(mesh_obj.data.vertices), np.float32)
        key.key_blocks[0].data.foreach_get("co", basis)
        for block in list(key.key_blocks[1:]):
            if not correctives and block.name.startswith(POSE_KEY_PREFIX):
                mesh_obj.shape_key_remove(block)
                continue
            block.value = 0.0
            if scale != 1.0 and block.name.startswith(EXPRESSION_KEY_PREFIX):  # a plain morph target again
                co = np.zeros_like(basis)
                block.data.foreach_get("co", co)
                block.data.foreach_set("co", basis + (co - basis) / scale)
    arm_obj.animation_data_clear()
    # a skinned mesh must be a root node in glTF (its parent's transform would be ignored)
    world = mesh_obj.matrix_world.copy()
    mesh_obj.parent = None
    mesh_obj.matrix_world = world
    for pb in arm_obj.pose.bones:
        for constraint in list(pb.constraints):  # an animator's gaze target: the animation carries its effect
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
        for name in [k for k in obj.keys() if k in (EXPRESSION_PROPERTY, BUNDLE_PROPERTY, EXPRESSION_KEY_SCALE_PROPERTY)
                     or k.startswith(joint_shift_property(""))]:
            del obj[name]
    owner = expression_owner(arm_obj)
    controls = {owner.name} if owner != arm_obj else set()  # the expressions control: not a joint, not exported
    flame_up = np.array(arm_obj.matrix_world.to_3x3()) @ np.array([0.0, 1.0, 0.0])  # FLAME's +Y in armature space
    if bake_transform:
        _bake_object_transform(arm_obj, mesh_obj)
    else:
        flame_up = np.array([0.0, 1.0, 0.0])
    flame_up = np.round(flame_up)  # an axis: the avatar's objects turn by quarter turns
    _set_mode(arm_obj, "EDIT")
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
        _set_mode(arm_obj, "OBJECT")


def keyframe_portable_rig(arm_obj, mesh_obj, sequence, description: dict) -> None:
    """Keyframe a FlameSequence on a stripped rig, one frame per sequence frame from the
    scene's start: joint rotations (FLAME's axis-angles) and translations (``(I - R) dJ`` over
    the rest: the bones' frames are FLAME's), ``Exp###`` = the coefficients, ``Pose##`` =
    vec(R - I). The scene is left at the first frame: the file's default state."""
    scene = bpy.context.scene
    if mesh_obj.data.shape_keys is None:  # removed by the user since the import
        raise ExportError(f"{mesh_obj.name} has no shape keys: an animation drives its expression and corrective "
                          "morph targets (re-import the avatar, or export without the sequence)")
    keys = mesh_obj.data.shape_keys.key_blocks
    expression_keys = sorted(k.name for k in keys if k.name.startswith(EXPRESSION_KEY_PREFIX))
    pose_keys = sorted(k.name for k in keys if k.name.startswith(POSE_KEY_PREFIX))
    # each key is driven by the coefficient its name numbers, not by its place in the list: a user
    # who deleted some keys must not get the others' weights shifted onto the wrong morph targets
    expected_pose = [pose_key(p) for p in range(len(pose_keys))]
    expected_expression = [expression_key(k) for k in range(len(expression_keys))]
    if pose_keys != expected_pose or expression_keys != expected_expression:
        missing = sorted(set(expected_expression + expected_pose) - set(expression_keys + pose_keys))
        raise ExportError(f"{mesh_obj.name}: its shape keys are not the avatar's numbered set (missing "
                          f"{', '.join(missing[:5]) or 'none'}{', ...' if len(missing) > 5 else ''}; "
                          f"{len(expression_keys)} {EXPRESSION_KEY_PREFIX}### and {len(pose_keys)} "
                          f"{POSE_KEY_PREFIX}## keys): an animation would drive the wrong morph targets; re-import "
                          "the avatar")
    if sequence.fps:
        scene.render.fps, scene.render.fps_base = max(1, round(sequence.fps)), 1.0
    T, E = len(sequence), min(len(expression_keys), sequence.expression.shape[1])
    basis = np.asarray(description["joint_expression_basis"], np.float64).reshape(-1, len(JOINT_NAMES), 3)
    expression = np.asarray(sequence.expression[:, :E], np.float64)
    pose = np.asarray(sequence.pose, np.float64).reshape(T, len(JOINT_NAMES), 3)
    R = axis_angle_to_matrix(pose)
    shifts = joint_shifts(basis, expression, R)  # (T, J, 3)
    features = pose_feature(R)  # (T, 36)
    quaternions = drivers_math.axis_angles_to_quaternions(pose)  # (T, J, 4)
    start = scene.frame_start
    frames = np.arange(T, dtype=np.float64) + start
    # one key per channel through the API creates the F-curves where Blender wants them (action,
    # slot, groups); then every channel's keys are written as arrays (thousands of frames in
    # seconds, where a keyframe_insert per frame and channel took a minute for 3,000 frames)
    for j, name in enumerate(JOINT_NAMES):
        pb = arm_obj.pose.bones[name]
        pb.rotation_quaternion, pb.location = quaternions[0, j], shifts[0, j]
        pb.keyframe_insert("rotation_quaternion", frame=start)
        pb.keyframe_insert("location", frame=start)
    values = np.zeros((T, len(expression_keys) + len(pose_keys)))
    values[:, :E] = expression
    values[:, len(expression_keys):] = features[:, :len(pose_keys)]
    names = expression_keys + pose_keys
    for k, name in enumerate(names):
        keys[name].value = float(values[0, k])
        keys[name].keyframe_insert("value", frame=start)
    bones, shapes = fcurves_of(arm_obj), fcurves_of(mesh_obj.data.shape_keys)
    channels = [(bones, f'pose.bones["{name}"].rotation_quaternion', c, quaternions[:, j, c])
                for j, name in enumerate(JOINT_NAMES) for c in range(4)]
    channels += [(bones, f'pose.bones["{name}"].location', c, shifts[:, j, c])
                 for j, name in enumerate(JOINT_NAMES) for c in range(3)]
    channels += [(shapes, f'key_blocks["{name}"].value', 0, values[:, k]) for k, name in enumerate(names)]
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


def _call(operator, **options) -> None:
    """Run an exporter with the options this Blender version has (4.2 lacks some of 5.0's),
    saying which ones it had to leave out."""
    known = {p.identifier for p in operator.get_rna_type().properties}
    dropped = sorted(set(options) - known)
    if dropped:
        print(f"diffhead: this Blender's {operator.idname_py()} has no option {', '.join(dropped)}; exported without")
    operator(**{k: v for k, v in options.items() if k in known})


def export_glb(path: Path, arm_obj, mesh_obj, animated: bool = False) -> None:
    animation = dict(export_animations=True, export_animation_mode="SCENE", export_force_sampling=True,
                     export_morph_animation=True, export_anim_slide_to_zero=True,
                     export_anim_scene_split_object=False,
                     # the exporter's "optimisation" collapses a track that varies by less than 1e-4
                     # to its first and last keys (a joint's translation moves by less than that)
                     export_optimize_animation_size=False) if animated else {}
    with _acting_on([arm_obj, mesh_obj]):
        _call(bpy.ops.export_scene.gltf,
            filepath=str(path), export_format="GLB", use_selection=True,
            export_texcoords=True, export_normals=True, export_materials="EXPORT", export_image_format="AUTO",
            export_skins=True, export_def_bones=True, export_leaf_bone=False,
            export_morph=True, export_morph_normal=False, export_morph_tangent=False,
            export_apply=False, export_yup=True, export_extras=True,
            # an animation's nodes start at its first frame, as its default morph weights do
            export_rest_position_armature=not animated,
            **({"export_animations": False} | animation),
        )


def export_fbx(path: Path, arm_obj, mesh_obj, animated: bool = False) -> None:
    with _acting_on([arm_obj, mesh_obj]):
        _call(bpy.ops.export_scene.fbx,
            filepath=str(path), use_selection=True, object_types={"ARMATURE", "MESH"},
            use_armature_deform_only=True, add_leaf_bones=False, bake_anim=animated,
            bake_anim_use_all_bones=True, bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False,
            bake_anim_force_startend_keying=True, bake_anim_simplify_factor=0.0,
            path_mode="COPY", embed_textures=True, axis_forward="-Z", axis_up="Y",
            primary_bone_axis="Y", secondary_bone_axis="X", use_custom_props=True,
            # metres as the file's unit (UnitScaleFactor 100): the armature and mesh nodes are the
            # identity, not the scale 100 that centimetres put on them
            apply_unit_scale=True, apply_scale_options="FBX_SCALE_UNITS",
        )


def export_obj(path: Path, mesh_obj) -> None:
    """The OBJ and its MTL (texture names stripped to the file name: :func:`_write_obj`
    writes the textures itself, under names of its own)."""
    with _acting_on([mesh_obj]):
        _call(bpy.ops.wm.obj_export,
            filepath=str(path), export_selected_objects=True, apply_modifiers=True,
            export_eval_mode="DAG_EVAL_VIEWPORT", export_uv=True, export_normals=True,
            export_materials=True, path_mode="STRIP", forward_axis="NEGATIVE_Z", up_axis="Y",
            export_triangulated_mesh=True,
        )


def _portable_copy(arm_obj, mesh_obj, correctives: bool, bake_transform: bool = False):
    """Copies of the rig and mesh under the originals' names, stripped for export; the
    originals are parked under temporary names (Blender gives a taken name a suffix instead)
    until :func:`_restore` puts everything back."""
    names = [(obj, obj.name, obj.data.name) for obj in (arm_obj, mesh_obj)]
    try:
        for obj, name, data_name in names:
            obj.name = f"{name}.diffhead_original"
            if _renamable(obj.data):  # linked data (a library override's) keeps its name: it is the
                obj.data.name = f"{data_name}.diffhead_original"  # library's, a local copy may share it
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
                copy.make_local(clear_liboverride=True)  # override cannot enter Edit Mode (issue 27 #5)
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
        strip_to_portable_rig(arm, mesh, correctives, bake_transform)
    except BaseException:  # the user's objects under their own names again, no copies left
        _restore(copies, names)
        raise
    return arm, mesh, names


def _restore(copies, names) -> None:
    for obj in copies:
        if obj.mode != "OBJECT":
            _set_mode(obj, "OBJECT")
        owners = (obj, obj.data, getattr(obj.data, "shape_keys", None))
        for action in {o.animation_data.action for o in owners if o is not None and o.animation_data and o.animation_data.action}:
            bpy.data.actions.remove(action)  # the export's animation, not the user's
        data = obj.data
        bpy.data.objects.remove(obj)
        (bpy.data.armatures if isinstance(data, bpy.types.Armature) else bpy.data.meshes).remove(data)
    _put_names_back(names)


def _renamable(block) -> bool:
    """Whether a datablock's name may change: not a linked one's (read-only, issue 27 #5: a
    library-overridden character's armature and mesh data are linked)."""
    return block.library is None


def _put_names_back(names) -> None:
    for obj, name, data_name in names:
        if obj.name != name:
            obj.name = name
        if obj.data.name != data_name and _renamable(obj.data):
            obj.data.name = data_name


# -- writing and checking the files ------------------------------------------------------------
def _partial(out: Path, suffix: str) -> Path:
    """The hidden temporary a file is written to before its rename (same folder: same filesystem)."""
    return out.with_name(f".{out.stem}.partial{suffix}")


def previous_companions(out: Path) -> set[Path]:
    """The files an earlier OBJ export to ``out`` wrote beside it: the ``.mtl`` that ``out`` names
    and the textures that MTL names. Only these may be replaced by a new export to ``out``."""
    ours: set[Path] = set()
    try:
        obj_text = out.read_text(errors="replace") if out.is_file() else ""
        for name in referenced(obj_text, "mtllib"):
            mtl = out.parent / name
            if mtl.parent == out.parent and mtl.is_file():
                ours.add(mtl)
                mtl_text = mtl.read_text(errors="replace")
                ours.update(out.parent / t for t in referenced(mtl_text, "map_Kd") if "/" not in t and "\\" not in t)
    except OSError:
        pass
    return ours


def companion_path(out: Path, suffix: str, ours: set[Path], taken: set[Path] = frozenset()) -> Path:
    """``NAME<suffix>`` next to ``NAME.obj``, or ``NAME-2<suffix>``, ``NAME-3<suffix>``... when that
    name is held by a file this export to ``out`` did not write before (a user's file, another
    avatar's texture) or already used by this export (``taken``). Existing files are never replaced
    unless they are ``ours``."""
    for k in range(1, 1000):
        candidate = out.with_name(f"{out.stem}{'' if k == 1 else f'-{k}'}{suffix}")
        if candidate in taken:
            continue
        if candidate in ours or not (candidate.exists() or candidate.is_symlink()):
            return candidate
    raise ExportError(f"{out.parent}: no free name for {out.stem}{suffix} (tried 999)")


def material_images(mesh_obj) -> dict[str, "bpy.types.Image"]:
    """Material name -> its base-colour image (the image node feeding Base Color, else the first)."""
    images = {}
    for slot in mesh_obj.material_slots:
        mat = slot.material
        if mat is None or not mat.node_tree:
            continue
        nodes = [n for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None]
        linked = [l.from_node for l in mat.node_tree.links
                  if l.to_socket.name == "Base Color" and l.from_node in nodes]
        if linked or nodes:
            images[mat.name] = (linked or nodes)[0].image
    return images


def write_image(image, path: Path) -> None:
    """Write ``image`` as PNG to ``path``: the PNG's own bytes when it is packed or on disk (no
    re-encoding), else Blender's PNG writer on a copy (packed or generated images)."""
    packed = image.packed_file
    if packed is not None and bytes(packed.data[:8]) == b"\x89PNG\r\n\x1a\n":  # a packed PNG: its bytes
        path.write_bytes(bytes(packed.data))
        return
    source = Path(bpy.path.abspath(image.filepath)) if image.filepath and packed is None else None
    if source is not None and source.suffix.lower() == ".png" and source.is_file():
        shutil.copyfile(source, path)
        return
    saved = image.file_format
    image.file_format = "PNG"
    try:
        image.save(filepath=str(path), save_copy=True)
    finally:
        image.file_format = saved


def mesh_counts(mesh_obj) -> tuple[int, int]:
    """``(vertices, triangles)`` of the mesh as the OBJ exporter sees it (evaluated, triangulated)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = mesh_obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        mesh.calc_loop_triangles()
        return len(mesh.vertices), len(mesh.loop_triangles)
    finally:
        evaluated.to_mesh_clear()


def _write_obj(out: Path, mesh_obj) -> list[Path]:
    """OBJ + MTL + one PNG per textured material, every file written to a temporary, read back,
    then renamed into place (textures, MTL, OBJ: the OBJ never names a file not yet there).
    Companion names: ``NAME.mtl`` and ``NAME_texture.png`` (``-2``... when a name is taken by a
    file the previous export to ``out`` did not write). Returns the final paths."""
    ours = previous_companions(out)
    mtl = companion_path(out, ".mtl", ours)
    images = material_images(mesh_obj)
    textures: dict[str, Path] = {}
    for k, (material, image) in enumerate(sorted(images.items())):
        suffix = "_texture.png" if k == 0 else f"_texture{k + 1}.png"
        textures[material] = companion_path(out, suffix, ours, set(textures.values()))
    tmp, tmp_mtl = _partial(out, ".obj"), _partial(out, ".mtl")
    tmp_textures = {m: _partial(out, f".{k}.png") for k, m in enumerate(textures)}
    temporaries = [tmp, tmp_mtl, *tmp_textures.values()]
    placed: list[Path] = []
    try:
        try:
            export_obj(tmp, mesh_obj)
        except RuntimeError as exc:  # one that could not open its file reports it
            raise ExportError(f"{out}: Blender's OBJ exporter failed ({exporter_failure(str(exc))}); "
                              "nothing was kept") from None
        nonempty(tmp, out)
        nonempty(tmp_mtl, mtl)
        vertices, faces = mesh_counts(mesh_obj)
        # the names the files will have: the MTL's map_Kd and the OBJ's mtllib rewritten
        obj_text = tmp.read_text(errors="replace")
        tmp.write_text("\n".join(f"mtllib {mtl.name}" if l.startswith("mtllib ") else l
                                 for l in obj_text.split("\n")))
        lines, current, block = [], None, 0
        for line in tmp_mtl.read_text(errors="replace").splitlines():
            words = line.split(None, 1)
            if words[:1] == ["newmtl"]:
                if current in textures and not any(l.startswith("map_Kd ") for l in lines[block:]):
                    lines.append(f"map_Kd {textures[current].name}")
                current, block = (words[1].strip() if len(words) == 2 else None), len(lines)
            elif words[:1] == ["map_Kd"] and current in textures:
                line = f"map_Kd {textures[current].name}"
            lines.append(line)
        if current in textures and not any(l.startswith("map_Kd ") for l in lines[block:]):
            lines.append(f"map_Kd {textures[current].name}")
        tmp_mtl.write_text("\n".join(lines) + "\n")
        for material, path in tmp_textures.items():
            write_image(images[material], path)
        # read everything back before any final name is touched
        verify_obj(tmp, vertices, faces, mtl.name, out)
        verify_mtl(tmp_mtl, {m: p.name for m, p in textures.items()}, mtl)
        for material, path in tmp_textures.items():
            verify_png(path, tuple(images[material].size), textures[material])
        for material, path in tmp_textures.items():
            path.replace(textures[material])
            placed.append(textures[material])
        tmp_mtl.replace(mtl)
        placed.append(mtl)
        tmp.replace(out)
        placed.append(out)
    except BaseException:
        for path in placed:  # a failed export leaves no companion behind (only fresh ones were placed)
            if path not in ours:
                path.unlink(missing_ok=True)
        raise
    finally:
        for path in temporaries:
            path.unlink(missing_ok=True)
    return [out, mtl, *textures.values()]


def export_avatar(arm_obj, mesh_obj, fmt: str, out: str | Path, correctives: bool = True,
                  sequence=None) -> ExportResult:
    """Write ``out`` in ``fmt`` (one of :data:`FORMATS`): GLB/FBX from a stripped copy of the
    rig (with ``sequence``, a FlameSequence, as its animation), OBJ from the rig as currently
    posed, with ``NAME.mtl`` and ``NAME_texture.png`` (see :func:`_write_obj`). Every file is
    written to a temporary, read back (:func:`verify_obj`, :func:`verify_glb`...) and only then
    renamed: on any failure :class:`ExportError` (or ``OSError``) is raised, the scene is left
    as it was, and so are ``out`` and every other file in its folder. The result's warnings say
    what a GLB/FBX could not carry (:func:`influence_warning`)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if sequence is not None and fmt == "obj":
        raise ValueError("an OBJ is static: export a sequence as GLB or FBX")
    if sequence is not None and not correctives:
        raise ValueError("an animated export needs the pose correctives (their weights are part of the animation)")
    out = Path(out).resolve()
    if out.suffix.lower() != f".{fmt}":
        raise ValueError(f"{out}: a {fmt.upper()} export must be named .{fmt}")
    if out.is_dir():
        raise ExportError(f"{out} is a folder: name the file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    with _in_object_mode([arm_obj, mesh_obj]):
        if fmt == "obj":
            _write_obj(out, mesh_obj)
            return ExportResult(out)
        description = rig_description(arm_obj)
        warning = influence_warning(mesh_obj, fmt, joint_names=skin_group_names(arm_obj))
        _write_rigged(out, fmt, arm_obj, mesh_obj, correctives, sequence, description)
    return ExportResult(out, (warning,) if warning else ())


def _write_rigged(out: Path, fmt: str, arm_obj, mesh_obj, correctives: bool, sequence, description: dict) -> None:
    """GLB / FBX through a portable copy (:func:`_portable_copy`), written under ``out``'s own
    name inside a hidden temporary folder beside it (the FBX exporter names the texture folder
    after the file: ``NAME.fbm/``), read back, then moved to ``out``."""
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.stem}.", suffix=".partial"))
    tmp = staging / out.name
    try:
        scene = bpy.context.scene
        timeline = scene.frame_start, scene.frame_end, scene.frame_current, scene.render.fps, scene.render.fps_base
        arm, mesh, names = _portable_copy(arm_obj, mesh_obj, correctives, bake_transform=fmt == "glb")
        try:
            # glTF extras take the nested value as it is; FBX custom properties hold text
            arm[RIG_DESCRIPTION_PROPERTY] = description if fmt == "glb" else json.dumps(description)
            morphs = len(mesh.data.shape_keys.key_blocks) - 1 if mesh.data.shape_keys else 0
            expected = Expected(mesh=mesh.name, morph_targets=morphs, animated=sequence is not None)
            if sequence is not None:
                keyframe_portable_rig(arm, mesh, sequence, description)
            # the exporters name the animation after the scene ("Scene"): after the clip instead (issue 28 #7)
            scene_name = scene.name
            if sequence is not None and sequence.name:
                scene.name = sequence.name
            try:
                (export_glb if fmt == "glb" else export_fbx)(tmp, arm, mesh, animated=sequence is not None)
            except RuntimeError as exc:  # bpy.ops' text of the exporter's own exception (a full disk: OSError)
                raise ExportError(f"{out}: Blender's {fmt.upper()} exporter failed ({exporter_failure(str(exc))}); "
                                  "nothing was kept") from None
            finally:
                scene.name = scene_name
        finally:
            _restore([mesh, arm], names)
            scene.frame_start, scene.frame_end, scene.frame_current, scene.render.fps, scene.render.fps_base = timeline
        if not tmp.is_file():
            raise ExportError(f"Blender's {fmt} exporter wrote nothing to {tmp}")
        if fmt == "glb":
            verify_glb(tmp, out, expected)
        else:
            verify_fbx(tmp, out, expected, final_name=out.name)
        tmp.replace(out)  # a failed export never leaves a truncated file under the final name
    finally:
        shutil.rmtree(staging, ignore_errors=True)
