"""Exported files read back, without Blender (bpy-free: numpy, PIL and the standard library).

Every file an export writes is checked here before it takes its final name
(:func:`~.export.export_avatar`): the OBJ's counts and its material library, the MTL's
textures, each PNG decoded whole, the GLB's header and JSON and what they hold, the binary
FBX's records (:func:`fbx_summary`) and its footer. A file that is not what it should be is
an :class:`ExportError` naming it (``shown``: the name the user knows, for a temporary).
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

from .diffhead_formats.glb import GlbError, read_glb_json
from .names import JOINT_NAMES, RIG_DESCRIPTION_PROPERTY

__all__ = [
    "ExportError",
    "Expected",
    "referenced",
    "obj_counts",
    "verify_obj",
    "verify_mtl",
    "verify_png",
    "nonempty",
    "glb_document",
    "verify_glb",
    "fbx_summary",
    "verify_fbx",
]


class ExportError(RuntimeError):
    """An export that did not produce what it should have; nothing was left under the final names."""


def referenced(text: str, keyword: str) -> list[str]:
    """The file names after ``keyword`` (``mtllib``, ``map_Kd``...) in OBJ / MTL text; the name
    is the rest of the line (options such as ``-s 1 1 1`` are not written by Blender)."""
    return [
        line.split(None, 1)[1].strip()
        for line in text.splitlines()
        if line.split(None, 1)[:1] == [keyword] and len(line.split(None, 1)) == 2
    ]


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


def verify_obj(
    path: Path, vertices: int, faces: int, mtl_name: str, shown: Path | None = None
) -> None:
    nonempty(path, shown)
    n_v, n_f = obj_counts(path)
    if (n_v, n_f) != (vertices, faces):
        raise ExportError(
            f"{shown or path}: read back {n_v:,} vertices and {n_f:,} faces, the mesh has "
            f"{vertices:,} and {faces:,} (a short write: disk full?)"
        )
    if referenced(path.read_text(errors="replace"), "mtllib") != [mtl_name]:
        raise ExportError(f"{shown or path}: does not name its material library {mtl_name}")


def verify_mtl(path: Path, textures: dict[str, str], shown: Path | None = None) -> None:
    """Each ``newmtl`` block of ``textures`` (material -> file name) names its texture."""
    nonempty(path, shown)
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
            raise ExportError(
                f"{shown or path}: material {material} names {blocks.get(material)}, expected [{name!r}]"
            )


def verify_png(path: Path, size: tuple[int, int], shown: Path | None = None) -> None:
    """Decode the whole PNG (PIL) and compare its size with the image's."""
    from PIL import Image

    nonempty(path, shown)
    try:
        with Image.open(path) as im:
            im.load()
            got = im.size
    except (OSError, SyntaxError, ValueError) as exc:
        raise ExportError(
            f"{shown or path}: the texture does not read back as a PNG ({exc})"
        ) from None
    if tuple(got) != tuple(size):
        raise ExportError(
            f"{shown or path}: the texture reads back {got[0]}x{got[1]}, the image is {size[0]}x{size[1]}"
        )


def glb_document(path: Path, shown: Path | None = None) -> dict:
    """The GLB's JSON, once its header's length is the file's and the JSON chunk parses
    (:func:`.diffhead_formats.glb.read_glb_json`, its refusal an :class:`ExportError`)."""
    try:
        return read_glb_json(nonempty(path, shown), shown)
    except GlbError as exc:
        raise ExportError(str(exc)) from None


@dataclasses.dataclass(frozen=True)
class Expected:
    """What an export must contain: the mesh's morph targets, the joints, an animation or not."""

    mesh: str
    morph_targets: int
    animated: bool
    joints: tuple[str, ...] = JOINT_NAMES


def verify_glb(path: Path, shown: Path | None = None, expected: Expected | None = None) -> None:
    """The GLB is complete (header, JSON) and holds ``expected``: one skinned mesh with its
    morph targets, a skin of the joints, the rig description, the animation when there is one."""
    gltf = glb_document(path, shown)
    if expected is None:
        return
    where = shown or path
    meshes = [m for m in gltf.get("meshes", []) if m.get("name") == expected.mesh]
    skins = gltf.get("skins", [])
    nodes = gltf.get("nodes", [])
    if len(meshes) != 1 or len(skins) != 1:
        raise ExportError(
            f"{where}: the exporter wrote {len(meshes)} meshes named {expected.mesh} and {len(skins)} "
            "skins, expected one of each (the avatar was not what it exported)"
        )
    targets = [len(p.get("targets", [])) for p in meshes[0].get("primitives", [])]
    if not targets or set(targets) != {expected.morph_targets}:
        raise ExportError(
            f"{where}: the mesh has {targets} morph targets, expected {expected.morph_targets}"
        )
    joints = sorted(nodes[j].get("name") for j in skins[0].get("joints", []))
    if joints != sorted(expected.joints):
        raise ExportError(
            f"{where}: the skin's joints are {joints}, expected {sorted(expected.joints)}"
        )
    if not any(RIG_DESCRIPTION_PROPERTY in (n.get("extras") or {}) for n in nodes):
        raise ExportError(
            f"{where}: no node carries the rig description {RIG_DESCRIPTION_PROPERTY}"
        )
    if expected.animated != bool(gltf.get("animations")):
        raise ExportError(
            f"{where}: {'no' if expected.animated else 'an'} animation was written, "
            f"expected {'one' if expected.animated else 'none'}"
        )


# -- binary FBX, read back (the node records; enough to list the objects a file holds) ----------
_FBX_MAGIC = b"Kaydara FBX Binary  \x00"


def _fbx_records(data: bytes, start: int, end: int, wide: bool):
    """``(name, properties_offset, children_offset, end_offset)`` of the records in
    ``data[start:end]``, up to the null record that closes a list."""
    header = 25 if wide else 13
    pos = start
    while pos + header <= end:
        end_offset, _, properties_length = struct.unpack_from("<QQQ" if wide else "<III", data, pos)
        if end_offset == 0:
            return
        if not pos < end_offset <= end:
            raise ValueError(f"a record at byte {pos} ends at {end_offset}, outside its parent")
        name_length = data[pos + header - 1]
        properties = pos + header + name_length
        yield (
            data[pos + header : properties].decode("utf-8", "replace"),
            properties,
            properties + properties_length,
            end_offset,
        )
        pos = end_offset


def _fbx_properties(data: bytes, pos: int, count: int) -> list:
    """The first ``count`` properties of a record: scalars and strings (arrays are skipped as None)."""
    scalars = {b"Y": "<h", b"C": "<B", b"I": "<i", b"F": "<f", b"D": "<d", b"L": "<q"}
    values = []
    for _ in range(count):
        kind, pos = data[pos : pos + 1], pos + 1
        if kind in scalars:
            (value,) = struct.unpack_from(scalars[kind], data, pos)
            values.append(value)
            pos += struct.calcsize(scalars[kind])
        elif kind in (b"S", b"R"):
            (length,) = struct.unpack_from("<I", data, pos)
            raw = data[pos + 4 : pos + 4 + length]
            values.append(raw.decode("utf-8", "replace") if kind == b"S" else raw)
            pos += 4 + length
        elif kind in (b"f", b"d", b"l", b"i", b"b"):
            _, _, compressed = struct.unpack_from("<III", data, pos)
            values.append(None)
            pos += 12 + compressed
        else:
            raise ValueError(f"unknown FBX property type {kind!r} at byte {pos - 1}")
    return values


def fbx_summary(path: Path) -> dict:
    """What a binary FBX holds: ``models`` ``{name: class}`` (``Mesh``, ``LimbNode``, ``Null``),
    ``geometries`` (names of the ``Mesh`` geometries), ``blend_shape_channels`` (their count),
    ``animation_stacks``, ``animation_curves`` (counts) and ``textures`` (each texture's and
    video's ``RelativeFilename``); object names without FBX's ``\\x00\\x01Class`` suffix."""
    data = Path(path).read_bytes()
    if not data.startswith(_FBX_MAGIC) or len(data) < 27:
        raise ValueError("not a binary FBX")
    (version,) = struct.unpack_from("<I", data, 23)
    wide = version >= 7500
    summary = {
        "version": version,
        "models": {},
        "geometries": [],
        "blend_shape_channels": 0,
        "animation_stacks": 0,
        "animation_curves": 0,
        "textures": [],
    }
    for name, _, children, end in _fbx_records(data, 27, len(data), wide):
        if name != "Objects":
            continue
        for kind, properties, grandchildren, object_end in _fbx_records(data, children, end, wide):
            _, label, cls = (_fbx_properties(data, properties, 3) + [None, None, None])[:3]
            label = str(label).split("\x00")[0]
            if kind == "Model":
                summary["models"][label] = cls
            elif kind == "Geometry" and cls == "Mesh":
                summary["geometries"].append(label)
            elif kind == "Deformer" and cls == "BlendShapeChannel":
                summary["blend_shape_channels"] += 1
            elif kind == "AnimationStack":
                summary["animation_stacks"] += 1
            elif kind == "AnimationCurve":
                summary["animation_curves"] += 1
            elif kind in ("Texture", "Video"):
                for field, field_properties, _, _ in _fbx_records(
                    data, grandchildren, object_end, wide
                ):
                    if field == "RelativeFilename":
                        summary["textures"].append(
                            str(_fbx_properties(data, field_properties, 1)[0])
                        )
    return summary


def verify_fbx(
    path: Path,
    shown: Path | None = None,
    expected: Expected | None = None,
    final_name: str | None = None,
) -> None:
    """Binary FBX: the magic and the 16-byte footer magic that the writer ends the file with;
    then ``expected`` read back (:func:`fbx_summary`): the mesh, the joints as limb nodes, one
    blend shape channel per morph target, the animation when there is one, and textures named
    under ``final_name`` (the file's own name, not a temporary's)."""
    where = shown or path
    data = nonempty(path, shown).read_bytes()
    if not data.startswith(_FBX_MAGIC):
        raise ExportError(f"{where}: not a binary FBX")
    if (
        len(data) < 200
        or b"\xf8\x5a\x8c\x6a\xde\xf5\xd9\x7e\xec\xe9\x0c\xe3\x75\x8f\x29\x0b" not in data[-200:]
    ):
        raise ExportError(f"{where}: the FBX footer is missing (a short write?)")
    if expected is None:
        return
    try:
        summary = fbx_summary(path)
    except (ValueError, struct.error) as exc:
        raise ExportError(f"{where}: the FBX does not read back ({exc})") from None
    limbs = sorted(n for n, c in summary["models"].items() if c == "LimbNode")
    if summary["models"].get(expected.mesh) != "Mesh" or not summary["geometries"]:
        raise ExportError(
            f"{where}: the exporter wrote no mesh {expected.mesh} (models: {summary['models']}); "
            "the avatar was not what it exported"
        )
    if limbs != sorted(expected.joints):
        raise ExportError(f"{where}: the joints are {limbs}, expected {sorted(expected.joints)}")
    if summary["blend_shape_channels"] != expected.morph_targets:
        raise ExportError(
            f"{where}: {summary['blend_shape_channels']} blend shape channels, expected "
            f"{expected.morph_targets} morph targets"
        )
    if expected.animated != bool(summary["animation_stacks"] and summary["animation_curves"]):
        raise ExportError(
            f"{where}: {'no' if expected.animated else 'an'} animation was written, "
            f"expected {'one' if expected.animated else 'none'}"
        )
    folder = f"{Path(final_name).stem}.fbm" if final_name is not None else None
    stray = [
        t
        for t in summary["textures"]
        if folder is not None
        and "/" in t.replace("\\", "/")
        and t.replace("\\", "/").split("/")[0] != folder
    ]
    if stray:
        raise ExportError(
            f"{where}: textures are referenced as {stray}, not under {folder}/ (the file's own name)"
        )


def nonempty(path: Path, shown: Path | None = None) -> Path:
    if not path.is_file() or path.stat().st_size == 0:
        raise ExportError(
            f"{shown or path}: {'empty' if path.is_file() else 'missing'} after the export "
            "(disk full?); nothing was kept"
        )
    return path
