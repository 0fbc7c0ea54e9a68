"""What several add-on test modules share: the repository, a subprocess environment that
imports it, importing a bundle, and a stand-in optimiser child for the job tests."""

import os
import sys
import time
from pathlib import Path

from blender_addon.jobs import GenerateRequest, OptimiserJob

REPO = Path(__file__).resolve().parents[2]
# the repository first, then what the caller had (a checkout run without an editable install
# puts blender_addon/ there for the shared layer, diffhead_formats)
ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join([str(REPO)] + [p for p in [os.environ.get("PYTHONPATH")] if p]),
}


def import_avatar(bpy, folder):
    result = bpy.ops.diffhead.import_avatar(directory=str(folder))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    mesh = next(o for o in arm.children if o.type == "MESH")  # not the controls' widget meshes
    return result, arm, mesh


# -- Cancel never loses a run: a stand-in optimiser as the child (the job code is the real one) ----------
STAND_IN = r"""
import json, os, signal, sys, time
# argv: seconds of each iteration (comma-separated, the last repeats), seconds to ignore SIGTERM, checkpoint path
durations, ignore, checkpoint = [float(x) for x in sys.argv[1].split(",")], float(sys.argv[2]), sys.argv[3]
asked = []
signal.signal(signal.SIGTERM, lambda signum, frame: asked.append(time.monotonic()))
i = 0
while True:
    seconds = durations[min(i, len(durations) - 1)]
    start = time.monotonic()
    while time.monotonic() - start < seconds:
        time.sleep(0.01)
    i += 1
    try:
        print(json.dumps({"event": "progress", "iteration": i, "total": 1000, "phase": "geometry",
                          "it_per_s": 1.0 / seconds, "eta_s": 1.0}), flush=True)
    except BrokenPipeError:  # the reader went away (Blender quit): as the optimiser, a request to stop
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        asked.append(time.monotonic())
    if asked and time.monotonic() - asked[0] >= ignore:  # at the iteration boundary, as Trainer.run
        with open(checkpoint, "w") as fh:
            fh.write(str(i))
        sys.exit(130)
"""


def stand_in(tmp_path, durations, ignore=0.0, **kwargs):
    script = tmp_path / "stand_in.py"
    script.write_text(STAND_IN)
    command = [sys.executable, str(script), durations, str(ignore), str(tmp_path / "checkpoint")]
    job = OptimiserJob(
        GenerateRequest(prompt="a zombie", out=str(tmp_path / "out")), command=command, **kwargs
    )
    job.start()
    deadline = time.monotonic() + 30
    while not job.latest and time.monotonic() < deadline:
        job.poll()
        time.sleep(0.02)
    assert job.latest, job.error
    return job


# -- the evaluated rig, as Blender plays it -----------------------------------------------------
def mesh_now(bpy, mesh):
    """``(V, 3)`` the avatar's mesh as Blender evaluates it now (its object space: FLAME's frame)."""
    import numpy as np

    depsgraph = bpy.context.evaluated_depsgraph_get()
    depsgraph.update()
    evaluated = mesh.evaluated_get(depsgraph).to_mesh()
    co = np.zeros(len(evaluated.vertices) * 3, np.float32)
    evaluated.vertices.foreach_get("co", co)
    return co.reshape(-1, 3).astype(np.float64)


def evaluated_pose(bpy, arm):
    """``(5, 3)``: each joint's evaluated local rotation (its mode, its constraints) as FLAME's axis-angle."""
    import numpy as np

    from blender_addon.rig import drivers_math
    from blender_addon.rig.animation import joint_bones

    evaluated = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
    quaternions = [
        tuple(
            evaluated.convert_space(
                pose_bone=evaluated.pose.bones[pb.name],
                matrix=evaluated.pose.bones[pb.name].matrix,
                from_space="POSE",
                to_space="LOCAL",
            ).to_quaternion()
        )
        for pb in joint_bones(arm)
    ]
    return drivers_math.quaternions_to_axis_angles(np.array(quaternions))


def glb_playback_errors(
    glb, avatar, expression, pose, blender_mesh, fps: float
) -> tuple[float, float]:
    """The GLB's animation played by the numpy engine against Blender's mesh at each frame, and
    against smplx.lbs with the skin weights a GLB carries: ``(to Blender, to carried)`` metres."""
    import numpy as np

    from tests.blender_addon.engine_reference import GlbEngine, glb_carried_weights, smplx_vertices
    from tests.blender_addon.test_export import _to_template

    engine = GlbEngine(glb)
    index = _to_template(avatar, engine.positions)
    carried = smplx_vertices(
        {**avatar.rig, "weights": glb_carried_weights(avatar.rig["weights"])}, expression, pose
    )
    played = [
        engine.skin(*reversed(engine.animation_frame(t / fps))) for t in range(len(expression))
    ]
    to_blender = max(np.abs(played[t] - blender_mesh[t][index]).max() for t in range(len(played)))
    to_carried = max(np.abs(played[t] - carried[t][index]).max() for t in range(len(played)))
    return to_blender, to_carried


def user_object(bpy):
    """A mesh object of the user's, active and selected (what an import must leave as it was)."""
    mesh = bpy.data.meshes.new("user_mesh")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    user = bpy.data.objects.new("user_object", mesh)
    bpy.context.collection.objects.link(user)
    bpy.context.view_layer.objects.active = user
    user.select_set(True)
    return user
