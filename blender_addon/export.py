"""Exports of an imported avatar for other tools: GLB and FBX (rigged, morph targets), OBJ (static).

Blender's own exporters write the files; this module prepares what they see.

- **GLB / FBX**: a copy of the rig that other tools can drive without Blender's drivers: the
  mesh with UVs and its texture, one shape key (morph target) per expression component
  ``Exp000``..., the pose correctives ``Pose00``... (FLAME's ``posedirs``, one per entry of
  ``R - I`` of the neck, jaw and eyes; weight ``R[a, b] - I[a, b]`` reproduces FLAME's pose
  correction exactly, weight 0 gives plain skinning), and a skin with the five joints
  ``root neck jaw left_eye right_eye``. What cannot travel: FLAME moves its joints with the
  expression; exported joints stay at their neutral place (the add-on's helper bones that
  do this are Blender-only), an error of at most |(I - R) dJ(expression)|.
- With a FLAME sequence, GLB and FBX also carry it as one animation: per frame the five
  joints' rotations and every morph weight (expression, and the correctives' ``R - I``
  entries), so an engine plays it back with no FLAME code.
- **OBJ / MTL**: the posed mesh at one expression and pose (the full rig evaluated), with
  the texture copied beside it.

Coordinates: exporters convert Blender's +Z up to the files' +Y up, so the files hold
FLAME's own frame (metres, +Y up, face towards +Z).
"""

from __future__ import annotations

import re
from pathlib import Path

import bpy

from . import rig_math
from .build_rig import EXPRESSION_PROPERTY
from .bundle_format import JOINT_NAMES, axis_angle_to_matrix

__all__ = ["FORMATS", "strip_to_portable_rig", "export_avatar"]

FORMATS = ("glb", "fbx", "obj")
_HELPER_BONE = re.compile(r"\.offset$")


def _select_only(objects) -> None:
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]


def strip_to_portable_rig(arm_obj, mesh_obj, correctives: bool = True) -> None:
    """Turn an imported rig into one without drivers or helper bones, at the neutral pose.

    The shape keys keep their names and become plain morph targets (value 0); the joints'
    helper parents are removed (their rest transform is the identity, so nothing moves).
    """
    key = mesh_obj.data.shape_keys
    if key is not None:
        key.animation_data_clear()
        for block in list(key.key_blocks[1:]):
            if not correctives and block.name.startswith("Pose"):
                mesh_obj.shape_key_remove(block)
            else:
                block.value = 0.0
    arm_obj.animation_data_clear()
    # a skinned mesh must be a root node in glTF (its parent's transform would be ignored)
    world = mesh_obj.matrix_world.copy()
    mesh_obj.parent = None
    mesh_obj.matrix_world = world
    for pb in arm_obj.pose.bones:
        pb.location = (0.0, 0.0, 0.0)
        pb.scale = (1.0, 1.0, 1.0)
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
    if EXPRESSION_PROPERTY in arm_obj:
        del arm_obj[EXPRESSION_PROPERTY]
    _select_only([arm_obj])
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bones = arm_obj.data.edit_bones
        for helper in [b for b in bones if _HELPER_BONE.search(b.name)]:
            for child in helper.children:
                child.parent = helper.parent
            bones.remove(helper)
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")


def keyframe_portable_rig(arm_obj, mesh_obj, sequence) -> None:
    """Keyframe a FlameSequence on a stripped rig, one frame per sequence frame from the
    scene's start: joint rotations, ``Exp###`` = the coefficients, ``Pose##`` = vec(R - I)."""
    import numpy as np

    scene = bpy.context.scene
    keys = mesh_obj.data.shape_keys.key_blocks
    expression_keys = sorted(k.name for k in keys if k.name.startswith("Exp"))
    pose_keys = [k.name for k in keys if k.name.startswith("Pose")]
    if sequence.fps:
        scene.render.fps, scene.render.fps_base = max(1, round(sequence.fps)), 1.0
    T, E = len(sequence), min(len(expression_keys), sequence.expression.shape[1])
    start = scene.frame_start
    for t in range(T):
        frame = start + t
        pose = np.asarray(sequence.pose[t], np.float64).reshape(5, 3)
        for j, name in enumerate(JOINT_NAMES):
            pb = arm_obj.pose.bones[name]
            pb.rotation_quaternion = rig_math.axis_angle_to_quaternion(pose[j])
            pb.keyframe_insert("rotation_quaternion", frame=frame)
        values = {name: 0.0 for name in expression_keys}
        values.update({expression_keys[k]: float(sequence.expression[t, k]) for k in range(E)})
        feature = (axis_angle_to_matrix(pose[1:]) - np.eye(3)).reshape(-1)
        values.update({name: float(feature[p]) for p, name in enumerate(pose_keys)})
        for name, value in values.items():
            keys[name].value = value
            keys[name].keyframe_insert("value", frame=frame)
    scene.frame_end = start + T - 1


def _call(operator, **options) -> None:
    """Run an exporter with the options this Blender version has (4.2 lacks some of 5.0's),
    saying which ones it had to leave out."""
    known = {p.identifier for p in operator.get_rna_type().properties}
    dropped = sorted(set(options) - known)
    if dropped:
        print(f"diffhead: this Blender's {operator.idname_py()} has no option {', '.join(dropped)}; exported without")
    operator(**{k: v for k, v in options.items() if k in known})


def export_glb(path: Path, arm_obj, mesh_obj, animated: bool = False) -> None:
    _select_only([arm_obj, mesh_obj])
    animation = dict(export_animations=True, export_animation_mode="SCENE", export_force_sampling=True,
                     export_morph_animation=True, export_anim_slide_to_zero=True,
                     export_anim_scene_split_object=False) if animated else {}
    _call(bpy.ops.export_scene.gltf,
        filepath=str(path), export_format="GLB", use_selection=True,
        export_texcoords=True, export_normals=True, export_materials="EXPORT", export_image_format="AUTO",
        export_skins=True, export_def_bones=True, export_leaf_bone=False,
        export_morph=True, export_morph_normal=False, export_morph_tangent=False,
        export_apply=False, export_yup=True, **({"export_animations": False} | animation),
    )


def export_fbx(path: Path, arm_obj, mesh_obj, animated: bool = False) -> None:
    _select_only([arm_obj, mesh_obj])
    _call(bpy.ops.export_scene.fbx,
        filepath=str(path), use_selection=True, object_types={"ARMATURE", "MESH"},
        use_armature_deform_only=True, add_leaf_bones=False, bake_anim=animated,
        bake_anim_use_all_bones=True, bake_anim_use_nla_strips=False, bake_anim_use_all_actions=False,
        bake_anim_force_startend_keying=True, bake_anim_simplify_factor=0.0,
        path_mode="COPY", embed_textures=True, axis_forward="-Z", axis_up="Y",
        primary_bone_axis="Y", secondary_bone_axis="X",
    )


def export_obj(path: Path, mesh_obj) -> None:
    _select_only([mesh_obj])
    _call(bpy.ops.wm.obj_export,
        filepath=str(path), export_selected_objects=True, apply_modifiers=True,
        export_eval_mode="DAG_EVAL_VIEWPORT", export_uv=True, export_normals=True,
        export_materials=True, path_mode="COPY", forward_axis="NEGATIVE_Z", up_axis="Y",
        export_triangulated_mesh=True,
    )


def _portable_copy(arm_obj, mesh_obj, correctives: bool):
    """Copies of the rig and mesh under the originals' names, stripped for export; the
    originals are parked under temporary names (Blender gives a taken name a suffix instead)
    until :func:`_restore` puts everything back."""
    names = [(obj, obj.name, obj.data.name) for obj in (arm_obj, mesh_obj)]
    for obj, name, data_name in names:
        obj.name, obj.data.name = f"{name}.diffhead_original", f"{data_name}.diffhead_original"
    arm = arm_obj.copy()
    arm.data = arm_obj.data.copy()
    mesh = mesh_obj.copy()
    mesh.data = mesh_obj.data.copy()
    for copy, (_, name, data_name) in zip((arm, mesh), names):
        copy.name, copy.data.name = name, data_name
    collection = bpy.context.scene.collection
    collection.objects.link(arm)
    collection.objects.link(mesh)
    mesh.parent = arm
    mesh.matrix_parent_inverse = mesh_obj.matrix_parent_inverse.copy()
    for modifier in mesh.modifiers:
        if modifier.type == "ARMATURE":
            modifier.object = arm
    strip_to_portable_rig(arm, mesh, correctives)
    return arm, mesh, names


def _restore(copies, names) -> None:
    for obj in copies:
        owners = (obj, obj.data, getattr(obj.data, "shape_keys", None))
        for action in {o.animation_data.action for o in owners if o is not None and o.animation_data and o.animation_data.action}:
            bpy.data.actions.remove(action)  # the export's animation, not the user's
        data = obj.data
        bpy.data.objects.remove(obj)
        (bpy.data.armatures if isinstance(data, bpy.types.Armature) else bpy.data.meshes).remove(data)
    for obj, name, data_name in names:
        obj.name, obj.data.name = name, data_name


def export_avatar(arm_obj, mesh_obj, fmt: str, out: str | Path, correctives: bool = True, sequence=None) -> Path:
    """Write ``out`` in ``fmt`` (one of :data:`FORMATS`): GLB/FBX from a stripped copy of the
    rig (with ``sequence``, a FlameSequence, as its animation), OBJ from the rig as currently
    posed. The scene is left as it was; so is ``out`` (and its ``.mtl``) if the export fails."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if sequence is not None and fmt == "obj":
        raise ValueError("an OBJ is static: export a sequence as GLB or FBX")
    if sequence is not None and not correctives:
        raise ValueError("an animated export needs the pose correctives (their weights are part of the animation)")
    out = Path(out).resolve()
    if out.suffix.lower() != f".{fmt}":
        raise ValueError(f"{out}: a {fmt.upper()} export must be named .{fmt}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.partial{out.suffix}")
    tmp_mtl = tmp.with_suffix(".mtl")
    try:
        if fmt == "obj":
            export_obj(tmp, mesh_obj)
        else:
            scene = bpy.context.scene
            timeline = scene.frame_start, scene.frame_end, scene.frame_current, scene.render.fps, scene.render.fps_base
            arm, mesh, names = _portable_copy(arm_obj, mesh_obj, correctives)
            try:
                if sequence is not None:
                    keyframe_portable_rig(arm, mesh, sequence)
                (export_glb if fmt == "glb" else export_fbx)(tmp, arm, mesh, animated=sequence is not None)
            finally:
                _restore([mesh, arm], names)
                scene.frame_start, scene.frame_end, scene.frame_current, scene.render.fps, scene.render.fps_base = timeline
        if not tmp.is_file():
            raise RuntimeError(f"Blender's {fmt} exporter wrote nothing to {tmp}")
        if tmp_mtl.exists():  # the .obj names its .mtl: give both their final names
            tmp.write_text(tmp.read_text().replace(f"mtllib {tmp_mtl.name}", f"mtllib {out.with_suffix('.mtl').name}"))
            tmp_mtl.replace(out.with_suffix(".mtl"))
        tmp.replace(out)  # a failed export never leaves a truncated file under the final name
    finally:
        tmp.unlink(missing_ok=True)
        tmp_mtl.unlink(missing_ok=True)
    return out
