"""The operators' file handling: ImportHelper / ExportHelper, the drop handler, names and errors."""

import shutil

import pytest


def test_a_bundle_imports_from_its_folder_its_avatar_json_or_a_drop(
    blender, smoke_bundle, tmp_path
):
    bpy = blender
    json_file = smoke_bundle / "avatar.json"
    assert bpy.ops.diffhead.import_avatar(filepath=str(smoke_bundle)) == {"FINISHED"}
    assert bpy.ops.diffhead.import_avatar(filepath=str(json_file)) == {"FINISHED"}
    # a drop on the 3D view calls invoke with the file set: it imports at once, no file browser
    assert bpy.ops.diffhead.import_avatar("INVOKE_DEFAULT", filepath=str(json_file)) == {"FINISHED"}
    assert len([o for o in bpy.data.objects if o.type == "ARMATURE"]) == 3
    handler = bpy.types.FileHandler.bl_rna_get_subclass_py("DIFFHEAD_FH_avatar")
    assert (
        handler.bl_import_operator == "diffhead.import_avatar"
        and handler.bl_file_extensions == ".json"
    )


def test_an_import_of_what_is_not_a_bundle_names_the_file(blender, smoke_bundle, tmp_path):
    bpy = blender
    other = tmp_path / "settings.json"
    other.write_text("{}")
    with pytest.raises(RuntimeError, match="settings.json: not a bundle's avatar.json"):
        bpy.ops.diffhead.import_avatar(filepath=str(other))
    with pytest.raises(RuntimeError, match="nowhere: no such bundle folder"):
        bpy.ops.diffhead.import_avatar(filepath=str(tmp_path / "nowhere"))
    broken = tmp_path / "broken"
    shutil.copytree(smoke_bundle, broken)
    (broken / "avatar.npz").unlink()
    with pytest.raises(RuntimeError, match="avatar.npz"):
        bpy.ops.diffhead.import_avatar(filepath=str(broken / "avatar.json"))
    assert not [o for o in bpy.data.objects]


def test_the_drop_handler_takes_drops_on_the_3d_view_and_the_outliner_only(blender):
    bpy = blender
    from blender_addon.operators import _drop_target

    screen = bpy.data.screens[0] if bpy.data.screens else None
    if screen is None or not screen.areas:
        pytest.skip("no screen with areas in this Blender session")
    area = screen.areas[0]
    for kind, expected in (("VIEW_3D", True), ("IMAGE_EDITOR", False), ("PROPERTIES", False)):
        area.type = kind
        with bpy.context.temp_override(area=area, screen=screen):
            assert _drop_target(bpy.context) is expected


def test_a_drop_of_another_json_is_declined(tmp_path, smoke_bundle):
    """Issue 27 #14: Blender offers a FileHandler for every file of its extension (``poll_drop``
    does not see the file), so a dropped ``.json`` that is not a bundle's avatar.json is declined
    with a warning, before any popup; a bundle's is imported through the options popup
    (``invoke_popup``, which headless Blender cannot show: ``invoke`` does not run there)."""
    from blender_addon.operators import drop_refusal

    (tmp_path / "settings.json").write_text("{}")
    assert "settings.json is not an avatar bundle's avatar.json" in drop_refusal(
        str(tmp_path / "settings.json")
    )
    (tmp_path / "avatar.json").write_text("{}")
    assert "no avatar.npz beside it" in drop_refusal(str(tmp_path / "avatar.json"))
    assert drop_refusal(str(smoke_bundle / "avatar.json")) is None
