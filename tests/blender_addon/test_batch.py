"""The command line (``python -m blender_addon.batch``): import, and generate with a stand-in optimiser."""

import json
import subprocess
import sys

import pytest

from tests.blender_addon.helpers import ENV


def test_batch_import_writes_a_blend_and_a_render(tmp_path, smoke_bundle):
    pytest.importorskip("bpy")
    blend, png = tmp_path / "z.blend", tmp_path / "z.png"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "blender_addon.batch",
            "import",
            str(smoke_bundle),
            "--out",
            str(blend),
            "--render",
            str(png),
        ],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert blend.stat().st_size > 100_000 and png.stat().st_size > 1000
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "blender_addon.batch",
            "import",
            str(tmp_path),
            "--out",
            str(tmp_path / "x.blend"),
        ],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode != 0 and "avatar.json" in bad.stderr


# -- batch generate: one avatar per folder, nothing replaced -----------------------------------------
FAKE_OPTIMISER = r"""#!/bin/sh
exec "{python}" "{script}" "$@"
"""
FAKE_OPTIMISER_PY = r"""
import json, shutil, sys
# PYTHON -m optimizer batch ...: the real scheduler, whose avatars run this stand-in again;
# PYTHON -m optimizer generate PROMPT --out DIR ...: a bundle copied from the smoke bundle
args = sys.argv[1:]
with open({log!r}, "a") as fh:
    fh.write(json.dumps(args) + "\n")
if args[:3] == ["-m", "optimizer", "batch"]:
    sys.executable = {wrapper!r}  # the scheduler starts each avatar with this interpreter
    from optimizer.cli import main
    sys.exit(main(args[2:]))
assert args[:3] == ["-m", "optimizer", "generate"], args
prompt, options = args[3], args[4:]
out, seed = options[options.index("--out") + 1], int(options[options.index("--seed") + 1])
shutil.copytree({bundle!r}, out)
meta = json.load(open(out + "/avatar.json"))
meta["prompt"], meta["config"]["run"]["seed"] = prompt, seed
json.dump(meta, open(out + "/avatar.json", "w"))
print(json.dumps({{"event": "done", "bundle": out}}), flush=True)
"""


@pytest.fixture
def fake_optimiser(tmp_path, smoke_bundle):
    """An executable standing in for the optimiser's Python: the batch scheduler, the job and
    the Blender side are the real ones; only each avatar's optimisation is a copy."""
    script, log = tmp_path / "fake_optimiser.py", tmp_path / "calls.jsonl"
    python = tmp_path / "python"
    script.write_text(
        FAKE_OPTIMISER_PY.format(log=str(log), bundle=str(smoke_bundle), wrapper=str(python))
    )
    python.write_text(FAKE_OPTIMISER.format(python=sys.executable, script=script))
    python.chmod(0o755)
    return python, log


def _meta(folder):
    import json

    meta = json.loads((folder / "avatar.json").read_text())
    return meta["prompt"], meta["config"]["run"]["seed"]


def _avatar_calls(log):
    return [
        c
        for c in map(json.loads, log.read_text().splitlines())
        if c[:3] == ["-m", "optimizer", "generate"]
    ]


# (prompts of one batch, then of a second batch into the same folder; expected folders' prompts, summary lines)
BATCHES = [
    (["a zombie", "A Zombie!"], [], {"a zombie", "A Zombie!"}, ["2 generated, 0 kept, 0 failed"]),
    (
        ["a zombie", "a ghost"],
        ["a zombie"],
        {"a zombie", "a ghost"},
        ["2 generated, 0 kept, 0 failed", "0 generated, 1 kept"],
    ),
]


@pytest.mark.parametrize("first, second, prompts, summaries", BATCHES)
def test_batch_generate_runs_the_schedulers_rows_and_imports_each(
    blender, tmp_path, fake_optimiser, capsys, first, second, prompts, summaries
):
    """docs/blender.md's example as written (options after `--` go to `diffhead batch`); "a zombie" and
    "A Zombie!" (one slug) get two bundles and two .blend files; a finished prompt is kept, never
    replaced; the folders and the manifest are the scheduler's."""
    from blender_addon.command_line import main

    python, log = fake_optimiser
    out = tmp_path / "avatars"
    lists = [tmp_path / f"prompts{k}.txt" for k in range(2)]
    for path, batch in zip(lists, (first, second)):
        path.write_text("\n".join(batch) + "\n")
    assert (
        main(
            [
                "generate",
                str(lists[0]),
                "--out",
                str(out),
                "--python",
                str(python),
                "--preset",
                "smoke",
                "--",
                "--iterations",
                "5",
            ]
        )
        == 0
    )
    summaries_of_the_batch = ("manifest.json", "contact.png")  # rewritten for each batch's rows
    stamps = {
        p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name not in summaries_of_the_batch
    }
    if second:
        assert main(["generate", str(lists[1]), "--out", str(out), "--python", str(python)]) == 0
        assert {
            p.name: p.stat().st_mtime_ns
            for p in out.iterdir()
            if p.name not in summaries_of_the_batch
        } == stamps
    printed = capsys.readouterr().out
    bundles = sorted(p for p in out.iterdir() if p.is_dir())
    assert {_meta(b)[0] for b in bundles} == prompts and len(bundles) == len(prompts)
    assert all(b.with_suffix(".blend").stat().st_size > 100_000 for b in bundles)
    assert all(s in printed for s in summaries), printed
    assert "2 of 2 avatars finished" in printed
    manifest = json.loads((out / "manifest.json").read_text())
    assert {r["folder"] for r in manifest["rows"]} <= {b.name for b in bundles}
    assert all(r["status"] == "done" for r in manifest["rows"])
    # the scheduler's <slug>-<seed>, with a hash where two rows share one
    assert {b.name for b in bundles} & {"a_zombie-0", "a_ghost-0"} or all(
        b.name.startswith("a_zombie-0-") for b in bundles
    )
    calls = _avatar_calls(log)
    assert len(calls) == len(prompts) and all("--iterations" in c and "smoke" in c for c in calls)


def test_batch_generate_refuses_what_it_did_not_write(
    blender, tmp_path, fake_optimiser, smoke_bundle, capsys
):
    """A user's folder under a row's name, and a .blend in the way: that row fails, named, and
    the user's files are untouched; the other rows finish."""
    from blender_addon.command_line import main

    python, log = fake_optimiser
    out = tmp_path / "avatars"
    out.mkdir()
    (out / "a_vampire-0").mkdir()
    (out / "a_vampire-0" / "notes.txt").write_text("mine")
    (out / "a_witch-0.blend").write_bytes(b"my scene")
    before = {p.relative_to(out): p.stat().st_mtime_ns for p in out.rglob("*")}
    (tmp_path / "p.txt").write_text("a ghost\na vampire\na witch\n")
    assert (
        main(["generate", str(tmp_path / "p.txt"), "--out", str(out), "--python", str(python)]) == 1
    )
    captured = capsys.readouterr()
    assert "'a vampire' failed" in captured.err and "a_vampire-0" in captured.err
    assert "a_witch-0.blend exists: not replaced" in captured.err
    assert "1 generated, 0 kept, 2 failed of 3" in captured.out
    after = {p.relative_to(out): p.stat().st_mtime_ns for p in out.rglob("*")}
    assert all(after.get(k) == v for k, v in before.items())  # nothing of the user's changed
    assert (out / "a_witch-0.blend").read_bytes() == b"my scene" and (
        out / "a_ghost-0.blend"
    ).is_file()
    assert (
        main(
            ["generate", "a ghost", "--out", str(out), "--python", str(python), "--", "--seed", "3"]
        )
        == 1
    )
    assert "before --" in capsys.readouterr().err


EXIT_CLEANLY = """
import sys
import bpy
from blender_addon.command_line import main
code = main(["import", sys.argv[1], "--out", sys.argv[2]])
print("registered after main:", hasattr(bpy.types, "DIFFHEAD_OT_import_avatar"))
sys.exit(code)
"""


def test_batch_unregisters_what_it_registered_and_exits(tmp_path, smoke_bundle):
    """bpy 4.5 hangs at interpreter exit while the add-on's classes are registered: the command
    line unregisters what it registered, and the process ends promptly (on both versions)."""
    pytest.importorskip("bpy")
    import time

    start = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-c", EXIT_CLEANLY, str(smoke_bundle), str(tmp_path / "z.blend")],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "registered after main: False" in result.stdout
    print(f"batch import exited in {time.monotonic() - start:.1f} s")


@pytest.mark.parametrize(
    "flag, value",
    [("--pose", "nan" + ",0" * 14), ("--expression", "1,inf"), ("--expression", "-inf")],
)
def test_batch_export_refuses_values_that_are_not_finite(
    tmp_path, smoke_bundle, capsys, flag, value
):
    """NaN poses were written into an OBJ: the values are checked when parsed (exit 2, named)."""
    from blender_addon.command_line import export_bundle, main

    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "export",
                str(smoke_bundle),
                "--format",
                "obj",
                "--out",
                str(tmp_path / "x.obj"),
                f"{flag}={value}",
            ]
        )
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "finite" in err and flag in err
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="NaN or an infinity"):  # the same for the Python API
        export_bundle(
            str(smoke_bundle),
            "obj",
            str(tmp_path / "x.obj"),
            **{flag[2:]: [float(x) for x in value.split(",")]},
        )
