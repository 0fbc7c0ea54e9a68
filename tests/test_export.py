"""``diffhead export``: the add-on's exporter through Blender's module in a child Python, run
from any folder, reporting as itself (optimizer/blender_export.py). The files are read back with the
add-on's bpy-free checks; the engines' own validators judge them in tests/blender_addon."""

import os
import subprocess
import sys

import numpy as np
import pytest

from blender_addon.file_checks import fbx_summary, glb_document

pytestmark = pytest.mark.skipif(
    __import__("importlib").util.find_spec("bpy") is None, reason="needs bpy"
)


def _diffhead(*args, cwd):
    """``diffhead ARGS`` as a user runs it: the installed command, from ``cwd`` (not the
    checkout), without the checkout on PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run(
        [sys.executable, "-m", "optimizer", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def talk(tmp_path_factory, smoke_bundle):
    from diffhead_formats.bundle import load_avatar

    E = load_avatar(smoke_bundle).num_expression
    rng = np.random.default_rng(2)
    path = tmp_path_factory.mktemp("seq") / "talk.npz"
    np.savez(
        path,
        expression=rng.normal(size=(5, E)).astype(np.float32),
        pose=(rng.normal(size=(5, 15)) * 0.1).astype(np.float32),
        fps=np.float32(25),
    )
    return path


def test_a_glb_from_another_folder_with_only_our_line_on_stdout(smoke_bundle, talk, tmp_path):
    done = _diffhead("export", smoke_bundle, "--out", "talk.glb", "--sequence", talk, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert (
        done.stdout == f"diffhead export: wrote {tmp_path / 'talk.glb'}\n"
    )  # Blender's lines kept apart
    assert "diffhead batch" not in done.stdout + done.stderr
    gltf = glb_document(tmp_path / "talk.glb")
    assert len(gltf["skins"]) == 1 and [a["name"] for a in gltf["animations"]] == ["talk"]
    assert oct(os.stat(tmp_path / "talk.glb").st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_fbx_by_its_suffix_and_verbose_shows_blenders_own_lines(smoke_bundle, tmp_path):
    done = _diffhead(
        "export", smoke_bundle, "--out", tmp_path / "head.fbx", "--verbose", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert "FBX export starting" in done.stderr and "FBX export" not in done.stdout
    summary = fbx_summary(tmp_path / "head.fbx")
    assert sorted(n for n, c in summary["models"].items() if c == "LimbNode") == sorted(
        ["root", "neck", "jaw", "left_eye", "right_eye"]
    )


def test_a_posed_obj(smoke_bundle, tmp_path):
    pose = ",".join(["0"] * 6 + ["0.3"] + ["0"] * 8)  # the jaw open
    done = _diffhead(
        "export", smoke_bundle, "--out", tmp_path / "open.obj", "--pose", pose, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "open.mtl").is_file() and (tmp_path / "open.obj").read_text().count(
        "\nv "
    ) > 100


@pytest.mark.parametrize(
    "args, message",
    [
        (["--out", "x.obj", "--format", "fbx"], "ends in .obj, but --format is fbx"),
        (["--out", "x.stl"], "give --format (glb/fbx/obj)"),
        (["--out", "kept.glb"], "kept.glb: exists; give --overwrite"),
        (["--out", "x.obj", "--pose", "1,2"], "--pose needs 15 values"),
    ],
)
def test_refusals_name_the_value_and_keep_what_is_there(smoke_bundle, tmp_path, args, message):
    (tmp_path / "kept.glb").write_bytes(b"the user's")
    done = _diffhead("export", smoke_bundle, *args, cwd=tmp_path)
    assert done.returncode == 2 and message in done.stderr and done.stdout == "", done
    assert (tmp_path / "kept.glb").read_bytes() == b"the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kept.glb"]


def test_a_broken_bundle_is_named_before_blender_starts(tmp_path):
    (tmp_path / "b").mkdir()
    done = _diffhead("export", tmp_path / "b", "--out", "x.glb", cwd=tmp_path)
    assert done.returncode == 2 and "no avatar.json" in done.stderr, done
