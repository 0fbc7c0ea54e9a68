"""Posing and animating an imported avatar (``blender_addon.rig.animation`` and its operators)."""

import numpy as np
import pytest

from diffhead_formats.bundle import load_avatar
from tests.blender_addon.helpers import evaluated_pose, glb_playback_errors, import_avatar, mesh_now


def test_sequence_becomes_keyframes_at_the_scene_frame_rate(blender, smoke_bundle, tmp_path):
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    rng = np.random.default_rng(3)
    T = 5
    expression = rng.normal(size=(T, E + 6))  # longer than the avatar's: reported and cut
    pose = rng.normal(size=(T, 15)) * 0.2
    np.savez(tmp_path / "seq.npz", expression=expression, pose=pose, fps=12.5)
    bpy.context.view_layer.objects.active = mesh
    bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = 25, 1.0
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.import_sequence(filepath=str(tmp_path / "seq.npz")) == {"FINISHED"}
    start = bpy.context.scene.frame_start
    bpy.context.scene.frame_set(start + 2 * 2)  # frame of the third sample (25 fps / 12.5 fps = 2)
    assert np.allclose(
        list(arm.pose.bones["expressions"]["diffhead_expression"]), expression[2, :E], atol=1e-5
    )
    from blender_addon.rig import drivers_math

    for j, name in enumerate(("root", "neck", "jaw", "left_eye", "right_eye")):
        assert np.allclose(
            tuple(arm.pose.bones[name].rotation_quaternion),
            drivers_math.axis_angle_to_quaternion(pose[2, 3 * j : 3 * j + 3]),
            atol=1e-5,
        )
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.reset_pose() == {"FINISHED"}
        assert bpy.ops.diffhead.random_pose(seed=1) == {"FINISHED"}
    assert any(abs(x) > 0 for x in arm.pose.bones["expressions"]["diffhead_expression"])


def _keyed_frames(arm):
    from blender_addon.rig.animation import fcurves_of

    return sorted({p.co[0] for fc in fcurves_of(arm) for p in fc.keyframe_points})


def _import_sequence(bpy, mesh, path):
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        return bpy.ops.diffhead.import_sequence(filepath=str(path))


def test_a_30_fps_sequence_in_a_24_fps_scene_is_keyed_on_whole_frames(
    blender, smoke_bundle, tmp_path
):
    """Resampled to the scene's rate: whole frames only, the expression interpolated linearly
    and the joints by slerp (scipy's Slerp as the reference)."""
    from scipy.spatial.transform import Rotation, Slerp

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    rng = np.random.default_rng(5)
    T = 31  # 1 s at 30 fps: 25 frames at 24 fps
    expression = rng.normal(size=(T, E))
    pose = rng.normal(size=(T, 15)) * 0.5
    np.savez(tmp_path / "seq.npz", expression=expression, pose=pose, fps=30.0)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    scene.frame_start, scene.frame_end = 1, 10
    assert _import_sequence(bpy, mesh, tmp_path / "seq.npz") == {"FINISHED"}
    frames = _keyed_frames(arm)
    assert frames == [float(f) for f in range(1, 26)] and scene.frame_end == 25
    times = np.arange(25) / 24.0
    samples = np.arange(T) / 30.0
    want_expression = np.stack([np.interp(times, samples, expression[:, k]) for k in range(E)], 1)
    want_rotations = [
        Slerp(samples, Rotation.from_rotvec(pose[:, 3 * j : 3 * j + 3]))(times) for j in range(5)
    ]
    worst_e = worst_r = 0.0
    for k in range(25):
        scene.frame_set(1 + k)
        worst_e = max(
            worst_e,
            np.abs(
                np.array(arm.pose.bones["expressions"]["diffhead_expression"]) - want_expression[k]
            ).max(),
        )
        for j, name in enumerate(("root", "neck", "jaw", "left_eye", "right_eye")):
            w, x, y, z = arm.pose.bones[name].rotation_quaternion
            got = Rotation.from_quat([x, y, z, w]).as_matrix()
            worst_r = max(worst_r, np.abs(got - want_rotations[j][k].as_matrix()).max())
    assert worst_e < 1e-5 and worst_r < 1e-5, (worst_e, worst_r)


def test_a_long_sequence_keys_quickly_with_progress_and_the_bound_is_kept(
    blender, smoke_bundle, tmp_path, capfd
):
    """20,000 frames took 248 s one keyframe_insert at a time; now arrays, with progress lines in
    background mode. A sequence that resamples to more than MAX_FRAMES is refused, the rig untouched."""
    import time

    from diffhead_formats.sequence import MAX_FRAMES

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    rng = np.random.default_rng(6)
    T = 20_000
    np.savez(
        tmp_path / "long.npz",
        expression=rng.normal(size=(T, E)).astype(np.float32),
        pose=(rng.normal(size=(T, 15)) * 0.2).astype(np.float32),
        fps=25.0,
    )
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 25, 1.0
    start = time.perf_counter()
    assert _import_sequence(bpy, mesh, tmp_path / "long.npz") == {"FINISHED"}
    seconds = time.perf_counter() - start
    assert "diffhead: keyed" in capfd.readouterr().out
    print(f"keyed {T} frames in {seconds:.1f} s")
    assert len(_keyed_frames(arm)) == T and scene.frame_end == scene.frame_start + T - 1
    assert seconds < 60
    # 900 samples at 1 fps are 107,881 frames at 120 fps: more than a sequence may have
    np.savez(
        tmp_path / "slow.npz", expression=np.zeros((900, E)), pose=np.zeros((900, 15)), fps=1.0
    )
    scene.render.fps = 120
    assert (899 * 120 + 1) > MAX_FRAMES
    with pytest.raises(RuntimeError, match="more than the"):
        _import_sequence(bpy, mesh, tmp_path / "slow.npz")
    assert len(_keyed_frames(arm)) == T


def _export_sequence(bpy, mesh, path, **kwargs):
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        return bpy.ops.diffhead.export_sequence(filepath=str(path), **kwargs)


def test_export_flame_sequence_gives_back_the_imported_arrays(blender, smoke_bundle, tmp_path):
    """Import -> Export FLAME Sequence -> load_sequence: the same arrays to 1e-6, the scene's fps,
    as many frames as the scene's range; exporting again replaces the file (issue 27 #1), unless
    ``overwrite=False``."""
    from diffhead_formats.sequence import load_sequence

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    rng = np.random.default_rng(5)
    T = 37
    expression = rng.normal(size=(T, E)).astype(np.float32)
    pose = (rng.normal(size=(T, 15)) * 0.4).astype(np.float32)  # the root turns too
    pose[3] = [0.0] * 15  # a frame at rest: the axis-angle's zero limit
    np.savez(tmp_path / "in.npz", expression=expression, pose=pose, fps=30.0)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 30, 1.0
    scene.frame_start, scene.frame_end = 1, 1
    assert _import_sequence(bpy, mesh, tmp_path / "in.npz") == {"FINISHED"}
    assert scene.frame_end == T
    assert _export_sequence(bpy, mesh, tmp_path / "out.npz") == {"FINISHED"}
    back = load_sequence(tmp_path / "out.npz")
    assert back.fps == 30.0 and back.expression.shape == (T, E) and back.pose.shape == (T, 15)
    assert np.abs(back.expression - expression).max() < 1e-6
    assert np.abs(back.pose - pose).max() < 1e-6
    # a part of the range, and the scene path (an NLA strip moves the rig, not the action)
    before = (tmp_path / "out.npz").read_bytes()
    with pytest.raises(RuntimeError, match="exists: not replaced"):
        _export_sequence(
            bpy,
            mesh,
            tmp_path / "out.npz",
            use_scene_range=False,
            frame_start=5,
            frame_end=9,
            overwrite=False,
        )
    assert (tmp_path / "out.npz").read_bytes() == before  # not replaced when asked not to
    action = arm.animation_data.action
    track = arm.animation_data.nla_tracks.new()
    track.strips.new("take", 1, action)
    arm.animation_data.action = None
    assert _export_sequence(
        bpy, mesh, tmp_path / "out.npz", use_scene_range=False, frame_start=5, frame_end=9
    ) == {"FINISHED"}  # the default replaces, as the file browser asked
    part = load_sequence(tmp_path / "out.npz")
    assert len(part) == 5
    assert np.abs(part.expression - expression[4:9]).max() < 1e-5
    assert np.abs(part.pose - pose[4:9]).max() < 1e-5


def test_export_flame_sequence_refuses_what_is_not_a_sequence(blender, smoke_bundle, tmp_path):
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    (tmp_path / "folder.npz").mkdir()
    with pytest.raises(RuntimeError, match="is a folder"):
        _export_sequence(bpy, mesh, tmp_path / "folder.npz")
    with pytest.raises(RuntimeError, match="frame range 9..3 is empty"):
        _export_sequence(
            bpy, mesh, tmp_path / "x.npz", use_scene_range=False, frame_start=9, frame_end=3
        )
    assert not (tmp_path / "x.npz").exists()
    # without any animation: the current pose, one row per frame
    assert _export_sequence(
        bpy, mesh, tmp_path / "still", use_scene_range=False, frame_start=1, frame_end=3
    ) == {"FINISHED"}
    from diffhead_formats.sequence import load_sequence

    still = load_sequence(tmp_path / "still.npz")
    assert len(still) == 3 and not still.pose.any() and not still.expression.any()


@pytest.fixture(scope="module")
def real_topology_bundle(tmp_path_factory, flame_partial_arrays):
    """The real FLAME topology as a bundle (its jaw and eyes move with the expression: every
    joint has a helper bone)."""
    from tests.blender_addon.engine_reference import write_head_arrays_bundle

    return write_head_arrays_bundle(flame_partial_arrays, tmp_path_factory.mktemp("real") / "real")


@pytest.mark.parametrize("topology", ["stand-in", "real FLAME"])
def test_renamed_joints_still_pose_draw_and_export(blender, request, topology, tmp_path):
    """Issue 27 #13: an animator renames the bones (``jaw`` -> ``Jaw``, the eyes to ``eye.L`` /
    ``eye.R``, swaps two names): Reset, a sequence, the panel and the exports find the joints by
    what they are (``names.JOINT_PROPERTY``), the mesh still follows the bundle's articulation,
    and the GLB names FLAME's joints as engines expect."""
    import json
    import struct

    from blender_addon import panels
    from blender_addon.rig import drivers_math
    from tests.blender_addon.test_panels import _draw

    bpy = blender
    bundle = request.getfixturevalue(
        "smoke_bundle" if topology == "stand-in" else "real_topology_bundle"
    )
    _, arm, mesh = import_avatar(bpy, bundle)
    avatar = load_avatar(bundle)
    for old, new in (
        ("jaw", "Jaw"),
        ("left_eye", "eye.L"),
        ("right_eye", "eye.R"),
        ("neck", "tmp"),
    ):
        arm.data.bones[old].name = new
    arm.data.bones["root"].name, arm.data.bones["tmp"].name = "neck", "root"  # the two swapped
    bpy.context.view_layer.update()  # as the UI's redraw does: the add-on's handler retargets the correctives
    rng = np.random.default_rng(11)
    expression, pose = rng.normal(size=avatar.num_expression), rng.normal(size=(5, 3)) * 0.3
    by_joint = {
        pb.bone["diffhead_joint"]: pb for pb in arm.pose.bones if "diffhead_joint" in pb.bone
    }
    assert by_joint["root"].name == "neck" and by_joint["jaw"].name == "Jaw"
    from blender_addon.rig.animation import set_pose

    set_pose(arm, expression, pose)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    depsgraph.update()
    evaluated = mesh.evaluated_get(depsgraph).to_mesh()
    co = np.zeros(len(evaluated.vertices) * 3, np.float32)
    evaluated.vertices.foreach_get("co", co)
    assert np.abs(co.reshape(-1, 3) - avatar.vertices(expression, pose)).max() < 1e-6
    assert np.allclose(
        tuple(by_joint["jaw"].rotation_quaternion), drivers_math.axis_angle_to_quaternion(pose[2])
    )
    with bpy.context.temp_override(object=arm, active_object=arm):
        assert bpy.ops.diffhead.reset_pose() == {"FINISHED"}
    assert all(tuple(pb.rotation_quaternion) == (1.0, 0.0, 0.0, 0.0) for pb in arm.pose.bones)
    calls = _draw(panels.DIFFHEAD_PT_avatar_pose.draw, bpy.context)
    assert [
        kw["text"] for name, args, kw in calls if name == "prop" and args[1] == "diffhead_rotation"
    ] == ["Jaw", "root", "eye.L", "eye.R"]
    np.savez(
        tmp_path / "seq.npz",
        expression=np.zeros((3, avatar.num_expression)),
        pose=np.tile(pose.reshape(1, 15), (3, 1)),
    )
    _import_sequence(bpy, mesh, tmp_path / "seq.npz")
    assert _export_sequence(bpy, mesh, tmp_path / "back.npz") == {"FINISHED"}
    from diffhead_formats.sequence import load_sequence

    assert np.abs(load_sequence(tmp_path / "back.npz").pose[0] - pose.reshape(15)).max() < 1e-5
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.export_avatar(
            filepath=str(tmp_path / "head.glb"), file_format="glb"
        ) == {"FINISHED"}
    data = (tmp_path / "head.glb").read_bytes()
    length = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20 : 20 + length])
    joints = [gltf["nodes"][i]["name"] for i in gltf["skins"][0]["joints"]]
    assert sorted(joints) == sorted(("root", "neck", "jaw", "left_eye", "right_eye"))
    assert {b.name for b in arm.data.bones if "diffhead_joint" in b} == {
        "neck",
        "root",
        "Jaw",
        "eye.L",
        "eye.R",
    }


@pytest.mark.parametrize("topology", ["stand-in", "real FLAME"])
def test_any_rotation_mode_gives_the_flame_shape(blender, request, topology):
    """Issue 27 #3: animators switch the jaw to XYZ Euler (and the neck to axis-angle, an eye to
    ZYX): the mesh is FLAME's for that rotation to 1e-6 m (it was 6.3 mm off at 0.4 rad: the
    correctives and the joint shifts read the quaternion channels), and the panel's FLAME field
    shows and sets the bone's own rotation."""
    from mathutils import Euler

    bpy = blender
    bundle = request.getfixturevalue(
        "smoke_bundle" if topology == "stand-in" else "real_topology_bundle"
    )
    _, arm, mesh = import_avatar(bpy, bundle)
    avatar = load_avatar(bundle)
    rng = np.random.default_rng(21)
    expression = rng.normal(size=avatar.num_expression)
    arm.pose.bones["expressions"]["diffhead_expression"] = [float(x) for x in expression]
    jaw, neck, eye = arm.pose.bones["jaw"], arm.pose.bones["neck"], arm.pose.bones["left_eye"]
    jaw.rotation_mode, neck.rotation_mode, eye.rotation_mode = "XYZ", "AXIS_ANGLE", "ZYX"
    jaw.rotation_euler = (0.4, 0.05, -0.1)
    neck.rotation_axis_angle = (0.3, 0.6, 0.8, 0.0)
    eye.rotation_euler = Euler((0.1, -0.2, 0.05), "ZYX")
    arm.update_tag()
    pose = evaluated_pose(bpy, arm)
    assert (
        abs(
            np.linalg.norm(pose[2])
            - np.linalg.norm(Euler((0.4, 0.05, -0.1), "XYZ").to_quaternion().to_axis_angle()[1])
        )
        < 1e-6
    )
    error = np.abs(mesh_now(bpy, mesh) - avatar.vertices(expression, pose)).max()
    print(f"Euler / axis-angle joints ({topology}): rig vs bundle max {error:.2g} m")
    assert error < 1e-6
    assert np.abs(np.array(jaw.diffhead_rotation) - pose[2]).max() < 1e-6  # the panel's readout
    jaw.diffhead_rotation = (0.2, 0.0, 0.1)  # and its setter, in the bone's own mode
    assert (
        jaw.rotation_mode == "XYZ"
        and np.abs(evaluated_pose(bpy, arm)[2] - (0.2, 0.0, 0.1)).max() < 1e-6
    )


@pytest.mark.parametrize("topology", ["stand-in", "real FLAME"])
def test_a_gaze_constraint_moves_the_correctives_and_the_exported_sequence(
    blender, request, topology, tmp_path
):
    """Issue 27 #7: a Damped Track on each eye at a target (the standard gaze rig): the mesh is
    FLAME's for the eyes' constrained rotations to 1e-6 m (the correctives were 0.23 mm off), and
    Export FLAME Sequence writes those rotations (it wrote 0 degrees while the eyes looked 18
    degrees aside)."""
    from diffhead_formats.sequence import load_sequence

    bpy = blender
    bundle = request.getfixturevalue(
        "smoke_bundle" if topology == "stand-in" else "real_topology_bundle"
    )
    _, arm, mesh = import_avatar(bpy, bundle)
    avatar = load_avatar(bundle)
    target = bpy.data.objects.new("gaze", None)
    bpy.context.scene.collection.objects.link(target)
    target.location = (
        0.25,
        -0.6,
        0.05,
    )  # Blender's Z-up: in front of the face (FLAME's +Z is Blender's -Y), to one side
    for name in ("left_eye", "right_eye"):
        constraint = arm.pose.bones[name].constraints.new("DAMPED_TRACK")
        constraint.target, constraint.track_axis = target, "TRACK_Z"  # FLAME's eyes look along +Z
    arm.pose.bones["expressions"]["diffhead_expression"] = [0.5] * avatar.num_expression
    arm.update_tag()
    pose = evaluated_pose(bpy, arm)
    angle = np.degrees(np.linalg.norm(pose[3]))
    assert 5 < angle < 60 and not pose[:3].any()
    error = np.abs(
        mesh_now(bpy, mesh) - avatar.vertices(np.full(avatar.num_expression, 0.5), pose)
    ).max()
    print(
        f"gaze constraint ({topology}): eyes {angle:.1f} degrees, rig vs bundle max {error:.2g} m"
    )
    assert error < 1e-6
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 2
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.export_sequence(filepath=str(tmp_path / "gaze.npz")) == {"FINISHED"}
    written = load_sequence(tmp_path / "gaze.npz")
    assert np.abs(written.pose[0].reshape(5, 3) - pose).max() < 1e-5


def test_two_sequences_become_two_actions_on_the_nla(blender, smoke_bundle, tmp_path):
    """Issue 27, Actions and NLA: each imported clip is an Action named after its file, keyed
    from the current frame; as NLA strips two clips sit one after the other, the user's own
    action stays active and keeps its keys; without the NLA option a clip becomes the active
    action and the one it replaced is stashed, not lost. The scene then plays both clips."""
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 25, 1.0
    rng = np.random.default_rng(8)
    clips = {}
    for name, T in (("hello", 6), ("smile_take", 4)):
        clips[name] = (rng.normal(size=(T, E)), rng.normal(size=(T, 15)) * 0.2)
        np.savez(tmp_path / f"{name}.npz", expression=clips[name][0], pose=clips[name][1], fps=25.0)
    arm.pose.bones["neck"].keyframe_insert("rotation_quaternion", frame=1)  # the animator's own key
    own = arm.animation_data.action
    for name, frame in (("hello", 1), ("smile_take", 7)):
        scene.frame_set(frame)
        with bpy.context.temp_override(object=mesh, active_object=mesh):
            assert bpy.ops.diffhead.import_sequence(
                filepath=str(tmp_path / f"{name}.npz"), use_nla=True
            ) == {"FINISHED"}
    data = arm.animation_data
    assert data.action == own
    strips = {t.name: t.strips[0] for t in data.nla_tracks}
    assert set(strips) == {"hello", "smile_take"}
    assert (
        strips["hello"].action.name == "hello" and strips["smile_take"].action.name == "smile_take"
    )
    assert (strips["hello"].frame_start, strips["smile_take"].frame_start) == (1, 7)
    data.action = None  # the NLA alone plays the clips
    for name, first in (("hello", 1), ("smile_take", 7)):
        expression, pose = clips[name]
        for t in range(len(expression)):
            scene.frame_set(first + t)
            assert (
                np.abs(
                    np.array(arm.pose.bones["expressions"]["diffhead_expression"]) - expression[t]
                ).max()
                < 1e-5
            ), (name, t)
    # without the option: the clip is the active action, the animator's action stashed, not lost
    data.action = own
    scene.frame_set(20)
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.import_sequence(filepath=str(tmp_path / "hello.npz")) == {
            "FINISHED"
        }
    assert data.action.name.startswith("hello") and data.action != strips["hello"].action
    stash = data.nla_tracks["[Action Stash]"]
    assert stash.mute and stash.strips[0].action == own
    scene.frame_set(20)
    assert (
        np.abs(
            np.array(arm.pose.bones["expressions"]["diffhead_expression"]) - clips["hello"][0][0]
        ).max()
        < 1e-5
    )


@pytest.mark.parametrize("topology", ["stand-in", "real FLAME"])
def test_the_eyes_follow_their_target_through_the_flame_joints(blender, request, topology):
    """Issue 27's face rig: Add Eye Target puts an empty in front of the face and the eyes aim at
    it wherever it goes (their gaze axis, FLAME's +Z, through the target within 1e-4 rad), the
    mesh FLAME's for that pose to 1e-6 m; a second call adds nothing."""
    from mathutils import Vector

    bpy = blender
    bundle = request.getfixturevalue(
        "smoke_bundle" if topology == "stand-in" else "real_topology_bundle"
    )
    _, arm, mesh = import_avatar(bpy, bundle)
    avatar = load_avatar(bundle)
    with bpy.context.temp_override(object=arm, active_object=arm):
        assert bpy.ops.diffhead.add_eye_target() == {"FINISHED"}
        assert bpy.ops.diffhead.add_eye_target() == {"FINISHED"}
    (target,) = [o for o in bpy.data.objects if o.name.endswith("_eye_target")]
    assert len(arm.pose.bones["left_eye"].constraints) == 1 and target.parent == arm
    for location in ((0.1, 0.05, 0.5), (-0.2, -0.1, 0.3)):  # FLAME's frame: the rig's object space
        target.location = location
        bpy.context.view_layer.update()
        evaluated = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
        for eye in ("left_eye", "right_eye"):
            pb = evaluated.pose.bones[eye]
            head, gaze = pb.matrix.translation, pb.matrix.to_3x3() @ Vector((0.0, 0.0, 1.0))
            angle = gaze.angle(Vector(location) - head)
            assert angle < 1e-4, (eye, angle)
        pose = evaluated_pose(bpy, arm)
        assert (
            np.abs(
                mesh_now(bpy, mesh) - avatar.vertices(np.zeros(avatar.num_expression), pose)
            ).max()
            < 1e-6
        )


def test_the_pose_correctives_switch(blender, smoke_bundle):
    """The official FLAME add-on's switch: off mutes the 36 correctives' drivers and sets them to
    0 (faster playback), on brings them back and the mesh is FLAME's again to 1e-6 m."""
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    avatar = load_avatar(smoke_bundle)
    from blender_addon.rig.animation import set_pose

    pose = np.random.default_rng(2).normal(size=(5, 3)) * 0.3
    set_pose(arm, np.zeros(avatar.num_expression), pose)
    keys = mesh.data.shape_keys.key_blocks
    with bpy.context.temp_override(object=arm, active_object=arm):
        assert bpy.ops.diffhead.pose_correctives(enable=False) == {"FINISHED"}
    mesh_now(bpy, mesh)
    drivers = [fc for fc in mesh.data.shape_keys.animation_data.drivers if "Pose" in fc.data_path]
    assert (
        len(drivers) == 36
        and all(fc.mute for fc in drivers)
        and not any(k.value for k in keys if k.name.startswith("Pose"))
    )
    with bpy.context.temp_override(object=arm, active_object=arm):
        assert bpy.ops.diffhead.pose_correctives(enable=True) == {"FINISHED"}
    assert not any(fc.mute for fc in drivers)
    assert (
        np.abs(mesh_now(bpy, mesh) - avatar.vertices(np.zeros(avatar.num_expression), pose)).max()
        < 1e-6
    )


def _pose_mode_context(bpy, arm):
    """A 3D view context in Pose Mode on ``arm`` (the keying-set and pose operators poll for one)."""
    window = bpy.context.window_manager.windows[0]
    area = window.screen.areas[0]
    area.type = "VIEW_3D"
    region = next(r for r in area.regions if r.type == "WINDOW")
    return bpy.context.temp_override(
        window=window, area=area, region=region, active_object=arm, object=arm
    )


def test_the_expression_is_held_by_the_pose_library_keying_sets_and_copy_paste_pose(
    blender, smoke_bundle
):
    """Issue 27's face rig: the expression is a property of the 'expressions' control bone, so
    Blender's own tools hold it: the Whole Character keying set keys it (and no helper or
    deform bone: their MCH- / DEF- prefixes), a Pose Library asset made of the face stores it
    and applying the asset gives the face back (the mesh FLAME's to 1e-6 m), and Copy / Paste
    Pose carries it."""
    import dataclasses

    import addon_utils

    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    avatar = load_avatar(smoke_bundle)
    controls = arm.pose.bones["expressions"]
    smile = np.random.default_rng(9).normal(size=avatar.num_expression)
    controls["diffhead_expression"] = [float(x) for x in smile]
    arm.pose.bones["jaw"].diffhead_rotation = (0.2, 0.0, 0.0)
    with _pose_mode_context(bpy, arm):
        bpy.ops.object.mode_set(mode="POSE")
        bpy.ops.pose.select_all(action="SELECT")
        assert bpy.ops.anim.keyframe_insert_by_name(type="WholeCharacter") == {"FINISHED"}
        keyed = {fc.data_path for fc in fcurves_of_rig(arm)}
        assert 'pose.bones["expressions"]["diffhead_expression"]' in keyed
        assert not [p for p in keyed if "MCH-" in p or "DEF-" in p]
        assert bpy.ops.pose.copy() == {"FINISHED"}
        controls["diffhead_expression"] = [0.0] * avatar.num_expression
        assert bpy.ops.pose.paste() == {"FINISHED"}
        assert np.abs(np.array(controls["diffhead_expression"]) - smile).max() < 1e-6
        bpy.ops.object.mode_set(mode="OBJECT")
    addon_utils.enable("pose_library")
    from pose_library import pose_creation

    fields = {f.name for f in dataclasses.fields(pose_creation.PoseCreationParams)}
    data = arm.animation_data
    params = {
        "armature_ob": arm,
        "src_action": data.action,
        "src_frame_nr": bpy.context.scene.frame_current,
        "bone_names": frozenset({"expressions", "jaw"}),
        "new_asset_name": "smile",
    }
    if "src_action_slot" in fields:  # 4.4+: slotted actions
        params["src_action_slot"] = data.action_slot
    asset = pose_creation.create_pose_asset(pose_creation.PoseCreationParams(**params))
    assert asset is not None and asset.asset_data is not None
    data.action = None
    from blender_addon.rig.animation import set_pose

    set_pose(arm, np.zeros(avatar.num_expression), np.zeros((5, 3)))
    arm.pose.apply_pose_from_action(asset, evaluation_time=bpy.context.scene.frame_current)
    assert np.abs(np.array(controls["diffhead_expression"]) - smile).max() < 1e-6
    pose = evaluated_pose(bpy, arm)
    assert np.abs(pose[2] - (0.2, 0.0, 0.0)).max() < 1e-6
    assert np.abs(mesh_now(bpy, mesh) - avatar.vertices(smile, pose)).max() < 1e-6


def fcurves_of_rig(arm):
    from blender_addon.rig.animation import fcurves_of

    return list(fcurves_of(arm))


def test_an_animators_session_exports_to_a_glb_that_plays_the_same(
    blender, real_topology_bundle, tmp_path
):
    """Issue 27's done-when, as one script on the real topology: pick the jaw control and key it
    in XYZ Euler, apply a smile from the Pose Library, aim the eyes at a moving target, import
    two sequences as two actions on the NLA, export to GLB. At every frame the mesh is the
    bundle's articulation of the evaluated face to 1e-6 m, and the GLB's animation (played by
    the numpy engine of the engine tests) is Blender's, within the skin weights a GLB carries."""
    import dataclasses

    import addon_utils

    from blender_addon.rig.animation import set_pose
    from tests.blender_addon.test_export import _assert_within

    bpy = blender
    _, arm, mesh = import_avatar(bpy, real_topology_bundle)
    avatar = load_avatar(real_topology_bundle)
    E = avatar.num_expression
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    scene.frame_start, scene.frame_end = 1, 24
    rng = np.random.default_rng(27)
    # pick the jaw control (selectable, with a shape) and key it in Euler mode
    jaw = arm.pose.bones["jaw"]
    assert not jaw.bone.hide_select and jaw.custom_shape is not None
    arm.data.bones.active = jaw.bone
    jaw.rotation_mode = "XYZ"
    for frame, angle in ((1, 0.0), (8, 0.35), (12, 0.1)):
        jaw.rotation_euler = (angle, 0.0, 0.0)
        jaw.keyframe_insert("rotation_euler", frame=frame)
    # a smile from the Pose Library: an asset made of the expressions control, applied and keyed at frame 6
    controls = arm.pose.bones["expressions"]
    smile = rng.normal(size=E)
    scene.frame_set(6)
    controls["diffhead_expression"] = [float(x) for x in smile]
    controls.keyframe_insert('["diffhead_expression"]', frame=6)
    addon_utils.enable("pose_library")
    from pose_library import pose_creation

    fields = {f.name for f in dataclasses.fields(pose_creation.PoseCreationParams)}
    params = {
        "armature_ob": arm,
        "src_action": arm.animation_data.action,
        "src_frame_nr": 6,
        "bone_names": frozenset({"expressions"}),
        "new_asset_name": "smile",
    }
    if "src_action_slot" in fields:
        params["src_action_slot"] = arm.animation_data.action_slot
    asset = pose_creation.create_pose_asset(pose_creation.PoseCreationParams(**params))
    set_pose(arm, np.zeros(E), None)
    _select_bones(arm, {"expressions"})  # as an animator applies a face: the face control selected
    arm.pose.apply_pose_from_action(asset, evaluation_time=6)
    assert np.abs(np.array(controls["diffhead_expression"]) - smile).max() < 1e-6
    controls.keyframe_insert('["diffhead_expression"]', frame=6)
    # the eyes on a moving target
    with bpy.context.temp_override(object=arm, active_object=arm):
        assert bpy.ops.diffhead.add_eye_target() == {"FINISHED"}
    target = next(o for o in bpy.data.objects if o.name.endswith("_eye_target"))
    for frame, x in ((1, -0.15), (24, 0.15)):
        target.location.x = x
        target.keyframe_insert("location", frame=frame)
    # two sequences, two actions on the NLA
    for name, frame, T in (("hello", 13, 6), ("nod", 19, 6)):
        np.savez(
            tmp_path / f"{name}.npz",
            expression=rng.normal(size=(T, E)),
            pose=rng.normal(size=(T, 15)) * 0.15,
            fps=24.0,
        )
        scene.frame_set(frame)
        with bpy.context.temp_override(object=mesh, active_object=mesh):
            assert bpy.ops.diffhead.import_sequence(
                filepath=str(tmp_path / f"{name}.npz"), use_nla=True
            ) == {"FINISHED"}
    assert {t.name for t in arm.animation_data.nla_tracks} == {"hello", "nod"}
    assert jaw.rotation_mode == "XYZ"  # the clips keyed the jaw in the animator's mode, not over it
    # what Blender plays, frame by frame
    expected, blender_mesh = [], []
    for frame in range(1, 25):
        scene.frame_set(frame)
        expected.append((np.array(controls["diffhead_expression"]), evaluated_pose(bpy, arm)))
        blender_mesh.append(mesh_now(bpy, mesh))
    expression = np.stack([e for e, _ in expected])
    pose = np.stack([p for _, p in expected])
    rig_error = max(
        np.abs(blender_mesh[t] - avatar.vertices(expression[t], pose[t])).max() for t in range(24)
    )
    scene.frame_set(1)
    with bpy.context.temp_override(object=mesh, active_object=mesh):
        assert bpy.ops.diffhead.export_avatar(
            filepath=str(tmp_path / "session.glb"), file_format="glb"
        ) == {"FINISHED"}
    to_blender, to_carried = glb_playback_errors(
        tmp_path / "session.glb", avatar, expression, pose, blender_mesh, 24
    )
    print(
        f"animator's session (24 frames): rig vs bundle {rig_error:.2g} m, GLB played vs Blender {to_blender:.2g} m "
        f"({to_carried:.2g} m with the weights a GLB carries); jaw up to {np.abs(pose[:, 2]).max():.2f} rad, eyes up "
        f"to {np.degrees(np.linalg.norm(pose[:, 3], axis=1)).max():.0f} degrees"
    )
    assert rig_error < 1e-6
    _assert_within(to_blender, to_carried, avatar, real_topology_bundle)
    assert np.abs(pose[:, 2]).max() > 0.3 and np.abs(pose[:, 3]).max() > 0.05


def test_a_sequence_keys_each_joint_in_its_own_rotation_mode(blender, smoke_bundle, tmp_path):
    """An animator's jaw in ZXY Euler and neck in axis-angle stay so when a clip is imported:
    the clip keys those channels (Euler angles continuous from frame to frame), and the
    evaluated rotations are the sequence's."""
    bpy = blender
    _, arm, mesh = import_avatar(bpy, smoke_bundle)
    E = load_avatar(smoke_bundle).num_expression
    arm.pose.bones["jaw"].rotation_mode, arm.pose.bones["neck"].rotation_mode = "ZXY", "AXIS_ANGLE"
    T = 8
    pose = np.random.default_rng(12).normal(size=(T, 15)) * 0.6
    np.savez(tmp_path / "take.npz", expression=np.zeros((T, E)), pose=pose, fps=24.0)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = 24, 1.0
    scene.frame_set(1)
    assert _import_sequence(bpy, mesh, tmp_path / "take.npz") == {"FINISHED"}
    assert (arm.pose.bones["jaw"].rotation_mode, arm.pose.bones["neck"].rotation_mode) == (
        "ZXY",
        "AXIS_ANGLE",
    )
    paths = {fc.data_path for fc in fcurves_of_rig(arm)}
    assert (
        'pose.bones["jaw"].rotation_euler' in paths
        and 'pose.bones["neck"].rotation_axis_angle' in paths
    )
    from scipy.spatial.transform import Rotation

    for t in range(T):
        scene.frame_set(1 + t)
        got = Rotation.from_rotvec(evaluated_pose(bpy, arm)).as_matrix()
        want = Rotation.from_rotvec(pose[t].reshape(5, 3)).as_matrix()
        assert np.abs(got - want).max() < 1e-5, t


def _select_bones(arm, names) -> None:
    """Select exactly ``names`` (5.0 selects pose bones, 4.5 the armature's bones)."""
    for pb in arm.pose.bones:
        if hasattr(pb, "select"):
            pb.select = pb.name in names
        else:
            pb.bone.select = pb.name in names
