"""Building the rig from a bundle (``blender_addon.rig.build``, ``rig.drivers_math``): the Blender rig
against the bundle's articulation, broken and latent-only bundles, a render of the posed head."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from diffhead_formats.bundle import load_avatar
from tests.blender_addon.helpers import import_avatar, mesh_now, user_object


def _evaluated(bpy, arm, mesh, expression, pose):
    from blender_addon.rig.animation import set_pose

    set_pose(arm, expression, pose)
    return mesh_now(bpy, mesh)


def test_imported_rig_matches_the_bundle_articulation(blender, smoke_bundle):
    bpy = blender
    result, arm, mesh = import_avatar(bpy, smoke_bundle)
    assert result == {"FINISHED"}
    avatar = load_avatar(smoke_bundle)
    keys = mesh.data.shape_keys.key_blocks
    E = avatar.num_expression
    assert [k.name for k in keys][:2] == ["Basis", "Exp000"] and len(keys) == 1 + E + 36
    assert (
        [k.name for k in keys[1:] if k.value != 0.0] == []
        and keys["Exp000"].slider_min <= -3
        and keys["Exp000"].slider_max >= 3
    )
    assert {"root", "neck", "jaw", "left_eye", "right_eye"} <= {b.name for b in arm.data.bones}
    helpers, joints = arm.data.collections["diffhead helpers"], arm.data.collections["FLAME joints"]
    shifted = [b.name[len("MCH-") :] for b in arm.data.bones if b.name.startswith("MCH-")]
    assert shifted and {b.name for b in helpers.bones} == {
        f"{p}{j}" for j in shifted for p in ("MCH-", "DEF-")
    }
    assert {b.name for b in joints.bones} == {
        "root",
        "neck",
        "jaw",
        "left_eye",
        "right_eye",
        "expressions",
    }
    assert (
        not helpers.is_visible and joints.is_visible and all(b.hide_select for b in helpers.bones)
    )
    # a joint the expression moves deforms through its deform bone (-dJ below the control)
    assert [g.name for g in mesh.vertex_groups] == [
        f"DEF-{j}" if j in shifted else j for j in ("root", "neck", "jaw", "left_eye", "right_eye")
    ]
    assert {b.name for b in arm.data.bones if b.use_deform} == {g.name for g in mesh.vertex_groups}
    assert mesh.modifiers[0].type == "ARMATURE" and mesh.parent == arm
    assert tuple(round(a, 6) for a in arm.rotation_euler) == (round(np.pi / 2, 6), 0.0, 0.0)
    assert np.allclose(
        np.array([v.co for v in mesh.data.vertices[:10]]), avatar.rig["v_template"][:10], atol=1e-7
    )
    assert mesh["diffhead_prompt"] == "a zombie" and arm["diffhead_format_version"] == 1
    drivers = list(mesh.data.shape_keys.animation_data.drivers) + list(
        arm.animation_data.drivers if arm.animation_data else []
    )
    not_simple = [
        (fc.data_path, fc.driver.expression)
        for fc in drivers
        if fc.driver.type != "SUM" and not fc.driver.is_simple_expression
    ]
    assert drivers and not not_simple  # they must evaluate with auto-run Python scripts off
    # every driver's F-curve passes the driver's value through (bpy 5.0's driver_add() keys snap
    # values in (0, 1e-4] to 0; 4.x's Generator modifier is the identity but removed too)
    assert not [fc.data_path for fc in drivers if len(fc.keyframe_points) or len(fc.modifiers)]
    rng = np.random.default_rng(0)
    worst = 0.0
    scales = [(1.5, 0.4)] * 4 + [
        (1e-3, 1e-3),
        (1e-5, 1e-4),
    ]  # large faces, and small values (the snap)
    for expression_scale, pose_scale in scales:
        expression = rng.normal(size=E) * expression_scale
        pose = rng.normal(size=(5, 3)) * pose_scale
        blender_vertices = _evaluated(bpy, arm, mesh, expression, pose)
        worst = max(worst, np.abs(blender_vertices - avatar.vertices(expression, pose)).max())
    print(
        f"Blender {bpy.app.version_string} rig vs bundle articulation: max {worst:.2g} m over {len(scales)} random "
        f"expressions and poses ({E} expression keys, 36 pose correctives)"
    )
    assert worst < 1e-6


def test_broken_bundle_is_reported_and_leaves_the_scene_alone(blender, smoke_bundle, tmp_path):
    bpy = blender
    broken = tmp_path / "broken"
    shutil.copytree(smoke_bundle, broken)
    meta = json.loads((broken / "avatar.json").read_text())
    meta["version"] = 42
    (broken / "avatar.json").write_text(json.dumps(meta))
    before = (
        len(bpy.data.objects),
        len(bpy.data.meshes),
        len(bpy.data.materials),
        len(bpy.data.armatures),
    )
    with pytest.raises(RuntimeError, match="version 42"):
        bpy.ops.diffhead.import_avatar(directory=str(broken))
    assert (
        len(bpy.data.objects),
        len(bpy.data.meshes),
        len(bpy.data.materials),
        len(bpy.data.armatures),
    ) == before


def test_latent_only_bundle_gets_the_linear_texture(blender, smoke_bundle, tmp_path):
    bpy = blender
    latent_only = tmp_path / "latent"
    shutil.copytree(smoke_bundle, latent_only)
    meta = json.loads((latent_only / "avatar.json").read_text())
    del meta["files"]["texture"]
    (latent_only / "texture.png").unlink()
    (latent_only / "avatar.json").write_text(json.dumps(meta))
    result, _, mesh = import_avatar(bpy, latent_only)
    assert result == {"FINISHED"}
    image = next(n for n in mesh.active_material.node_tree.nodes if n.type == "TEX_IMAGE").image
    assert tuple(image.size) == (64, 64)


def test_render_of_the_posed_head(blender, smoke_bundle, tmp_path):
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    expression = np.zeros(load_avatar(smoke_bundle).num_expression)
    expression[0] = 3.0  # jaw open
    pose = np.zeros((5, 3))
    pose[2, 0] = 0.3
    pose[1, 1] = 0.4
    _evaluated(bpy, arm, mesh, expression, pose)
    scene = bpy.context.scene
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(camera)
    camera.location = (0.0, -0.8, 0.0)
    camera.rotation_euler = (np.pi / 2, 0.0, 0.0)
    camera.data.lens = 70
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.display.shading.color_type = "TEXTURE"
    scene.render.resolution_x = scene.render.resolution_y = 256
    scene.render.filepath = str(tmp_path / "render.png")
    bpy.ops.render.render(write_still=True)
    out = tmp_path / "render.png"
    assert out.is_file() and out.stat().st_size > 1000


def test_objects_are_named_by_the_one_slug_rule(blender, smoke_bundle, tmp_path):
    """The imported objects' names follow ``prompt_slug``, the rule of the avatar folders."""
    from blender_addon.diffhead_formats.constants import prompt_slug

    renamed = tmp_path / "renamed"
    shutil.copytree(smoke_bundle, renamed)
    meta = json.loads((renamed / "avatar.json").read_text())
    meta["prompt"] = "A, Zombie!"
    (renamed / "avatar.json").write_text(json.dumps(meta))
    _, arm, mesh = import_avatar(blender, renamed)
    slug = prompt_slug("A, Zombie!")
    assert (mesh.name, arm.name) == (slug, f"{slug}_rig") == ("a_zombie", "a_zombie_rig")
    assert mesh["diffhead_prompt"] == "A, Zombie!"


def _texture(mesh):
    return next(n for n in mesh.active_material.node_tree.nodes if n.type == "TEX_IMAGE").image


def test_the_texture_is_packed_so_moving_the_bundle_changes_nothing(
    blender, smoke_bundle, tmp_path
):
    """Packed by default: after the bundle is gone, the saved .blend still has the texture, its
    pixels the bundle's PNG; with Pack Texture off the image links the bundle's file."""
    from PIL import Image

    bpy = blender
    moved = tmp_path / "moved"
    shutil.copytree(smoke_bundle, moved)
    want = (
        np.asarray(Image.open(smoke_bundle / "texture.png").convert("RGB"), np.float64)[::-1] / 255
    )
    _, _, mesh = import_avatar(bpy, moved)
    assert _texture(mesh).packed_file is not None
    assert bytes(_texture(mesh).packed_file.data) == (smoke_bundle / "texture.png").read_bytes()
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    shutil.rmtree(moved)  # moved away, or regenerated: the .blend does not care
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    image = _texture(next(o for o in bpy.data.objects if o.type == "MESH" and o.parent is not None))
    h, w = want.shape[:2]
    assert tuple(image.size) == (w, h)
    pixels = np.zeros(w * h * 4, np.float32)
    image.pixels.foreach_get(pixels)
    assert np.abs(pixels.reshape(h, w, 4)[..., :3] - want).max() < 1e-6
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.diffhead.import_avatar(directory=str(smoke_bundle), pack_images=False) == {
        "FINISHED"
    }
    image = _texture(next(o for o in bpy.data.objects if o.type == "MESH" and o.parent is not None))
    assert (
        image.packed_file is None
        and Path(bpy.path.abspath(image.filepath)) == smoke_bundle / "texture.png"
    )


def _counts(bpy):
    return {
        kind: len(getattr(bpy.data, kind))
        for kind in (
            "objects",
            "meshes",
            "armatures",
            "materials",
            "images",
            "collections",
            "actions",
            "shape_keys",
        )
    }


@pytest.mark.parametrize(
    "where", ["helper_bone", "_add_vertex_groups", "_add_shape_keys", "_add_joint_offset_drivers"]
)
def test_a_failure_midway_leaves_the_scene_exactly_as_it_was(
    blender, smoke_bundle, monkeypatch, where
):
    """Any exception while building (here injected: in Edit Mode while the bones are made, after
    the mesh, midway through the drivers) removes everything the import made and gives back the
    mode, the active object and the selection; the next import works."""
    import blender_addon.rig.build as build

    bpy = blender
    user = user_object(bpy)
    bpy.ops.object.mode_set(mode="EDIT")
    before, mode = _counts(bpy), bpy.context.mode
    assert mode == "EDIT_MESH"
    calls = []

    def fail(*args, **kwargs):
        calls.append(where)
        raise RuntimeError(f"injected failure in {where}")

    monkeypatch.setattr(build, where, fail)
    with pytest.raises(
        RuntimeError,
        match=f"failed, the scene is unchanged: RuntimeError: injected failure in {where}",
    ):
        bpy.ops.diffhead.import_avatar(directory=str(smoke_bundle))
    assert calls and _counts(bpy) == before and bpy.context.mode == mode
    assert bpy.context.view_layer.objects.active == user and list(bpy.context.selected_objects) == [
        user
    ]
    monkeypatch.undo()
    bpy.ops.object.mode_set(mode="OBJECT")
    assert bpy.ops.diffhead.import_avatar(directory=str(smoke_bundle)) == {"FINISHED"}
    assert (
        _counts(bpy)["objects"] == before["objects"] + 2 + 6
    )  # the rig, the head, the six controls' widgets


def test_objects_go_into_a_collection_of_their_own_in_the_active_one(blender, smoke_bundle):
    bpy = blender
    target = bpy.data.collections.new("characters")
    bpy.context.scene.collection.children.link(target)
    bpy.context.view_layer.active_layer_collection = (
        bpy.context.view_layer.layer_collection.children["characters"]
    )
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    (own,) = target.children
    assert (
        own.name == "a_zombie"
        and set(own.objects) == {arm, mesh}
        and not bpy.context.scene.collection.objects
    )


def test_a_linked_avatar_is_animated_through_a_library_override(blender, smoke_bundle, tmp_path):
    """A studio links the character from its own .blend and overrides it: the expression and
    the bones can be set on the override, they move the mesh, and they survive save and reload."""
    bpy = blender
    _, arm, _ = import_avatar(bpy, smoke_bundle)
    name = arm.users_collection[0].name
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "character.blend"))
    bpy.ops.wm.read_homefile(use_empty=True)
    with bpy.data.libraries.load(str(tmp_path / "character.blend"), link=True) as (_, linked):
        linked.collections = [name]
    scene = bpy.context.scene
    instance = bpy.data.objects.new("character", None)
    instance.instance_type, instance.instance_collection = "COLLECTION", linked.collections[0]
    scene.collection.objects.link(instance)
    override = linked.collections[0].override_hierarchy_create(scene, bpy.context.view_layer)
    arm = next(o for o in override.all_objects if o.type == "ARMATURE")
    mesh = next(o for o in override.all_objects if o.type == "MESH" and o.parent is not None)
    assert arm.override_library is not None
    rest = _world_vertices(bpy, mesh)
    values = list(arm.pose.bones["expressions"]["diffhead_expression"])
    values[0], values[1] = 2.0, -1.0
    arm.pose.bones["expressions"]["diffhead_expression"] = values
    arm.pose.bones["jaw"].diffhead_rotation = (0.3, 0.0, 0.0)
    bpy.context.view_layer.update()
    posed = _world_vertices(bpy, mesh)
    assert np.abs(posed - rest).max() > 1e-3
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    arm = next(
        o for o in bpy.data.objects if o.type == "ARMATURE" and o.override_library is not None
    )
    mesh = next(
        o
        for o in bpy.data.objects
        if o.type == "MESH" and o.override_library is not None and o.parent is not None
    )
    assert list(arm.pose.bones["expressions"]["diffhead_expression"])[:2] == [2.0, -1.0]
    assert np.abs(_world_vertices(bpy, mesh) - posed).max() < 1e-6


def _world_vertices(bpy, obj):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        co = np.zeros(3 * len(mesh.vertices))
        mesh.vertices.foreach_get("co", co)
        return (
            co.reshape(-1, 3) @ np.array(evaluated.matrix_world)[:3, :3].T
            + np.array(evaluated.matrix_world)[:3, 3]
        )
    finally:
        evaluated.to_mesh_clear()


def test_expressions_beyond_ten_are_not_clamped(blender, smoke_bundle):
    """Issue 27 #12: Blender clamps a shape key's value to +-10, so a coefficient of 12 showed as 10
    (18 mm off) while the joints moved with 12. The keys hold 10 x their blend shape: the rig
    follows coefficients to +-100, to 1e-6 m of the bundle's articulation."""
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    avatar = load_avatar(smoke_bundle)
    E = avatar.num_expression
    pose = np.zeros((5, 3))
    worst = 0.0
    for k, value in ((0, 12.0), (1, -25.0), (0, 60.0), (2, -99.0)):
        expression = np.zeros(E)
        expression[k] = value
        worst = max(
            worst,
            np.abs(
                _evaluated(bpy, arm, mesh, expression, pose) - avatar.vertices(expression, pose)
            ).max(),
        )
    print(f"expressions 12, -25, 60, -99: rig vs bundle max {worst:.2g} m")
    assert worst < 1e-6
    assert (
        arm.pose.bones["expressions"].id_properties_ui("diffhead_expression").as_dict()["max"]
        >= 100
    )


@pytest.mark.parametrize("topology", ["stand-in", "real FLAME"])
def test_the_joints_are_controls_an_animator_can_see_and_pick(blender, request, tmp_path, topology):
    """Issue 27 #2: each joint has a custom shape (in a hidden widgets collection), a bone colour,
    and the armature is drawn in front of the head; the jaw's shape reaches the chin (the bone
    itself points up), the eyes' rings sit in front of the eyeballs; the driven helper and deform
    bones stay hidden and unselectable."""
    if topology == "stand-in":
        bundle = request.getfixturevalue("smoke_bundle")
    else:
        from tests.blender_addon.engine_reference import write_head_arrays_bundle

        bundle = write_head_arrays_bundle(
            request.getfixturevalue("flame_partial_arrays"), tmp_path / "real"
        )
    bpy = blender
    _, arm, mesh = import_avatar(bpy, bundle)
    avatar = load_avatar(bundle)
    assert arm.show_in_front
    joints = avatar.rig["J_regressor"].astype(np.float64) @ avatar.rig["v_template"].astype(
        np.float64
    )
    for j, name in enumerate(("root", "neck", "jaw", "left_eye", "right_eye")):
        pb = arm.pose.bones[name]
        shape = pb.custom_shape
        assert shape is not None and shape.type == "MESH" and not pb.use_custom_shape_bone_size
        assert pb.bone.color.palette != "DEFAULT" and not pb.bone.hide_select
        assert all(c.hide_viewport and c.hide_render for c in shape.users_collection)
        points = (
            np.array([v.co for v in shape.data.vertices]) + joints[j]
        )  # bone space = FLAME's axes here
        if name == "jaw":
            v = avatar.rig["v_template"].astype(np.float64)
            jaw_mesh = v[avatar.rig["weights"][:, 2] > 0.5]
            below = jaw_mesh[
                jaw_mesh[:, 1] < joints[2, 1] - 0.03
            ]  # the jaw under its joint, the throat included
            chin = below[np.argmax(below[:, 2])]  # its most forward point
            assert np.linalg.norm(points - chin, axis=1).min() < 0.015
        if name.endswith("_eye"):
            assert points[:, 2].min() > joints[j, 2]  # in front of the eyeball's centre
    driven = [b for b in arm.data.bones if b.name.startswith(("MCH-", "DEF-"))]
    assert (
        all(b.hide_select for b in driven)
        and not arm.data.collections["diffhead helpers"].is_visible
    )


def test_a_linked_duplicate_is_named_with_the_rig_its_face_follows(blender, smoke_bundle):
    """Alt+D shares the mesh, and the drivers on its shape keys read the first rig: the copy's
    face follows the original. The panel and the export say so and point to Shift+D."""
    from blender_addon.names import EXPRESSION_PROPERTY
    from blender_addon.rig.animation import avatar_mesh, linked_duplicate_warning, set_pose

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj in (arm, mesh))
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.object.duplicate(linked=True) == {"FINISHED"}
    (copy,) = [o for o in bpy.context.selected_objects if o.type == "ARMATURE"]
    copy_mesh = avatar_mesh(copy)
    assert copy != arm and copy_mesh.data == mesh.data
    # the fact the warning states: the copy's expression does not move its face, the original's does
    expression = np.zeros(len(arm.pose.bones["expressions"][EXPRESSION_PROPERTY]))
    expression[:3] = (3.0, -2.0, 2.0)
    before = mesh_now(bpy, copy_mesh).copy()
    set_pose(copy, expression=expression)
    bpy.context.view_layer.update()
    assert np.abs(mesh_now(bpy, copy_mesh) - before).max() < 1e-9
    set_pose(arm, expression=expression)
    bpy.context.view_layer.update()
    assert np.abs(mesh_now(bpy, copy_mesh) - before).max() > 1e-3
    warning = linked_duplicate_warning(copy)
    assert warning and arm.name in warning and "Shift+D" in warning and "Alt+D" in warning
    assert linked_duplicate_warning(arm) is None  # the original follows its own rig
    # a Shift+D copy is an avatar of its own: no warning
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj in (arm, mesh))
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.object.duplicate(linked=False) == {"FINISHED"}
    (own,) = [o for o in bpy.context.selected_objects if o.type == "ARMATURE"]
    assert linked_duplicate_warning(own) is None


def test_apply_scale_on_the_armature_is_named_and_an_object_scale_is_not(blender, smoke_bundle):
    """Apply Scale changes the bones' rest but not the joint shifts the drivers hold in metres,
    so the face no longer follows FLAME's at an expression; scaling the object is fine."""
    from blender_addon.rig.animation import rest_scale_warning

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    assert rest_scale_warning(arm) is None
    arm.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    assert rest_scale_warning(arm) is None  # an object's scale: the rig follows it
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj == arm)
    bpy.context.view_layer.objects.active = arm
    assert bpy.ops.object.transform_apply(location=False, rotation=False, scale=True) == {
        "FINISHED"
    }
    warning = rest_scale_warning(arm)
    assert warning and "x2" in warning and "Apply Scale" in warning


def test_bake_action_keys_on_driven_bones_are_named_and_removed(blender, smoke_bundle):
    """Bake Action with Only Selected off keys every bone, the hidden MCH- and DEF- ones too:
    their drivers override the keys (the face is right), but other tools read them. The panel
    and the export name them; Remove Driven-Bone Keys deletes them and the face stays."""
    from blender_addon.names import OP_REMOVE_DRIVEN_KEYS, is_driven_bone
    from blender_addon.rig.animation import driven_bone_keys, driven_bone_keys_warning

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    scene = bpy.context.scene
    jaw = arm.pose.bones["jaw"]
    jaw.rotation_mode = "XYZ"
    for frame, angle in ((1, 0.0), (9, 0.3)):
        jaw.rotation_euler = (angle, 0.0, 0.0)
        jaw.keyframe_insert("rotation_euler", frame=frame)
    assert driven_bone_keys_warning(arm) is None  # the animator's own keys: nothing to say
    for obj in bpy.context.view_layer.objects:
        obj.select_set(obj == arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="POSE")
    assert bpy.ops.nla.bake(
        frame_start=1, frame_end=9, only_selected=False, visual_keying=True, bake_types={"POSE"}
    ) == {"FINISHED"}
    bpy.ops.object.mode_set(mode="OBJECT")
    keyed = driven_bone_keys(arm)
    assert keyed and all(is_driven_bone(fc.data_path.split('"')[1]) for fc in keyed)
    warning = driven_bone_keys_warning(arm)
    assert warning and "Bake Action" in warning and "Remove Driven-Bone Keys" in warning
    scene.frame_set(1)
    first = mesh_now(bpy, mesh).copy()
    scene.frame_set(5)
    before = mesh_now(bpy, mesh).copy()
    assert np.abs(before - first).max() > 1e-3  # the baked jaw moves the face
    with bpy.context.temp_override(object=arm, active_object=arm):
        assert getattr(bpy.ops.diffhead, OP_REMOVE_DRIVEN_KEYS.split(".")[1])() == {"FINISHED"}
    assert driven_bone_keys(arm) == [] and driven_bone_keys_warning(arm) is None
    scene.frame_set(1)
    scene.frame_set(5)
    assert np.abs(mesh_now(bpy, mesh) - before).max() < 1e-7  # the drivers set those bones


def test_expression_components_carry_the_head_models_names(blender, smoke_bundle, tmp_path):
    """The stand-in head names its expression components ("jaw_open", "smile", ...): the
    bundle records them, the rig keeps them for the Expressions panel's sliders, and an export's
    rig description carries them to an engine (and the viewer)."""
    import json as json_module
    import struct

    from diffhead_formats.bundle import read_bundle
    from optimizer.head.standin import EXPRESSION_NAMES

    bpy = blender
    bundle = read_bundle(smoke_bundle)
    assert bundle.expression_names == list(EXPRESSION_NAMES[: bundle.num_expression])
    from blender_addon.portable_rig import rig_description
    from blender_addon.rig.animation import expression_names

    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    assert expression_names(arm) == bundle.expression_names
    assert rig_description(arm)["expression_names"] == bundle.expression_names
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.export_avatar(filepath=str(tmp_path / "named.glb")) == {"FINISHED"}
    data = (tmp_path / "named.glb").read_bytes()
    length = struct.unpack("<I", data[12:16])[0]
    gltf = json_module.loads(data[20 : 20 + length])
    described = [
        n["extras"]["diffhead_rig"] for n in gltf["nodes"] if "diffhead_rig" in n.get("extras", {})
    ]
    assert described and described[0]["expression_names"][:2] == ["jaw_open", "smile"]
