"""Generating from the UI (``blender_addon.generation`` and its operators): the panel's Start
imports the result, and its Cancel shows saving until the checkpoint."""

import subprocess
import sys
import time

import pytest

from tests.blender_addon.helpers import ENV, stand_in

GENERATE_FROM_UI = """
import sys
import bpy
import addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("blender_addon", default_set=True)
prefs = bpy.context.preferences.addons["blender_addon"].preferences
prefs.python = sys.executable
s = bpy.context.scene.diffhead
s.prompt, s.preset, s.device = "a zombie", "smoke", "cpu"
s.model, s.sam, s.output = sys.argv[1], sys.argv[2], sys.argv[3]
assert bpy.ops.diffhead.check_python() == {"FINISHED"}
assert bpy.ops.diffhead.generate() == {"FINISHED"}
print("objects", sorted(o.type for o in bpy.data.objects if not o.name.startswith("WGT-")))
"""


def test_generate_from_the_panel_imports_the_result(tmp_path, offline_models):
    pytest.importorskip("bpy")
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            GENERATE_FROM_UI,
            str(offline_models["sd"]),
            str(offline_models["sam"]),
            str(tmp_path / "out"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "objects ['ARMATURE', 'MESH']" in result.stdout
    from blender_addon.diffhead_formats.constants import avatar_folder_name

    assert (tmp_path / "out" / avatar_folder_name("a zombie", 0) / "avatar.json").is_file()


GENERATE_TOY_FROM_UI = """
import sys
import bpy
import addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("blender_addon", default_set=True)
prefs = bpy.context.preferences.addons["blender_addon"].preferences
prefs.python = sys.executable
s = bpy.context.scene.diffhead
s.prompt, s.preset, s.device, s.iterations, s.output = "a blue person wearing a hat", "toy", "cpu", 12, sys.argv[1]
assert bpy.ops.diffhead.check_python() == {"FINISHED"}
assert bpy.ops.diffhead.generate() == {"FINISHED"}
mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.parent is not None)
image = next(n.image for n in mesh.active_material.node_tree.nodes if n.type == "TEX_IMAGE")
print("objects", sorted(o.type for o in bpy.data.objects if not o.name.startswith("WGT-")), "texture", tuple(image.size))
"""


def test_generate_from_the_panel_with_the_toy_worlds_models(tmp_path):
    # no model or SAM given: the toy preset's own (the shipped world models, background masks)
    pytest.importorskip("bpy")
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run(
        [sys.executable, "-c", GENERATE_TOY_FROM_UI, str(tmp_path / "out")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "objects ['ARMATURE', 'MESH'] texture (256, 256)" in result.stdout
    from blender_addon.diffhead_formats.bundle import read_bundle
    from blender_addon.diffhead_formats.constants import avatar_folder_name

    bundle = read_bundle(tmp_path / "out" / avatar_folder_name("a blue person wearing a hat", 0))
    assert bundle.meta["config"]["preset"] == "toy" and bundle.meta["counts"]["iterations"] == 12
    assert bundle.meta["config"]["segment"]["kind"] == "unet"  # the world's own segmenter


EDIT_FROM_UI = """
import sys
import bpy
import addon_utils
bpy.ops.wm.read_homefile(use_empty=True)
addon_utils.enable("blender_addon", default_set=True)
prefs = bpy.context.preferences.addons["blender_addon"].preferences
prefs.python, prefs.model, prefs.output = sys.executable, sys.argv[1], sys.argv[3]
assert bpy.ops.diffhead.import_avatar(directory=sys.argv[2]) == {"FINISHED"}
s = bpy.context.scene.diffhead
s.edit_prompt, s.edit_keep, s.iterations, s.device = "a zombie wearing a hat", "GEOMETRY", 6, "cpu"
bpy.context.view_layer.objects.active = next(o for o in bpy.data.objects if o.type == "ARMATURE")
assert bpy.ops.diffhead.edit_avatar() == {"FINISHED"}
print("prompts", sorted(o["diffhead_prompt"] for o in bpy.data.objects if o.type == "ARMATURE"))
"""


def test_edit_with_prompt_runs_diffhead_edit_and_imports_the_new_avatar(
    tmp_path, offline_models, smoke_bundle
):
    """The panel's Edit with Prompt on an imported avatar: `diffhead edit` of its bundle as a job,
    the result imported beside it, the source bundle unchanged."""
    pytest.importorskip("bpy")
    import hashlib

    def digest():
        return {
            p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in smoke_bundle.rglob("*")
            if p.is_file()
        }

    before = digest()
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            EDIT_FROM_UI,
            str(offline_models["sd"]),
            str(smoke_bundle),
            str(tmp_path / "out"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "prompts ['a zombie', 'a zombie wearing a hat']" in result.stdout
    from blender_addon.diffhead_formats.constants import avatar_folder_name

    edited = tmp_path / "out" / avatar_folder_name("a zombie wearing a hat", 0)
    import json

    meta = json.loads((edited / "avatar.json").read_text())
    assert meta["counts"]["iterations"] == 6 and meta["config"]["schedule"]["geometry"] is False
    assert digest() == before


def test_the_panels_cancel_shows_saving_until_the_checkpoint_then_cancelled(blender, tmp_path):
    from blender_addon import generation

    job = stand_in(tmp_path, "0.2,2")
    generation.State.job = job
    try:
        assert blender.ops.diffhead.cancel() == {"FINISHED"}
        assert blender.ops.diffhead.cancel() == {"CANCELLED"}  # SIGTERM once
        seen = set()
        while generation.poll_timer() is not None:
            seen.add(generation.State.status.split(" (")[0])
            time.sleep(0.1)
        assert seen == {"saving checkpoint..."}, seen
        assert (
            generation.State.status.startswith("cancelled (the checkpoint is kept")
            and not generation.State.error
        )
        assert job.returncode == 130 and (tmp_path / "checkpoint").is_file()
    finally:
        if job.running:
            job._kill()
        generation.State.job = None


DONE_STAND_IN = r"""
import json, sys
print(json.dumps({"event": "done", "bundle": sys.argv[1]}), flush=True)
"""


def _done_job_factory(tmp_path, bundle):
    """``OptimiserJob`` as generation.start makes it, running a stand-in that reports ``bundle`` done."""
    from blender_addon.jobs import OptimiserJob

    script = tmp_path / "done.py"
    script.write_text(DONE_STAND_IN)
    return lambda request: OptimiserJob(request, command=[sys.executable, str(script), str(bundle)])


def test_opening_another_file_mid_job_keeps_following_it_and_start_works_again(
    blender, tmp_path, smoke_bundle, monkeypatch
):
    """The timer is persistent: after ``read_homefile`` mid-job it still follows the job; Cancel
    ends it and clears it, and Start then runs a new job and imports its result."""
    from blender_addon import generation
    from blender_addon.jobs import GenerateRequest

    bpy = blender
    job = stand_in(tmp_path, "0.1")
    generation.State.job = job
    try:
        generation.watch()
        bpy.ops.wm.read_homefile(use_empty=True)  # another file opened mid-job
        assert bpy.app.timers.is_registered(generation.poll_timer) and generation.State.job is job
        assert generation.poll_timer() == generation.POLL_INTERVAL_S
        assert bpy.ops.diffhead.cancel() == {"FINISHED"}
        while generation.poll_timer() is not None:
            time.sleep(0.05)
        assert generation.State.job is None and job.returncode == 130
    finally:
        if job.running:
            job._kill()
    monkeypatch.setattr(generation, "OptimiserJob", _done_job_factory(tmp_path, smoke_bundle))
    monkeypatch.setattr(
        generation,
        "prepare",
        lambda context, rig=None: GenerateRequest(prompt="a zombie", out=str(smoke_bundle)),
    )
    assert bpy.ops.diffhead.generate() == {"FINISHED"}  # Start again
    assert generation.State.job is None and generation.State.status.startswith("done")
    assert sorted(o.type for o in bpy.data.objects if not o.name.startswith("WGT-")) == [
        "ARMATURE",
        "MESH",
    ]


def test_a_job_whose_timer_is_gone_does_not_block_start(
    blender, tmp_path, smoke_bundle, monkeypatch
):
    """A job that ended with nobody following it (its timer lost) is finished by Start itself."""
    from blender_addon import generation
    from blender_addon.jobs import GenerateRequest

    bpy = blender
    factory = _done_job_factory(tmp_path, smoke_bundle)
    generation.State.job = job = factory(GenerateRequest(prompt="a zombie", out=str(smoke_bundle)))
    job.start()
    job.process.wait()
    monkeypatch.setattr(generation, "OptimiserJob", factory)
    monkeypatch.setattr(
        generation,
        "prepare",
        lambda context, rig=None: GenerateRequest(prompt="a zombie", out=str(smoke_bundle)),
    )
    assert bpy.ops.diffhead.generate() == {"FINISHED"}
    assert (
        generation.State.job is None
        and len([o for o in bpy.data.objects if o.type == "MESH" and o.parent is not None]) == 2
    )


def test_disabling_the_addon_mid_job_ends_and_clears_it_without_waiting(blender, tmp_path, capsys):
    """Issue 27 #9: disabling the add-on (or quitting) with a job running returns at once (it
    waited for the checkpoint: 4 s with this 2 s-an-iteration stand-in, up to a minute with the
    real optimiser, with no feedback) and says so; the child checkpoints and exits by itself."""
    import blender_addon
    from blender_addon import generation

    bpy = blender
    job = stand_in(tmp_path, "0.05,2")
    generation.State.job = job
    generation.watch()
    try:
        began = time.monotonic()
        blender_addon.unregister()
        seconds = time.monotonic() - began
        assert generation.State.job is None and not bpy.app.timers.is_registered(
            generation.poll_timer
        )
        assert seconds < 1.0 and job.running, seconds
        assert f"process {job.pid}) was asked to stop" in capsys.readouterr().out
        assert job.wait(timeout=30) == 130 and (tmp_path / "checkpoint").is_file()
    finally:
        if job.running:
            job._kill()
        blender_addon.register()  # for the fixture's unregister


QUIT_MID_JOB = """
import sys
import bpy
import blender_addon
from blender_addon import generation
from blender_addon.jobs import GenerateRequest, OptimiserJob
bpy.ops.wm.read_homefile(use_empty=True)
blender_addon.register()
job = OptimiserJob(GenerateRequest(prompt="a zombie", out=sys.argv[1]), command=sys.argv[2:])
generation.State.job = job
job.start()
while not job.latest:
    job.poll()
print("child", job.pid, flush=True)
# the interpreter ends here with the add-on registered and the job running
"""


def _alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (an exited child that nobody has reaped yet, a zombie
    under a container's init, has ended)."""
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_quitting_mid_job_ends_the_child_and_exits(tmp_path):
    """Python ends with the add-on registered and the job running: the add-on unregisters at
    exit (bpy 4.5 would hang), which asks the child to stop without waiting (issue 27 #9); the
    child checkpoints and exits by itself."""
    pytest.importorskip("bpy")

    from tests.blender_addon.helpers import STAND_IN

    script = tmp_path / "stand_in.py"
    script.write_text(STAND_IN)
    command = [sys.executable, str(script), "0.1", "0", str(tmp_path / "checkpoint")]
    start = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-c", QUIT_MID_JOB, str(tmp_path / "out"), *command],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    pid = int(result.stdout.split("child ")[1].split()[0])
    deadline = (
        time.monotonic() + 30
    )  # the child ends by itself, checkpointed, after Python has gone
    while time.monotonic() < deadline and (tmp_path / "checkpoint").exists() is False:
        time.sleep(0.05)
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.05)
    assert not _alive(pid)
    assert (tmp_path / "checkpoint").is_file()
    print(f"quit mid-job: exited and ended the child in {time.monotonic() - start:.1f} s")


def test_the_default_output_folder_of_an_unsaved_file_is_in_the_home_folder_not_the_working_directory(
    blender, tmp_path, monkeypatch
):
    """``//diffhead_avatars/`` is relative to the .blend; an unsaved file has none, and Blender would
    resolve it against the directory Blender was started from."""
    import os

    from blender_addon import generation
    from blender_addon.properties import DEFAULT_OUTPUT

    bpy = blender
    home, elsewhere = tmp_path / "home", tmp_path / "started_here"
    home.mkdir(), elsewhere.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(elsewhere)
    assert not bpy.data.filepath
    assert generation.output_folder(DEFAULT_OUTPUT) == os.path.join(
        str(home), "diffhead", "diffhead_avatars/"
    )
    assert generation.output_folder(str(tmp_path / "mine")) == str(tmp_path / "mine")
    (tmp_path / "shots").mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shots" / "shot.blend"))
    assert os.path.normpath(generation.output_folder(DEFAULT_OUTPUT)) == str(
        tmp_path / "shots" / "diffhead_avatars"
    )


def test_a_finished_job_imports_as_its_own_undo_step_and_leaves_the_user_where_they_were(
    blender, tmp_path, smoke_bundle
):
    """Issue 27 #4: the avatar a job made arrives (from the timer) as one undo step of its own:
    Ctrl+Z after the user's next action takes that action only, a second Ctrl+Z the avatar; and
    the user, in Edit Mode on their own mesh with it selected, stays there."""
    from blender_addon import generation
    from blender_addon.jobs import GenerateRequest

    bpy = blender
    from tests.blender_addon.helpers import user_object

    user_object(bpy)
    bpy.ops.ed.undo_push(message="the user's scene")
    bpy.ops.object.mode_set(mode="EDIT")
    job = _done_job_factory(tmp_path, smoke_bundle)(
        GenerateRequest(prompt="a zombie", out=str(smoke_bundle))
    )
    job.start()
    job.process.wait()
    generation.State.job = job
    while generation.poll_timer() is not None:  # the timer finishes the job: the import
        time.sleep(0.05)
    assert generation.State.status.startswith("done")
    assert (
        bpy.context.mode == "EDIT_MESH"
        and bpy.context.view_layer.objects.active.name == "user_object"
    )
    assert [o.name for o in bpy.context.selected_objects] == ["user_object"]

    def avatars():
        return len([o for o in bpy.data.objects if o.type == "ARMATURE"])

    assert avatars() == 1
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.ops.object.empty_add()  # the user's next action
    bpy.ops.ed.undo_push(message="Add Empty")
    assert len([o for o in bpy.data.objects if o.type == "EMPTY"]) == 1
    states = []
    while bpy.ops.ed.undo.poll():
        bpy.ops.ed.undo()
        states.append(
            (
                len([o for o in bpy.data.objects if o.type == "EMPTY"]),
                avatars(),
                "user_object" in bpy.data.objects,
            )
        )
    # (empties, avatars, the user's object) after each Ctrl+Z: the user's action, then the avatar
    assert states == [(0, 1, True), (0, 0, True)], states
