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
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO)] + [p for p in [os.environ.get("PYTHONPATH")] if p])}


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
    job = OptimiserJob(GenerateRequest(prompt="a zombie", out=str(tmp_path / "out")), command=command, **kwargs)
    job.start()
    deadline = time.monotonic() + 30
    while not job.latest and time.monotonic() < deadline:
        job.poll()
        time.sleep(0.02)
    assert job.latest, job.error
    return job
