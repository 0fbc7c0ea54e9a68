import importlib.util
import os
import subprocess
import sys

import numpy as np

from optimizer.cli import main
from optimizer.head.obj import read_obj


def test_make_offline_assets_and_template(tmp_path, capsys):
    assert main(["make-offline-assets", str(tmp_path / "assets")]) == 0
    head = tmp_path / "assets" / "head.pkl"
    assert head.is_file()
    out = tmp_path / "template.obj"
    assert main(["template", str(head), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "template:" in text and "wrote" in text
    v, f, vt, ft = read_obj(out)
    assert len(f) == len(ft) > 25_000 and np.isfinite(v).all()


def test_bad_input_exits_2_with_the_file_named(tmp_path, capsys):
    bad = tmp_path / "broken.pkl"
    bad.write_bytes(b"\x80\x04not a pickle")
    assert main(["template", str(bad), "--out", str(tmp_path / "t.obj")]) == 2
    err = capsys.readouterr().err
    assert "broken.pkl" in err and err.startswith("diffhead: error:")
    assert not (tmp_path / "t.obj").exists()


def test_python_dash_m_and_demo(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "optimizer", "demo", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr
    from diffhead_formats.bundle import read_bundle
    from optimizer.demo import DEMO_NAME, DEMO_PROMPT
    from optimizer.toy_world.measure import face_colour

    demo = tmp_path / "demo"
    bundle = read_bundle(demo / DEMO_NAME)
    assert bundle.meta["config"]["preset"] == "toy" and bundle.prompt == DEMO_PROMPT
    assert (demo / DEMO_NAME / "texture.png").is_file() and (
        demo / f"{DEMO_NAME}_turntable.mp4"
    ).stat().st_size > 0
    if importlib.util.find_spec("bpy") is not None:
        for suffix in (".blend", ".png", ".glb"):
            assert (demo / f"{DEMO_NAME}{suffix}").stat().st_size > 0, suffix
        from optimizer.view.server import _glb_json, reusable_glb

        # the GLB carries the sample clip, and the viewer shows it without exporting again
        (animation,) = _glb_json(demo / f"{DEMO_NAME}.glb")["animations"]
        assert animation["name"] == "sample_standin" and animation["channels"]
        assert reusable_glb(demo / DEMO_NAME) == demo / f"{DEMO_NAME}.glb"
    # the world's prior is learned: the baked face is nearest the prompt's blue
    assert face_colour(demo / DEMO_NAME)["nearest"] == "blue"
    # its last lines say what to run next: another prompt, the viewer, an export, each as
    # diffhead was started (here python -m optimizer: no `diffhead` on any PATH is assumed)
    assert "next:" in result.stdout and f"-m optimizer view {demo / DEMO_NAME}" in result.stdout
    assert (
        "--preset toy" in result.stdout
        and f"-m optimizer export {demo / DEMO_NAME} --out" in result.stdout
    )


def test_generate_refuses_a_foreign_out_before_loading_anything(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "thesis.txt").write_text("thesis")
    # no model is given: the refusal comes first
    assert (
        main(
            [
                "generate",
                "x",
                "--out",
                str(tmp_path / "d"),
                "--preset",
                "smoke",
                "--model",
                "no/such-model",
            ]
        )
        == 2
    )
    assert (
        "--out" in capsys.readouterr().err
        and (tmp_path / "d" / "thesis.txt").read_text() == "thesis"
    )
    assert sorted(os.listdir(tmp_path)) == ["d"]


def test_the_paper_preset_is_not_run_on_a_cpu_unless_named(tmp_path, capsys):
    """Issue 28 #3: `generate` without a preset on a CPU would start the paper's 20,000
    iterations (days at Stable Diffusion 1.5's size, with only an ETA to say so): it is refused
    at once with the estimate and the way to run it anyway; nothing is written."""
    assert (
        main(
            [
                "generate",
                "a wizard wearing a hat",
                "--out",
                str(tmp_path / "wizard"),
                "--device",
                "cpu",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert (
        "no --preset given" in err
        and "hours" in err
        and "give --preset paper to run it anyway" in err
    )
    assert list(tmp_path.iterdir()) == []
    # Stable Diffusion's weights are not here: only what can run is offered, not the fast preset
    assert "choose --preset toy" in err and "which are not on this machine" in err
    assert "--preset fast (" not in err


def test_the_refusal_offers_the_real_presets_where_the_weights_are(
    tmp_path, capsys, offline_models
):
    args = ["generate", "a wizard", "--out", str(tmp_path / "w"), "--device", "cpu"]
    assert main([*args, "--model", str(offline_models["sd"])]) == 2
    err = capsys.readouterr().err
    assert "--preset fast (about 11 hours here)" in err and "--preset toy" in err


def test_help_needs_no_torch():
    """Issue 28 #10: `diffhead --help` took 8.6 s, most of it importing torch for the parser's
    choices; the parser is torch-free now (the presets' names in optimizer/train/presets.py)."""
    code = "import sys; from optimizer.cli import build_parser; build_parser().format_help(); print('torch' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0 and result.stdout.strip() == "False", (
        result.stdout + result.stderr
    )
    result = subprocess.run(
        [sys.executable, "-m", "optimizer", "generate", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "--preset" in result.stdout


def test_a_run_whose_model_does_not_load_leaves_no_run_folder(tmp_path, capsys):
    """Issue 28 #2: a model that does not load (here a folder that is not there) ends the run
    before its first checkpoint: nothing to resume, so its fresh OUT.run/ goes; the stand-in
    head's note went to stdout, everything else to stderr: the notes go to stderr too."""
    assert (
        main(
            [
                "generate",
                "a wizard wearing a hat",
                "--out",
                str(tmp_path / "wizard"),
                "--preset",
                "smoke",
                "--model",
                str(tmp_path / "no-such-model"),
                "--device",
                "cpu",
            ]
        )
        == 2
    )
    captured = capsys.readouterr()
    assert "no-such-model" in captured.err and "no FLAME model given" not in captured.out
    assert list(tmp_path.iterdir()) == []


def test_help_says_the_defaults():
    """Issue 28 #3 / #10: `--help` shows what an option does when left out (render's 512 px frames
    were only in the code)."""
    from optimizer.cli import build_parser

    commands = build_parser()._subparsers._group_actions[0].choices
    render = commands["render"].format_help()
    assert "(default: 512)" in " ".join(render.split()) and "(default: 360.0)" in " ".join(
        render.split()
    )
    generate = " ".join(commands["generate"].format_help().split())
    assert "(default: None)" not in generate and "(default: False)" not in generate


def test_our_commands_keep_the_libraries_chatter_off_stderr(tmp_path):
    """Issue 28 #1: make-offline-assets printed a torchvision fallback warning per image processor
    and a "Writing model shards" bar per model; a user's own setting still wins."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k
        not in ("TRANSFORMERS_VERBOSITY", "DIFFUSERS_VERBOSITY", "HF_HUB_DISABLE_PROGRESS_BARS")
    }
    done = subprocess.run(
        [sys.executable, "-m", "optimizer", "make-offline-assets", str(tmp_path / "a")],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert done.returncode == 0, done.stderr
    assert "Writing model shards" not in done.stderr and "[transformers]" not in done.stderr, (
        done.stderr
    )
    assert done.stdout.count("wrote the tiny random-weight") == 5
    from optimizer.cli import QUIET_LIBRARIES, quiet_libraries

    saved = {k: os.environ.get(k) for k in QUIET_LIBRARIES}
    try:
        os.environ["TRANSFORMERS_VERBOSITY"] = "info"
        quiet_libraries()
        assert (
            os.environ["TRANSFORMERS_VERBOSITY"] == "info"
            and os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] == "1"
        )
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
