"""The exported files' checks, without Blender: the module loads without bpy, and each check
tells a complete file from a short or foreign one (hand-made files here; the exporters' real
files in test_export.py)."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_the_checks_import_without_bpy():
    probe = (
        "import sys, types; addon = types.ModuleType('blender_addon'); "
        f"addon.__path__ = [{str(REPO / 'blender_addon')!r}]; "
        "sys.modules['blender_addon'] = addon; import blender_addon.file_checks; "
        "print('bpy' in sys.modules)"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr


def _glb(document: dict, cut: int = 0) -> bytes:
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    data = b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body
    return data[: len(data) - cut]


def test_a_glb_reads_back_whole_or_is_refused_by_name(tmp_path):
    from blender_addon.file_checks import Expected, ExportError, glb_document, verify_glb

    document = {
        "asset": {"version": "2.0"},
        "meshes": [{"name": "m", "primitives": [{"targets": [{}, {}]}]}],
        "nodes": [{"name": j} for j in ("root", "neck", "jaw", "left_eye", "right_eye")]
        + [{"name": "rig", "extras": {"diffhead_rig": "{}"}}],
        "skins": [{"joints": [0, 1, 2, 3, 4]}],
    }
    good = tmp_path / "good.glb"
    good.write_bytes(_glb(document))
    assert glb_document(good)["meshes"][0]["name"] == "m"
    verify_glb(good, expected=Expected(mesh="m", morph_targets=2, animated=False))
    with pytest.raises(ExportError, match=r"\[2\] morph targets, expected 3"):
        verify_glb(good, expected=Expected(mesh="m", morph_targets=3, animated=False))
    with pytest.raises(ExportError, match="an animation was written|expected one"):
        verify_glb(good, expected=Expected(mesh="m", morph_targets=2, animated=True))
    short = tmp_path / "short.glb"
    short.write_bytes(_glb(document, cut=8))
    with pytest.raises(ExportError, match=r"shown\.glb: the header says"):
        glb_document(short, shown=Path("shown.glb"))
    (tmp_path / "empty.glb").write_bytes(b"")
    with pytest.raises(ExportError, match="empty after the export"):
        glb_document(tmp_path / "empty.glb")


def test_obj_and_mtl_counts_and_names(tmp_path):
    from blender_addon.file_checks import ExportError, verify_mtl, verify_obj

    obj = tmp_path / "a.obj"
    obj.write_text(
        "mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2"
    )  # the last face cut off
    verify_obj(obj, 3, 1, "a.mtl")
    with pytest.raises(ExportError, match="read back 3 vertices and 1 faces"):
        verify_obj(obj, 3, 2, "a.mtl")
    mtl = tmp_path / "a.mtl"
    mtl.write_text("newmtl skin\nmap_Kd a_texture.png\n")
    verify_mtl(mtl, {"skin": "a_texture.png"})
    with pytest.raises(ExportError, match="material skin names"):
        verify_mtl(mtl, {"skin": "other.png"})


def test_an_fbx_without_its_footer_or_magic_is_refused(tmp_path):
    from blender_addon.file_checks import ExportError, fbx_summary, verify_fbx

    path = tmp_path / "a.fbx"
    path.write_bytes(b"Kaydara FBX Binary  \x00\x1a\x00" + struct.pack("<I", 7400) + b"\x00" * 300)
    with pytest.raises(ExportError, match="footer is missing"):
        verify_fbx(path)
    path.write_bytes(b"; FBX 7.4.0 ascii\n" * 20)
    with pytest.raises(ExportError, match="not a binary FBX"):
        verify_fbx(path)
    with pytest.raises(ValueError, match="not a binary FBX"):
        fbx_summary(path)
