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

from pathlib import Path

import bpy

from .diffhead_formats.bundle import axis_angle_to_matrix
from .names import EXPRESSION_KEY_PREFIX, EXPRESSION_PROPERTY, HELPER_BONE_SUFFIX, JOINT_NAMES, POSE_KEY_PREFIX
from .rig import drivers_math

__all__ = ["FORMATS", "ExportError", "export_target", "strip_to_portable_rig", "export_avatar"]

FORMATS = ("glb", "fbx", "obj")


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
            if not correctives and block.name.startswith(POSE_KEY_PREFIX):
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
        for helper in [b for b in bones if b.name.endswith(HELPER_BONE_SUFFIX)]:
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
    expression_keys = sorted(k.name for k in keys if k.name.startswith(EXPRESSION_KEY_PREFIX))
    pose_keys = [k.name for k in keys if k.name.startswith(POSE_KEY_PREFIX)]
    if sequence.fps:
        scene.render.fps, scene.render.fps_base = max(1, round(sequence.fps)), 1.0
    T, E = len(sequence), min(len(expression_keys), sequence.expression.shape[1])
    start = scene.frame_start
    for t in range(T):
        frame = start + t
        pose = np.asarray(sequence.pose[t], np.float64).reshape(5, 3)
        for j, name in enumerate(JOINT_NAMES):
            pb = arm_obj.pose.bones[name]
            pb.rotation_quaternion = drivers_math.axis_angle_to_quaternion(pose[j])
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
    """The OBJ and its MTL (texture names stripped to the file name: :func:`_write_obj`
    writes the textures itself, under names of its own)."""
    _select_only([mesh_obj])
    _call(bpy.ops.wm.obj_export,
        filepath=str(path), export_selected_objects=True, apply_modifiers=True,
        export_eval_mode="DAG_EVAL_VIEWPORT", export_uv=True, export_normals=True,
        export_materials=True, path_mode="STRIP", forward_axis="NEGATIVE_Z", up_axis="Y",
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


# -- writing and checking the files ------------------------------------------------------------
class ExportError(RuntimeError):
    """An export that did not produce what it should have; nothing was left under the final names."""


def _partial(out: Path, suffix: str) -> Path:
    """The hidden temporary a file is written to before its rename (same folder: same filesystem)."""
    return out.with_name(f".{out.stem}.partial{suffix}")


def _referenced(text: str, keyword: str) -> list[str]:
    """The file names after ``keyword`` (``mtllib``, ``map_Kd``...) in OBJ / MTL text; the name
    is the rest of the line (options such as ``-s 1 1 1`` are not written by Blender)."""
    return [line.split(None, 1)[1].strip() for line in text.splitlines()
            if line.split(None, 1)[:1] == [keyword] and len(line.split(None, 1)) == 2]


def previous_companions(out: Path) -> set[Path]:
    """The files an earlier OBJ export to ``out`` wrote beside it: the ``.mtl`` that ``out`` names
    and the textures that MTL names. Only these may be replaced by a new export to ``out``."""
    ours: set[Path] = set()
    try:
        obj_text = out.read_text(errors="replace") if out.is_file() else ""
        for name in _referenced(obj_text, "mtllib"):
            mtl = out.parent / name
            if mtl.parent == out.parent and mtl.is_file():
                ours.add(mtl)
                mtl_text = mtl.read_text(errors="replace")
                ours.update(out.parent / t for t in _referenced(mtl_text, "map_Kd") if "/" not in t and "\\" not in t)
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
    import shutil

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


def obj_counts(path: Path) -> tuple[int, int]:
    """``(v lines, f lines)`` of an OBJ file; a face line cut off mid-way is not counted."""
    n_v = n_f = 0
    with open(path, "rb") as fh:
        for line in fh:
            if line.startswith(b"v "):
                n_v += 1
            elif line.startswith(b"f ") and line.endswith(b"\n") and len(line.split()) >= 4:
                n_f += 1
    return n_v, n_f


def verify_obj(path: Path, vertices: int, faces: int, mtl_name: str, shown: Path | None = None) -> None:
    _nonempty(path, shown)
    n_v, n_f = obj_counts(path)
    if (n_v, n_f) != (vertices, faces):
        raise ExportError(f"{shown or path}: read back {n_v:,} vertices and {n_f:,} faces, the mesh has "
                          f"{vertices:,} and {faces:,} (a short write: disk full?)")
    if _referenced(path.read_text(errors="replace"), "mtllib") != [mtl_name]:
        raise ExportError(f"{shown or path}: does not name its material library {mtl_name}")


def verify_mtl(path: Path, textures: dict[str, str], shown: Path | None = None) -> None:
    """Each ``newmtl`` block of ``textures`` (material -> file name) names its texture."""
    _nonempty(path, shown)
    blocks, current = {}, None
    for line in path.read_text(errors="replace").splitlines():
        words = line.split(None, 1)
        if words[:1] == ["newmtl"] and len(words) == 2:
            current = words[1].strip()
            blocks[current] = []
        elif words[:1] == ["map_Kd"] and current is not None and len(words) == 2:
            blocks[current].append(words[1].strip())
    for material, name in textures.items():
        if blocks.get(material) != [name]:
            raise ExportError(f"{shown or path}: material {material} names {blocks.get(material)}, expected [{name!r}]")


def verify_png(path: Path, size: tuple[int, int], shown: Path | None = None) -> None:
    """Decode the whole PNG (PIL) and compare its size with the image's."""
    from PIL import Image

    _nonempty(path, shown)
    try:
        with Image.open(path) as im:
            im.load()
            got = im.size
    except (OSError, SyntaxError, ValueError) as exc:
        raise ExportError(f"{shown or path}: the texture does not read back as a PNG ({exc})") from None
    if tuple(got) != tuple(size):
        raise ExportError(f"{shown or path}: the texture reads back {got[0]}x{got[1]}, the image is {size[0]}x{size[1]}")


def verify_glb(path: Path, shown: Path | None = None) -> None:
    """The GLB header's length is the file's, and its JSON chunk parses."""
    import json
    import struct

    data = _nonempty(path, shown).read_bytes()
    if len(data) < 20 or data[:4] != b"glTF":
        raise ExportError(f"{shown or path}: not a GLB (no glTF header)")
    length, json_length, kind = struct.unpack("<I", data[8:12])[0], *struct.unpack("<II", data[12:20])
    if length != len(data) or kind != 0x4E4F534A:
        raise ExportError(f"{shown or path}: the header says {length:,} bytes, the file has {len(data):,} (a short write?)")
    try:
        json.loads(data[20:20 + json_length])
    except ValueError as exc:
        raise ExportError(f"{shown or path}: the glTF JSON does not parse ({exc})") from None


def verify_fbx(path: Path, shown: Path | None = None) -> None:
    """Binary FBX: the magic, and the 16-byte footer magic that the writer ends the file with."""
    data = _nonempty(path, shown).read_bytes()
    if not data.startswith(b"Kaydara FBX Binary  \x00"):
        raise ExportError(f"{shown or path}: not a binary FBX")
    if len(data) < 200 or b"\xf8\x5a\x8c\x6a\xde\xf5\xd9\x7e\xec\xe9\x0c\xe3\x75\x8f\x29\x0b" not in data[-200:]:
        raise ExportError(f"{shown or path}: the FBX footer is missing (a short write?)")


def _nonempty(path: Path, shown: Path | None = None) -> Path:
    if not path.is_file() or path.stat().st_size == 0:
        raise ExportError(f"{shown or path}: {'empty' if path.is_file() else 'missing'} after the export "
                          "(disk full?); nothing was kept")
    return path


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
        export_obj(tmp, mesh_obj)
        _nonempty(tmp, out)
        _nonempty(tmp_mtl, mtl)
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


def export_avatar(arm_obj, mesh_obj, fmt: str, out: str | Path, correctives: bool = True, sequence=None) -> Path:
    """Write ``out`` in ``fmt`` (one of :data:`FORMATS`): GLB/FBX from a stripped copy of the
    rig (with ``sequence``, a FlameSequence, as its animation), OBJ from the rig as currently
    posed, with ``NAME.mtl`` and ``NAME_texture.png`` (see :func:`_write_obj`). Every file is
    written to a temporary, read back (:func:`verify_obj`, :func:`verify_glb`...) and only then
    renamed: on any failure :class:`ExportError` (or ``OSError``) is raised, the scene is left
    as it was, and so are ``out`` and every other file in its folder."""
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
    if fmt == "obj":
        _write_obj(out, mesh_obj)
        return out
    tmp = _partial(out, out.suffix)
    try:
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
            raise ExportError(f"Blender's {fmt} exporter wrote nothing to {tmp}")
        (verify_glb if fmt == "glb" else verify_fbx)(tmp, out)
        tmp.replace(out)  # a failed export never leaves a truncated file under the final name
    finally:
        tmp.unlink(missing_ok=True)
    return out
