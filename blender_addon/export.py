"""Exports of an imported avatar for other tools: GLB and FBX (rigged, morph targets), OBJ (static).

Blender's own exporters write the files; this module prepares what they see and reads every
file back before it takes its final name. Its parts: :mod:`.portable_rig` (the copy of the rig
a file carries), :mod:`.export_context` (the active object, selection and mode the operators
read), :mod:`.file_checks` (the files read back, bpy-free); here, the exporters' calls, the
companion files' names and :func:`export_avatar`, which runs them in order.

- **GLB / FBX**: a copy of the rig that engines drive without Blender's drivers: the mesh with
  UVs and its texture, two morph targets per expression component ``Exp000_pos`` /
  ``Exp000_neg``... and per pose corrective ``Pose00_pos`` / ``Pose00_neg``... (FLAME's
  ``posedirs``, one per entry of ``R - I`` of the neck, jaw and eyes), each ``+-S`` times its
  direction so that every weight lies in [0, 1] (the engines' and Blender's importers' range),
  and a skin with the five joints ``root neck jaw left_eye right_eye``. Every joint's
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

import dataclasses
import json
import re
import shutil
import tempfile
from pathlib import Path

import bpy

from .export_context import acting_on, in_object_mode
from .file_checks import (
    Expected,
    ExportError,
    fbx_summary,
    nonempty,
    referenced,
    verify_fbx,
    verify_glb,
    verify_mtl,
    verify_obj,
    verify_png,
)
from .names import RIG_DESCRIPTION_PROPERTY
from .portable_rig import (
    MAX_INFLUENCES,
    MIN_INFLUENCE,
    influence_warning,
    keyframe_portable_rig,
    portable_copy,
    restore,
    rig_description,
    strip_to_portable_rig,
)
from .rig.animation import skin_group_names

__all__ = [
    "FORMATS",
    "MAX_INFLUENCES",
    "MIN_INFLUENCE",
    "ExportError",
    "ExportResult",
    "export_target",
    "check_replaceable",
    "exporter_failure",
    "strip_to_portable_rig",
    "rig_description",
    "influence_warning",
    "export_avatar",
    "fbx_summary",
]

FORMATS = ("glb", "fbx", "obj")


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
    return first[len("Error: ") :] if first.startswith("Error: ") else first


# -- the exporters ------------------------------------------------------------------------------
def _call(operator, **options) -> None:
    """Run an exporter with the options this Blender version has (4.2 lacks some of 5.0's),
    saying which ones it had to leave out."""
    known = {p.identifier for p in operator.get_rna_type().properties}
    dropped = sorted(set(options) - known)
    if dropped:
        print(
            f"diffhead: this Blender's {operator.idname_py()} has no option {', '.join(dropped)}; exported without"
        )
    operator(**{k: v for k, v in options.items() if k in known})


def export_glb(path: Path, arm_obj, mesh_obj, animated: bool = False) -> None:
    animation = (
        dict(
            export_animations=True,
            export_animation_mode="SCENE",
            export_force_sampling=True,
            export_morph_animation=True,
            export_anim_slide_to_zero=True,
            export_anim_scene_split_object=False,
            # the exporter's "optimisation" collapses a track that varies by less than 1e-4
            # to its first and last keys (a joint's translation moves by less than that)
            export_optimize_animation_size=False,
        )
        if animated
        else {}
    )
    with acting_on([arm_obj, mesh_obj]):
        _call(
            bpy.ops.export_scene.gltf,
            filepath=str(path),
            export_format="GLB",
            use_selection=True,
            export_texcoords=True,
            export_normals=True,
            export_materials="EXPORT",
            export_image_format="AUTO",
            export_skins=True,
            export_def_bones=True,
            export_leaf_bone=False,
            export_morph=True,
            export_morph_normal=False,
            export_morph_tangent=False,
            export_apply=False,
            export_yup=True,
            export_extras=True,
            # an animation's nodes start at its first frame, as its default morph weights do
            export_rest_position_armature=not animated,
            **({"export_animations": False} | animation),
        )


def export_fbx(path: Path, arm_obj, mesh_obj, animated: bool = False) -> None:
    with acting_on([arm_obj, mesh_obj]):
        _call(
            bpy.ops.export_scene.fbx,
            filepath=str(path),
            use_selection=True,
            object_types={"ARMATURE", "MESH"},
            use_armature_deform_only=True,
            add_leaf_bones=False,
            bake_anim=animated,
            bake_anim_use_all_bones=True,
            bake_anim_use_nla_strips=False,
            bake_anim_use_all_actions=False,
            bake_anim_force_startend_keying=True,
            bake_anim_simplify_factor=0.0,
            path_mode="COPY",
            embed_textures=True,
            axis_forward="-Z",
            axis_up="Y",
            primary_bone_axis="Y",
            secondary_bone_axis="X",
            use_custom_props=True,
            # metres as the file's unit (UnitScaleFactor 100): the armature and mesh nodes are the
            # identity, not the scale 100 that centimetres put on them
            apply_unit_scale=True,
            apply_scale_options="FBX_SCALE_UNITS",
        )


def export_obj(path: Path, mesh_obj) -> None:
    """The OBJ and its MTL (texture names stripped to the file name: :func:`_write_obj`
    writes the textures itself, under names of its own)."""
    with acting_on([mesh_obj]):
        _call(
            bpy.ops.wm.obj_export,
            filepath=str(path),
            export_selected_objects=True,
            apply_modifiers=True,
            export_eval_mode="DAG_EVAL_VIEWPORT",
            export_uv=True,
            export_normals=True,
            export_materials=True,
            path_mode="STRIP",
            forward_axis="NEGATIVE_Z",
            up_axis="Y",
            export_triangulated_mesh=True,
        )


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
                ours.update(
                    out.parent / t
                    for t in referenced(mtl_text, "map_Kd")
                    if "/" not in t and "\\" not in t
                )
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


def material_images(mesh_obj) -> dict[str, bpy.types.Image]:
    """Material name -> its base-colour image (the image node feeding Base Color, else the first)."""
    images = {}
    for slot in mesh_obj.material_slots:
        mat = slot.material
        if mat is None or not mat.node_tree:
            continue
        nodes = [n for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image is not None]
        linked = [
            l.from_node
            for l in mat.node_tree.links
            if l.to_socket.name == "Base Color" and l.from_node in nodes
        ]
        if linked or nodes:
            images[mat.name] = (linked or nodes)[0].image
    return images


def write_image(image, path: Path) -> None:
    """Write ``image`` as PNG to ``path``: the PNG's own bytes when it is packed or on disk (no
    re-encoding), else Blender's PNG writer on a copy (packed or generated images)."""
    packed = image.packed_file
    if (
        packed is not None and bytes(packed.data[:8]) == b"\x89PNG\r\n\x1a\n"
    ):  # a packed PNG: its bytes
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
    for k, material in enumerate(sorted(images)):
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
            raise ExportError(
                f"{out}: Blender's OBJ exporter failed ({exporter_failure(str(exc))}); "
                "nothing was kept"
            ) from None
        nonempty(tmp, out)
        nonempty(tmp_mtl, mtl)
        vertices, faces = mesh_counts(mesh_obj)
        # the names the files will have: the MTL's map_Kd and the OBJ's mtllib rewritten
        obj_text = tmp.read_text(errors="replace")
        tmp.write_text(
            "\n".join(
                f"mtllib {mtl.name}" if l.startswith("mtllib ") else l for l in obj_text.split("\n")
            )
        )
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
        for (
            path
        ) in placed:  # a failed export leaves no companion behind (only fresh ones were placed)
            if path not in ours:
                path.unlink(missing_ok=True)
        raise
    finally:
        for path in temporaries:
            path.unlink(missing_ok=True)
    return [out, mtl, *textures.values()]


def export_avatar(
    arm_obj, mesh_obj, fmt: str, out: str | Path, correctives: bool = True, sequence=None
) -> ExportResult:
    """Write an imported avatar to a file for an engine or another tool.

    GLB/FBX come from a stripped copy of the rig (``docs/engines.md``); OBJ is the rig as
    currently posed, with ``NAME.mtl`` and ``NAME_texture.png`` (:func:`_write_obj`). Every
    file is written to a temporary, read back (:func:`verify_obj`, :func:`verify_glb`...) and
    only then renamed: on any failure the scene, ``out`` and every other file in its folder
    are left as they were.

    Args:
        arm_obj: the avatar's armature object.
        mesh_obj: its mesh object.
        fmt: one of :data:`FORMATS` ("glb", "fbx", "obj"); ``out`` must end in it.
        out: the file to write.
        correctives: carry FLAME's pose correctives as morph targets (needed with a sequence).
        sequence: a ``FlameSequence`` keyed as the file's animation (GLB, FBX), or None.

    Returns:
        An :class:`ExportResult`: the path, and warnings of what a GLB/FBX could not carry
        (:func:`influence_warning`).

    Raises:
        ValueError: an option the format cannot honour.
        ExportError: Blender's exporter failed, or the file read back is not what was written
            (or ``OSError`` for the disk).
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if sequence is not None and fmt == "obj":
        raise ValueError("an OBJ is static: export a sequence as GLB or FBX")
    if sequence is not None and not correctives:
        raise ValueError(
            "an animated export needs the pose correctives (their weights are part of the animation)"
        )
    out = Path(out).resolve()
    if out.suffix.lower() != f".{fmt}":
        raise ValueError(f"{out}: a {fmt.upper()} export must be named .{fmt}")
    if out.is_dir():
        raise ExportError(f"{out} is a folder: name the file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    with in_object_mode([arm_obj, mesh_obj]):
        if fmt == "obj":
            _write_obj(out, mesh_obj)
            return ExportResult(out)
        # every morph weight of the file in [0, 1]: the scales reach as far as the animation
        description = rig_description(
            arm_obj, sequence.expression if sequence is not None else None
        )
        warning = influence_warning(mesh_obj, fmt, joint_names=skin_group_names(arm_obj))
        _write_rigged(out, fmt, arm_obj, mesh_obj, correctives, sequence, description)
    return ExportResult(out, (warning,) if warning else ())


def _write_rigged(
    out: Path, fmt: str, arm_obj, mesh_obj, correctives: bool, sequence, description: dict
) -> None:
    """GLB / FBX through a portable copy (:func:`_portable_copy`), written under ``out``'s own
    name inside a hidden temporary folder beside it (the FBX exporter names the texture folder
    after the file: ``NAME.fbm/``), read back, then moved to ``out``."""
    staging = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.stem}.", suffix=".partial"))
    tmp = staging / out.name
    try:
        scene = bpy.context.scene
        timeline = (
            scene.frame_start,
            scene.frame_end,
            scene.frame_current,
            scene.render.fps,
            scene.render.fps_base,
        )
        arm, mesh, names = portable_copy(
            arm_obj,
            mesh_obj,
            correctives,
            bake_transform=fmt == "glb",
            expression_scales=description["expression_morph_scales"],
        )
        try:
            # glTF extras take the nested value as it is; FBX custom properties hold text
            arm[RIG_DESCRIPTION_PROPERTY] = description if fmt == "glb" else json.dumps(description)
            morphs = len(mesh.data.shape_keys.key_blocks) - 1 if mesh.data.shape_keys else 0
            expected = Expected(mesh=mesh.name, morph_targets=morphs, animated=sequence is not None)
            if sequence is not None:
                keyframe_portable_rig(arm, mesh, sequence, description)
            # the exporters name the animation after the scene ("Scene"): after the clip instead
            scene_name = scene.name
            if sequence is not None and sequence.name:
                scene.name = sequence.name
            try:
                (export_glb if fmt == "glb" else export_fbx)(
                    tmp, arm, mesh, animated=sequence is not None
                )
            except (
                RuntimeError
            ) as exc:  # bpy.ops' text of the exporter's own exception (a full disk: OSError)
                raise ExportError(
                    f"{out}: Blender's {fmt.upper()} exporter failed ({exporter_failure(str(exc))}); "
                    "nothing was kept"
                ) from None
            finally:
                scene.name = scene_name
        finally:
            restore([mesh, arm], names)
            (
                scene.frame_start,
                scene.frame_end,
                scene.frame_current,
                scene.render.fps,
                scene.render.fps_base,
            ) = timeline
        if not tmp.is_file():
            raise ExportError(f"Blender's {fmt} exporter wrote nothing to {tmp}")
        if fmt == "glb":
            verify_glb(tmp, out, expected)
        else:
            verify_fbx(tmp, out, expected, final_name=out.name)
        tmp.replace(out)  # a failed export never leaves a truncated file under the final name
    finally:
        shutil.rmtree(staging, ignore_errors=True)
