"""Build a rigged FLAME head in the scene from a validated bundle (bpy code only here).

Expressions are set on the rig: the ``diffhead_expression`` property of its ``expressions``
control bone (one coefficient per component; the panel shows sliders, sequences keyframe it;
a pose bone's property, so that Blender's Pose Library, Copy / Paste Pose and keying sets hold
it). The ``Exp###``
shape keys follow it by drivers, because the bones need the expression too (FLAME's joints
move with it, see ``drivers_math``).

The mesh and armature data stay in FLAME's frame (metres, +Y up, face towards +Z); the
armature object is rotated +90 degrees about X so the head stands Z-up in Blender
(``to_blender_up``). Bones point +Y in armature space with roll 0, so their rest orientation
is the identity and a FLAME axis-angle is a bone's local rotation as it is.

Each FLAME joint is a control bone the animator poses, in any rotation mode, under any
constraint. A joint the expression moves (by ``dJ``) has two driven bones around it: a helper
above (location ``+dJ``) and a deform bone below (location ``-dJ``) that carries its vertex
group; FLAME's rotation about the shifted joint ``J + dJ`` is then Blender's own bone chain,
``T(J + dJ) R T(-J - dJ)``, whatever ``R`` is. No driver reads a bone's rotation but the pose
correctives, which read each control's evaluated rotation (``TRANSFORMS`` variables: the
rotation mode and constraints included); nothing in the armature depends on them, so there is
no dependency cycle.

The names of what is built (properties, shape keys, helper bones) are the add-on's ``names``.
"""

from __future__ import annotations

import json
import math

import bpy
import numpy as np

from ..diffhead_formats.bundle import Bundle, latent_to_rgb
from ..diffhead_formats.constants import prompt_slug
from ..names import (
    BUNDLE_PROPERTY,
    EXPRESSION_BONE,
    EXPRESSION_KEY_SCALE_PROPERTY,
    EXPRESSION_NAMES_PROPERTY,
    EXPRESSION_PROPERTY,
    FORMAT_VERSION_PROPERTY,
    GENERATOR_PROPERTY,
    HELPER_BONE_COLLECTION,
    JOINT_BONE_COLLECTION,
    JOINT_NAMES,
    JOINT_PROPERTY,
    OLD_HELPER_BONE_SUFFIX,
    POSE_KEY_PREFIX,
    PROMPT_PROPERTY,
    REST_SIZE_PROPERTY,
    deform_bone,
    expression_key,
    helper_bone,
    is_driven_bone,
    joint_shift_piece_property,
    joint_shift_property,
    pose_key,
)
from . import drivers_math
from .controls import add_controls

BONE_LENGTH = 0.01  # 1 cm, as the official FLAME add-on
EXPRESSION_SLIDER = 3.0  # soft range of the expression sliders
KEY_RANGE = 10.0  # Blender clamps shape-key values to their slider range; 10 is its widest
#: an ``Exp###`` key holds 10 x its blend shape, driven by coefficient / 10: coefficients to +-100
#: (names.EXPRESSION_KEY_SCALE_PROPERTY; at 1 a sequence's 12 showed as 10)
EXPRESSION_KEY_SCALE = 10.0


def to_blender_up(obj) -> None:
    """FLAME's +Y up shown as Blender's +Z up, by the object's rotation (the data is untouched)."""
    obj.rotation_mode = "XYZ"
    obj.rotation_euler = (math.pi / 2, 0.0, 0.0)


def _joints(rig) -> np.ndarray:
    return rig["J_regressor"].astype(np.float64) @ rig["v_template"].astype(np.float64)


def _build_mesh(name: str, rig) -> bpy.types.Object:
    v = rig["v_template"].astype(np.float32)
    f = rig["f"].astype(np.int32)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(v))
    mesh.vertices.foreach_set("co", v.ravel())
    mesh.loops.add(f.size)
    mesh.loops.foreach_set("vertex_index", f.ravel())
    mesh.polygons.add(len(f))
    mesh.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    mesh.polygons.foreach_set("loop_total", np.full(len(f), 3, dtype=np.int32))
    uv = mesh.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", rig["vt"].astype(np.float32)[rig["ft"].ravel()].ravel())
    mesh.update(calc_edges=True)
    mesh.validate(verbose=False)
    mesh.polygons.foreach_set("use_smooth", np.ones(len(f), dtype=bool))
    return bpy.data.objects.new(name, mesh)


def _build_material(name: str, bundle: Bundle, pack: bool = True) -> tuple[bpy.types.Material, str]:
    if bundle.texture_png is not None:
        image = bpy.data.images.load(str(bundle.texture_png), check_existing=False)
        image.name = f"{name}_texture"
        how = "baked RGB texture"
        if (
            pack
        ):  # the .blend keeps this texture: moving the bundle or regenerating it changes nothing
            image.pack()
        else:
            how += ", linked to the bundle's texture.png"
    else:
        rgb = latent_to_rgb(
            bundle.texture_latent, bundle.meta.get("latent_to_rgb")
        )  # (h, w, 3), row 0 = top
        h, w = rgb.shape[:2]
        image = bpy.data.images.new(f"{name}_texture", w, h, alpha=True)
        rgba = np.concatenate(
            [rgb[::-1].astype(np.float32) / 255, np.ones((h, w, 1), np.float32)], -1
        )
        image.pixels.foreach_set(rgba.ravel())
        image.pack()
        how = "latent texture decoded with the linear approximation (no texture.png in the bundle)"
    mat = bpy.data.materials.new(f"{name}_material")
    if bpy.app.version < (
        5,
        0,
        0,
    ):  # 5.0 materials always have their node tree (use_nodes is deprecated)
        mat.use_nodes = True
    nodes = mat.node_tree.nodes
    bsdf = next(n for n in nodes if n.type == "BSDF_PRINCIPLED")
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.location = (-400, 200)
    mat.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.6
    return mat, how


def _build_armature(
    name: str, bundle: Bundle, offsets: dict[int, np.ndarray], collection
) -> bpy.types.Object:
    rig = bundle.rig
    names = bundle.meta.get("joint_names") or list(JOINT_NAMES)
    joints = _joints(rig)
    parents = bundle.parents
    arm = bpy.data.armatures.new(name)
    arm_obj = bpy.data.objects.new(name, arm)
    collection.objects.link(arm_obj)
    view_layer = bpy.context.view_layer
    previous = view_layer.objects.active
    view_layer.objects.active = arm_obj
    bpy.ops.object.mode_set(mode="EDIT")
    bones = {}

    def new_bone(bone_name: str, head, length: float, deform: bool):
        b = arm.edit_bones.new(bone_name)
        b.head = head
        b.tail = np.asarray(head, np.float64) + np.array([0.0, length, 0.0])
        b.roll = 0.0
        b.use_deform = deform
        b.use_connect = False
        bones[bone_name] = b
        return b

    for j, joint_name in enumerate(names):
        parent = (
            bones[skin_bone_name(names[parents[j]], offsets, names)] if parents[j] >= 0 else None
        )
        control = new_bone(joint_name, joints[j], BONE_LENGTH, deform=j not in offsets)
        if j in offsets:  # the expression-dependent shift: +dJ above the control, -dJ below it
            helper = new_bone(helper_bone(joint_name), joints[j], BONE_LENGTH / 2, deform=False)
            helper.parent = parent
            control.parent = helper
            new_bone(
                deform_bone(joint_name), joints[j], BONE_LENGTH / 2, deform=True
            ).parent = control
        else:
            control.parent = parent
    # the expressions control, in front of the forehead, following the head (a child of the
    # neck's skin bone): the joints' shifts read its property, which does not depend on its pose,
    # so no dependency cycle (checked on 4.5 and 5.0)
    v = rig["v_template"].astype(np.float64)
    eyes = (joints[3] + joints[4]) / 2 if len(joints) > 4 else joints[0]
    control = new_bone(
        EXPRESSION_BONE, (0.0, eyes[1] + 0.06, v[:, 2].max() + 0.03), BONE_LENGTH, deform=False
    )
    control.parent = bones[skin_bone_name(names[1], offsets, names)]
    joints = arm.collections.new(JOINT_BONE_COLLECTION)
    helpers = arm.collections.new(HELPER_BONE_COLLECTION)
    for bone_name, bone in bones.items():
        driven = is_driven_bone(bone_name)
        (helpers if driven else joints).assign(bone)
        bone.hide_select = driven
    helpers.is_visible = False  # driven, never posed by hand
    bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = previous
    for (
        joint_name
    ) in names:  # the joints are found by this, not by their names (users rename bones)
        arm.bones[joint_name][JOINT_PROPERTY] = joint_name
    for pb in arm_obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return arm_obj


def skin_bone_name(joint_name: str, offsets, names) -> str:
    """The bone that deforms joint ``joint_name``'s vertices (and parents its child joints): its
    deform bone where the expression moves the joint, else the joint's bone itself."""
    return deform_bone(joint_name) if names.index(joint_name) in offsets else joint_name


def _add_vertex_groups(obj, rig, names, offsets) -> None:
    weights = rig["weights"].astype(np.float32)
    for j, joint_name in enumerate(names):
        group = obj.vertex_groups.new(name=skin_bone_name(joint_name, offsets, names))
        w = weights[:, j]
        nz = np.flatnonzero(w > 0)
        # one call per distinct weight: vertex_groups have no foreach_set
        values, inverse = np.unique(w[nz], return_inverse=True)
        for k, value in enumerate(values):
            group.add(nz[inverse == k].tolist(), float(value), "REPLACE")


def _add_driver(owner, data_path: str, index: int = -1) -> bpy.types.Driver:
    """A driver whose F-curve passes its value through unchanged.

    ``driver_add()`` gives the new F-curve a Generator modifier (4.x) or two Bezier keys (5.0),
    and evaluating those snaps small values to 0 on 5.0.1 (a ``4.7e-06*e`` driver read 0, a
    rig error of 5e-5 m): with no keys and no modifiers the F-curve is the driver's value."""
    fcurve = owner.driver_add(data_path, index)
    for modifier in list(fcurve.modifiers):
        fcurve.modifiers.remove(modifier)
    fcurve.keyframe_points.clear()
    return fcurve.driver


def _prop_variable(driver, name: str, arm_obj, data_path: str) -> None:
    """A driver variable reading one property of the rig object."""
    var = driver.variables.new()
    var.name = name
    var.type = "SINGLE_PROP"
    var.targets[0].id_type = "OBJECT"
    var.targets[0].id = arm_obj
    var.targets[0].data_path = data_path


def _rotation_variables(driver, arm_obj, bone: str) -> None:
    """The bone's evaluated local rotation as a quaternion ``w x y z`` (``TRANSFORMS`` in its
    transform space: any rotation mode, constraints included; the raw
    ``rotation_quaternion`` these read before ignored Euler modes and constraints)."""
    for name in "wxyz":
        var = driver.variables.new()
        var.name = name
        var.type = "TRANSFORMS"
        target = var.targets[0]
        target.id = arm_obj
        target.bone_target = bone
        target.transform_type = f"ROT_{name.upper()}"
        target.rotation_mode = "QUATERNION"
        target.transform_space = "LOCAL_SPACE"


def _expression_variable(driver, arm_obj, k: int, name: str) -> None:
    _prop_variable(
        driver, name, arm_obj, f'pose.bones["{EXPRESSION_BONE}"]["{EXPRESSION_PROPERTY}"][{k}]'
    )


def _add_shape_keys(obj, rig, arm_obj, names) -> None:
    """Basis, one key per expression component (driven by the rig's expression property) and
    the 36 pose correctives (driven by the bones' quaternions)."""
    v = rig["v_template"].astype(np.float64)
    basis = obj.shape_key_add(name="Basis", from_mix=False)
    basis.interpolation = "KEY_LINEAR"
    dirs = rig["shapedirs"].astype(np.float64)
    E = dirs.shape[2]
    owner = arm_obj.pose.bones[EXPRESSION_BONE]
    owner[EXPRESSION_PROPERTY] = [0.0] * E
    limit = KEY_RANGE * EXPRESSION_KEY_SCALE  # what the keys follow: the property may not go beyond
    owner.id_properties_ui(EXPRESSION_PROPERTY).update(
        min=-limit,
        max=limit,
        soft_min=-EXPRESSION_SLIDER,
        soft_max=EXPRESSION_SLIDER,
        description="FLAME expression coefficients",
    )
    # a linked character is animated through a library override: without this its expression
    # could be changed there but would not be saved
    owner.property_overridable_library_set(f'["{EXPRESSION_PROPERTY}"]', True)
    obj[EXPRESSION_KEY_SCALE_PROPERTY] = EXPRESSION_KEY_SCALE
    for k in range(E):
        key = obj.shape_key_add(name=expression_key(k), from_mix=False)
        key.data.foreach_set(
            "co", (v + EXPRESSION_KEY_SCALE * dirs[:, :, k]).astype(np.float32).ravel()
        )
        key.slider_min, key.slider_max = -KEY_RANGE, KEY_RANGE
        key.value = 0.0
        driver = _add_driver(key, "value")
        driver.type = "SCRIPTED"
        _expression_variable(driver, arm_obj, k, "e")
        driver.expression = f"e/{EXPRESSION_KEY_SCALE:g}"
    posedirs = rig["posedirs"].astype(np.float64)
    for p, (joint, expression) in enumerate(drivers_math.corrective_expressions(len(names))):
        key = obj.shape_key_add(name=pose_key(p), from_mix=False)
        key.data.foreach_set("co", (v + posedirs[:, :, p]).astype(np.float32).ravel())
        key.slider_min, key.slider_max = -2.0, 2.0
        key.value = 0.0
        driver = _add_driver(key, "value")
        driver.type = "SCRIPTED"
        _rotation_variables(driver, arm_obj, names[joint])
        driver.expression = expression


def _corrective_drivers(rig):
    """``(shape keys, [the pose correctives' driver F-curves])`` of the rig's mesh (None and []
    when it has none)."""
    from .animation import avatar_mesh

    mesh = avatar_mesh(rig)
    key = mesh.data.shape_keys if mesh is not None else None
    if key is None or key.animation_data is None:
        return key, []
    return key, [
        fc
        for fc in key.animation_data.drivers
        if fc.data_path.startswith(f'key_blocks["{POSE_KEY_PREFIX}')
    ]


def pose_correctives_on(rig) -> bool:
    """Whether the rig's pose correctives follow its joints (their drivers are not muted)."""
    return not any(fc.mute for fc in _corrective_drivers(rig)[1])


def set_pose_correctives(rig, enable: bool) -> int:
    """Mute (and zero) or unmute the 36 pose correctives' drivers, as the official FLAME add-on's
    switch does for playback speed; returns how many changed state. The exports write their own
    correctives from the pose, whichever way this is."""
    key, drivers = _corrective_drivers(rig)
    changed = 0
    for fcurve in drivers:
        if fcurve.mute == enable:
            fcurve.mute = not enable
            changed += 1
            if not enable:  # a muted driver leaves its last value: the rest shape instead
                key.path_resolve(fcurve.data_path.rsplit(".", 1)[0]).value = 0.0
    if key is not None:
        key.update_tag()
    return changed


def _retarget_rotation_variables(driver, rig, bone_name: str) -> int:
    """Point a driver's ``w x y z`` variables at ``bone_name``: :func:`_rotation_variables`, or
    the raw ``rotation_quaternion`` reads of rigs imported before them."""
    name = bpy.utils.escape_identifier(bone_name)
    changed = 0
    for variable in driver.variables:
        if variable.name not in ("w", "x", "y", "z"):
            continue
        target = variable.targets[0]
        if target.id != rig:
            continue
        if variable.type == "TRANSFORMS":
            if target.bone_target != bone_name:
                target.bone_target = bone_name
                changed += 1
        else:
            path = f'pose.bones["{name}"].rotation_quaternion[{"wxyz".index(variable.name)}]'
            if target.data_path != path:
                target.data_path = path
                changed += 1
    return changed


def _retarget_expression_variables(rig, key) -> int:
    """Point the variables that read the expression (the ``Exp###`` keys', the joint shifts')
    at the expressions bone under its current name."""
    from .animation import expression_path

    path = expression_path(rig)
    suffix = f'["{EXPRESSION_PROPERTY}"]'
    changed = 0
    for owner in (key, rig):
        drivers = (
            owner.animation_data.drivers
            if owner is not None and owner.animation_data is not None
            else ()
        )
        for fcurve in drivers:
            for variable in fcurve.driver.variables:
                target = variable.targets[0]
                if (
                    variable.type != "SINGLE_PROP"
                    or target.id != rig
                    or suffix + "[" not in target.data_path
                ):
                    continue
                head, index = target.data_path.rsplit(suffix, 1)
                if head + suffix != path:
                    target.data_path = path + index
                    changed += 1
        if changed and owner is not None:
            owner.update_tag()
    return changed


def retarget_joint_drivers(rig) -> int:
    """Point the drivers that read the joints' rotations (the pose correctives on the mesh's
    shape keys; on rigs imported before the deform bones, also the helper bones' locations) at
    the joints' bones under their current names; returns how many variables changed. Blender
    does not follow a bone's rename in the drivers of other datablocks (measured on 4.5 and
    5.0: after ``jaw`` -> ``Jaw`` the jaw's and eyes' 36 corrective variables read a missing
    bone, 0, and divided by zero). Called by the add-on's depsgraph handler (``registration``)
    after a change to an armature."""
    from .animation import avatar_mesh, joint_bones

    bones = joint_bones(rig)
    changed = 0
    mesh = avatar_mesh(rig)
    key = mesh.data.shape_keys if mesh is not None else None
    changed += _retarget_expression_variables(rig, key)
    if key is not None and key.animation_data is not None:
        for p, (joint, _) in enumerate(drivers_math.corrective_expressions(len(bones))):
            fcurve = key.animation_data.drivers.find(f'key_blocks["{pose_key(p)}"].value')
            if fcurve is not None:
                changed += _retarget_rotation_variables(fcurve.driver, rig, bones[joint].name)
        if changed:
            key.update_tag()
    helpers = 0
    if (
        rig.animation_data is not None
    ):  # only rigs imported before have helpers that read a rotation
        for flame_name, pb in zip(JOINT_NAMES, bones):
            helper = rig.pose.bones.get(f"{flame_name}{OLD_HELPER_BONE_SUFFIX}")
            for axis in range(3) if helper is not None else ():
                fcurve = rig.animation_data.drivers.find(
                    helper.path_from_id("location"), index=axis
                )
                if fcurve is not None:
                    helpers += _retarget_rotation_variables(fcurve.driver, rig, pb.name)
    if helpers:
        rig.update_tag()
    return changed + helpers


def _add_joint_offset_drivers(arm_obj, names, offsets: dict[int, np.ndarray]) -> None:
    """The helper bones' locations ``+dJ_j`` and the deform bones' ``-dJ_j``, with
    ``dJ_j = D_j @ expression`` (see the module docstring): linear in the expression, never a
    rotation.

    Driver expressions hold 255 characters, so ``dJ`` is summed in pieces: each piece a
    property of the rig driven by a short linear expression, each axis a ``SUM`` driver of its
    pieces, and each location a driver of that sum."""
    for j, D in offsets.items():  # D: (3, E)
        joint = names[j]
        shift = joint_shift_property(joint)
        arm_obj[shift] = [0.0, 0.0, 0.0]
        for axis in range(3):
            pieces = drivers_math.linear_chunks(D[axis])
            for p, chunk in enumerate(pieces):
                prop = joint_shift_piece_property(joint, axis, p)
                arm_obj[prop] = 0.0
                driver = _add_driver(arm_obj, f'["{prop}"]')
                driver.type = "SCRIPTED"
                for k, _ in chunk:
                    _expression_variable(driver, arm_obj, k, f"e{k}")
                driver.expression = "+".join(term for _, term in chunk)
            total = _add_driver(arm_obj, f'["{shift}"]', axis)
            total.type = "SUM"
            for p in range(len(pieces)):
                _prop_variable(
                    total, f"p{p}", arm_obj, f'["{joint_shift_piece_property(joint, axis, p)}"]'
                )
        for bone, sign in ((helper_bone(joint), ""), (deform_bone(joint), "-")):
            for axis in range(3):
                driver = _add_driver(arm_obj.pose.bones[bone], "location", axis)
                driver.type = "SCRIPTED"
                _prop_variable(driver, "d", arm_obj, f'["{shift}"][{axis}]')
                driver.expression = f"{sign}d"


#: the ``bpy.data`` collections an import adds to (what a failed import removes again)
CREATED = (
    "objects",
    "meshes",
    "armatures",
    "materials",
    "images",
    "collections",
    "actions",
    "shape_keys",
)


def _snapshot() -> dict[str, set]:
    return {kind: set(getattr(bpy.data, kind)) for kind in CREATED}


def remove_created(before: dict[str, set]) -> None:
    """Remove every datablock made since ``before`` (a failed import: the scene as it was).
    Leaves Edit Mode first (a failure while the bones are built)."""
    if bpy.context.object is not None and bpy.context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    for kind in CREATED:
        if kind == "shape_keys":  # owned by their mesh: freed with it
            continue
        data = getattr(bpy.data, kind)
        for block in [b for b in data if b not in before[kind]]:
            data.remove(block)


def build_avatar(
    bundle: Bundle, name: str | None = None, pack_images: bool = True, parent_collection=None
) -> tuple[bpy.types.Object, bpy.types.Object, str]:
    """Create the avatar's armature and mesh in a new collection (named like the mesh).

    On any exception everything made so far is removed before it propagates.

    Args:
        bundle: a read bundle (``diffhead_formats.bundle.read_bundle``).
        name: the objects' base name (default: the prompt's slug).
        pack_images: pack the texture into the .blend; off, it links to the bundle's
            ``texture.png`` (the decoded latent texture is always packed).
        parent_collection: where the new collection goes (default: the scene's).

    Returns:
        ``(armature object, mesh object, texture note)``, the note saying which texture the
        material shows.
    """
    before = _snapshot()
    try:
        return _build_avatar(
            bundle, name, pack_images, parent_collection or bpy.context.scene.collection
        )
    except BaseException:
        remove_created(before)
        raise


def _build_avatar(bundle: Bundle, name: str | None, pack_images: bool, parent_collection):
    rig = bundle.rig
    name = name or prompt_slug(bundle.prompt, 40)  # the one slug rule (the avatar folders' too)
    names = list(bundle.meta.get("joint_names") or JOINT_NAMES)
    D = drivers_math.joint_expression_offsets(rig["J_regressor"], rig["shapedirs"])
    offsets = {j: D[j] for j in range(len(names)) if np.abs(D[j]).max() > 1e-9}
    collection = bpy.data.collections.new(name)
    parent_collection.children.link(collection)
    arm_obj = _build_armature(f"{name}_rig", bundle, offsets, collection)
    obj = _build_mesh(name, rig)
    collection.objects.link(obj)
    obj.parent = arm_obj
    mat, how = _build_material(name, bundle, pack_images)
    obj.data.materials.append(mat)
    _add_vertex_groups(obj, rig, names, offsets)
    modifier = obj.modifiers.new("Armature", "ARMATURE")
    modifier.object = arm_obj
    modifier.use_deform_preserve_volume = False
    _add_shape_keys(obj, rig, arm_obj, names)
    if offsets:
        _add_joint_offset_drivers(arm_obj, names, offsets)
    add_controls(arm_obj, rig, _joints(rig), collection, name)
    to_blender_up(arm_obj)
    from .animation import rest_size

    arm_obj[REST_SIZE_PROPERTY] = rest_size(arm_obj)
    if bundle.expression_names:
        arm_obj[EXPRESSION_NAMES_PROPERTY] = json.dumps(bundle.expression_names)
    from .presets import add_presets

    add_presets(arm_obj, bundle)
    for target in (obj, arm_obj):
        target[PROMPT_PROPERTY] = bundle.prompt
        target[FORMAT_VERSION_PROPERTY] = int(bundle.meta.get("version", 0))
        target[GENERATOR_PROPERTY] = str(bundle.meta.get("generator", ""))
        target[BUNDLE_PROPERTY] = str(bundle.folder)
    return arm_obj, obj, how
