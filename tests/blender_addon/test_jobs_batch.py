import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from blender_addon.jobs import GenerateRequest, OptimiserJob, check_python

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}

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
print("objects", sorted(o.type for o in bpy.data.objects))
"""


def test_check_python():
    ok, message = check_python(sys.executable)
    assert ok and "torch" in message
    ok, message = check_python("/no/such/python")
    assert not ok and "no such interpreter" in message


def test_generate_from_the_panel_imports_the_result(tmp_path, offline_models):
    pytest.importorskip("bpy")
    env = {**ENV, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run([sys.executable, "-c", GENERATE_FROM_UI, str(offline_models["sd"]),
                             str(offline_models["sam"]), str(tmp_path / "out")], env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "objects ['ARMATURE', 'MESH']" in result.stdout
    from blender_addon.diffhead_formats.constants import avatar_folder_name

    assert (tmp_path / "out" / avatar_folder_name("a zombie", 0) / "avatar.json").is_file()


def test_cancel_ends_the_process_group_and_keeps_the_checkpoint(tmp_path, offline_models):
    out = tmp_path / "long"
    job = OptimiserJob(GenerateRequest(prompt="a zombie", out=str(out), preset="smoke", iterations=400,
                                       model=str(offline_models["sd"]), device="cpu",
                                       extra=["--segmenter", "background", "--set", "run.checkpoint_every=5"]))
    job.start()
    deadline = time.time() + 300
    while time.time() < deadline and job.latest.get("iteration", 0) < 6:
        job.poll()
        time.sleep(0.2)
    assert job.latest.get("iteration", 0) >= 6, job.error
    job.cancel()
    assert not job.running and job.returncode in (130, -15, 143)
    assert (tmp_path / "long.run" / "checkpoint.pt").is_file() and not out.exists()


def test_batch_import_writes_a_blend_and_a_render(tmp_path, smoke_bundle):
    pytest.importorskip("bpy")
    blend, png = tmp_path / "z.blend", tmp_path / "z.png"
    result = subprocess.run([sys.executable, "-m", "blender_addon.batch", "import", str(smoke_bundle), "--out",
                             str(blend), "--render", str(png)], env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert blend.stat().st_size > 100_000 and png.stat().st_size > 1000
    bad = subprocess.run([sys.executable, "-m", "blender_addon.batch", "import", str(tmp_path), "--out",
                          str(tmp_path / "x.blend")], env=ENV, capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "avatar.json" in bad.stderr


# -- Cancel never loses a run: a stand-in optimiser as the child (the job code is the real one) ----------
STAND_IN = r"""
import json, signal, sys, time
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
    print(json.dumps({"event": "progress", "iteration": i, "total": 1000, "phase": "geometry",
                      "it_per_s": 1.0 / seconds, "eta_s": 1.0}), flush=True)
    if asked and time.monotonic() - asked[0] >= ignore:  # at the iteration boundary, as Trainer.run
        with open(checkpoint, "w") as fh:
            fh.write(str(i))
        sys.exit(130)
"""


def _stand_in(tmp_path, durations, ignore=0.0, **kwargs):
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


def test_cancel_waits_out_a_7_s_iteration_and_the_checkpoint_is_written(tmp_path):
    """The paper preset on a CPU takes ~10 s an iteration: Cancel during a 7 s one must not
    SIGKILL at 5 s (the old grace) but let the optimiser reach the boundary and checkpoint."""
    job = _stand_in(tmp_path, "0.2,7")
    asked = time.monotonic()
    job.request_cancel()
    job.request_cancel()  # a second click sends nothing more
    assert job.cancelling and "saving checkpoint" in job.cancel_message
    assert job.cancel_wait_s == 60.0  # max(60 s, 5 x 0.2 s)
    while job.running:
        job.poll()  # the UI's timer path
        time.sleep(0.05)
    elapsed = time.monotonic() - asked
    job.poll()
    print(f"cancel during a 7 s iteration: exit {job.returncode} after {elapsed:.1f} s, wait allowed {job.cancel_wait_s:.0f} s")
    assert 6.0 < elapsed < 60.0 and job.returncode == 130 and not job.killed
    assert (tmp_path / "checkpoint").read_text() == "2" and job.cancel_message.startswith("cancelled")


def test_a_child_ignoring_sigterm_is_killed_only_after_the_computed_wait(tmp_path):
    """Iterations of 0.5 s and a floor of 1 s: the wait is 5 x 0.5 s = 2.5 s (the slowest seen);
    the child is alive up to then, killed just after, and the message says the run may be lost."""
    job = _stand_in(tmp_path, "0.5", ignore=1e9, min_wait_s=1.0)
    while job.latest.get("iteration", 0) < 2:
        job.poll()
        time.sleep(0.02)
    wait = job.cancel_wait_s
    assert 2.5 <= wait < 3.5, wait
    asked = time.monotonic()
    job.request_cancel()
    while time.monotonic() - asked < wait - 0.3:
        job.poll()
        assert job.running and not job.killed
        time.sleep(0.05)
    while job.running:
        job.poll()
        time.sleep(0.05)
    elapsed = time.monotonic() - asked
    print(f"child ignoring SIGTERM: killed after {elapsed:.2f} s (computed wait {wait:.2f} s)")
    assert wait <= elapsed < wait + 1.5 and job.killed and job.returncode == -9
    assert "may be lost" in job.cancel_message and not (tmp_path / "checkpoint").exists()


# (progress events as (received s, iteration, it_per_s), floor, expected wait s)
CANCEL_WAITS = [
    ([(0.0, 10, 1.0)], 60.0, 60.0),  # fast iterations: the 60 s floor
    ([(0.0, 10, 0.1)], 60.0, 60.0),  # the paper preset on a CPU, ~10 s an iteration: 5 x 10 s = 50 s < 60 s
    ([(0.0, 10, 0.05)], 60.0, 100.0),  # 20 s an iteration: 5 x 20 s
    ([(0.0, 10, 1.0), (300.0, 20, 1.0)], 60.0, 150.0),  # a slow stretch the mean rate hides: 30 s an iteration
    ([(0.0, 10, 1.0), (5.0, 10, 1.0)], 1.0, 5.0),  # a repeated iteration (rolled back) is not a 0-length step
]


@pytest.mark.parametrize("events, floor, expected", CANCEL_WAITS)
def test_cancel_wait_follows_the_slowest_iteration(events, floor, expected):
    job = OptimiserJob(GenerateRequest(prompt="a zombie", out="unused"), min_wait_s=floor)
    for received, iteration, rate in events:
        job._observe({"event": "progress", "iteration": iteration, "it_per_s": rate}, received)
    assert job.cancel_wait_s == pytest.approx(expected)


# -- batch generate: one avatar per folder, nothing replaced -----------------------------------------
FAKE_OPTIMISER = r"""#!/bin/sh
exec "{python}" "{script}" "$@"
"""
FAKE_OPTIMISER_PY = r"""
import json, shutil, sys
# called as PYTHON -m optimizer generate PROMPT --out DIR ... : a bundle copied from the smoke bundle
args = sys.argv[1:]
assert args[:3] == ["-m", "optimizer", "generate"], args
prompt, options = args[3], args[4:]
out, seed = options[options.index("--out") + 1], int(options[options.index("--seed") + 1])
with open({log!r}, "a") as fh:
    fh.write(json.dumps(args) + "\n")
shutil.copytree({bundle!r}, out)
meta = json.load(open(out + "/avatar.json"))
meta["prompt"], meta["config"]["run"]["seed"] = prompt, seed
json.dump(meta, open(out + "/avatar.json", "w"))
print(json.dumps({{"event": "done", "bundle": out}}), flush=True)
"""


@pytest.fixture
def fake_optimiser(tmp_path, smoke_bundle):
    """An executable standing in for the optimiser's Python (the batch and job code are the real ones)."""
    script, log = tmp_path / "fake_optimiser.py", tmp_path / "calls.jsonl"
    script.write_text(FAKE_OPTIMISER_PY.format(log=str(log), bundle=str(smoke_bundle)))
    python = tmp_path / "python"
    python.write_text(FAKE_OPTIMISER.format(python=sys.executable, script=script))
    python.chmod(0o755)
    return python, log


def _meta(folder):
    import json

    meta = json.loads((folder / "avatar.json").read_text())
    return meta["prompt"], meta["config"]["run"]["seed"]


# (prompts of one batch, then of a second batch into the same folder; expected folders' prompts, summary lines)
BATCHES = [
    (["a zombie", "A Zombie!"], [], {"a zombie", "A Zombie!"}, ["2 generated, 0 kept, 0 failed"]),
    (["a zombie", "a zombie"], ["a zombie"], {"a zombie"}, ["1 generated, 1 kept, 0 failed", "0 generated, 1 kept"]),
]


@pytest.mark.parametrize("first, second, prompts, summaries", BATCHES)
def test_batch_generate_gives_each_prompt_its_own_folder(blender, tmp_path, fake_optimiser, capsys, first, second,
                                                        prompts, summaries):
    """The README's example as written (options after `--` passed on); "a zombie" and "A Zombie!"
    (one slug) get two bundles and two .blend files; a repeated prompt keeps, never replaces."""
    from blender_addon.batch import main

    python, log = fake_optimiser
    out = tmp_path / "avatars"
    lists = [tmp_path / f"prompts{k}.txt" for k in range(2)]
    for path, batch in zip(lists, (first, second)):
        path.write_text("\n".join(batch) + "\n")
    assert main(["generate", str(lists[0]), "--out", str(out), "--python", str(python), "--preset", "smoke",
                 "--", "--iterations", "5"]) == 0
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    if second:
        assert main(["generate", str(lists[1]), "--out", str(out), "--python", str(python)]) == 0
        assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps  # nothing rewritten
    printed = capsys.readouterr().out
    bundles = sorted(p for p in out.iterdir() if p.is_dir())
    assert {_meta(b)[0] for b in bundles} == prompts and len(bundles) == len(prompts)
    assert all(b.with_suffix(".blend").stat().st_size > 100_000 for b in bundles)
    assert all(s in printed for s in summaries), printed
    calls = [json.loads(l) for l in log.read_text().splitlines()]
    assert len(calls) == len(prompts) and all(c[-2:] == ["--iterations", "5"] and "smoke" in c for c in calls)


def test_batch_generate_refuses_a_folder_it_did_not_write(blender, tmp_path, fake_optimiser, smoke_bundle, capsys):
    """Another prompt's bundle under this prompt's folder name (a hash collision, or a rename),
    a user's folder, a .blend without its bundle: each refused, named, untouched."""
    import shutil

    from blender_addon.batch import main
    from blender_addon.diffhead_formats.constants import avatar_folder_name

    python, log = fake_optimiser
    out = tmp_path / "avatars"
    out.mkdir()
    shutil.copytree(smoke_bundle, out / avatar_folder_name("a ghost", 0))  # holds 'a zombie'
    (out / avatar_folder_name("a vampire", 0)).mkdir()
    (out / avatar_folder_name("a vampire", 0) / "notes.txt").write_text("mine")
    (out / f"{avatar_folder_name('a witch', 0)}.blend").write_bytes(b"my scene")
    before = {p.relative_to(out): p.stat().st_mtime_ns for p in out.rglob("*")}
    (tmp_path / "p.txt").write_text("a ghost\na vampire\na witch\n")
    assert main(["generate", str(tmp_path / "p.txt"), "--out", str(out), "--python", str(python)]) == 1
    err = capsys.readouterr().err
    assert "holds the avatar of 'a zombie'" in err and "is not a diffhead bundle" in err and "without its bundle" in err
    assert {p.relative_to(out): p.stat().st_mtime_ns for p in out.rglob("*")} == before and not log.exists()
    assert main(["generate", "a ghost", "--out", str(out), "--python", str(python), "--", "--seed", "3"]) == 1
    assert "before --" in capsys.readouterr().err


def test_the_panels_cancel_shows_saving_until_the_checkpoint_then_cancelled(blender, tmp_path):
    from blender_addon import ui_generate

    job = _stand_in(tmp_path, "0.2,2")
    ui_generate.State.job = job
    try:
        assert blender.ops.diffhead.cancel() == {"FINISHED"}
        assert blender.ops.diffhead.cancel() == {"CANCELLED"}  # SIGTERM once
        seen = set()
        while ui_generate._poll_timer() is not None:
            seen.add(ui_generate.State.status.split(" (")[0])
            time.sleep(0.1)
        assert seen == {"saving checkpoint..."}, seen
        assert ui_generate.State.status.startswith("cancelled (the checkpoint is kept") and not ui_generate.State.error
        assert job.returncode == 130 and (tmp_path / "checkpoint").is_file()
    finally:
        if job.running:
            job._kill()
        ui_generate.State.job = None
