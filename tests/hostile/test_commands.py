"""Hostile tests of the commands added since the earlier rounds: the miniature world's
``toy-world train / check / measure``, the landmark detector's child, the viewer's sequences,
``template``, ``landmarks embed`` and ``make-offline-assets``.

Families, as the findings were filed: code execution (a checkpoint that runs a command), data
loss (a command that replaces or deletes what it was not asked to), hangs and memory (a child
that never answers, a count that asks for 100 GB, a deflated sequence that asks for 5 GB, a
stop that does not reach the children), tracebacks, and unclear messages or nonsense accepted.
Each case failed before its fix. The refusals come before any model loads, so most cases run
``optimizer.cli.main`` in this process.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from diffhead_formats.bundle import BundleError, read_bundle
from diffhead_formats.sequence import SequenceTooLarge, load_sequence
from optimizer.bundle.writer import write_bundle
from optimizer.cli import OFFLINE_ASSETS_MARKER, main
from optimizer.head.standin import write_standin_head
from optimizer.landmarks.detector import DetectorError, FaceMeshDetector
from optimizer.toy_world.fit_models import MARKER as TOY_MARKER
from optimizer.toy_world.fit_models import WORK_MARKER, ToyTrainConfig
from optimizer.toy_world.measure import MARKER as MEASURE_MARKER
from optimizer.toy_world.measure import measure, usable_cpus
from optimizer.train.config import build_config
from tests.flame_files import random_bundle_rig
from tests.hostile.test_outputs import _snapshot

REPO = Path(__file__).resolve().parents[2]
USERS = b"the user's own file\n"


def _refused(argv: list[str], capsys) -> str:
    """Run the command; it must exit 2 with one error line, which is returned."""
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own refusal
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, (code, err)
    assert err and "Traceback" not in "\n".join(err), err
    return err[-1]


def _bundle(folder: Path, **meta) -> Path:
    return write_bundle(
        folder,
        {"prompt": "x", "config": {"run": {"seed": 0}}, **meta},
        random_bundle_rig(num_components=4),
        np.zeros((8, 8, 3), np.uint8),
        np.zeros((4, 8, 8), np.float32),
    )


# -- code execution -------------------------------------------------------------------------------


class _RunsACommand:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_toy_world_checkpoint_that_runs_a_command_is_refused_unrun(tmp_path, capsys):
    ran = tmp_path / "it-ran"
    work = tmp_path / "models.train"
    work.mkdir()
    (work / WORK_MARKER).touch()  # even in a folder marked as ours
    settings = ToyTrainConfig().settings()
    torch.save({"settings": settings, "payload": _RunsACommand(ran)}, work / "checkpoint.pt")
    line = _refused(["toy-world", "train", str(tmp_path / "models"), "--resume"], capsys)
    assert "refused" in line and "nothing in it was run" in line and "posix.system" in line, line
    assert not ran.exists()


# -- data loss: the one output rule, walked over every command that writes -------------------------


def _standin(tmp: Path) -> Path:
    return write_standin_head(tmp / "h2.pkl")


def _user_file(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(USERS)
    return path


#: ``(name, setup(tmp) -> argv, fragment of the refusal)``: each a command that writes, pointed
#: at a user's existing output, at its own input, or at a run folder that is not its own
WRITERS = [
    (
        "template over an existing file",
        lambda t: ["template", str(_standin(t)), "--out", str(_user_file(t / "mine.obj"))],
        "exists; choose another path or pass --overwrite",
    ),
    (
        "template over its own input",
        lambda t: ["template", str(_standin(t)), "--out", str(t / "h2.pkl"), "--overwrite"],
        "own input",
    ),
    (
        "landmarks embed over its --flame",
        lambda t: [
            "landmarks",
            "embed",
            "--flame",
            str(_standin(t)),
            "--out",
            str(t / "h2.pkl"),
            "--overwrite",
        ],
        "own input",
    ),
    (
        "landmarks embed over an existing --json",
        lambda t: [
            "landmarks",
            "embed",
            "--out",
            str(t / "emb.npz"),
            "--json",
            str(_user_file(t / "report.json")),
        ],
        "--json",
    ),
    (
        "landmarks embed over an existing --picture",
        lambda t: [
            "landmarks",
            "embed",
            "--out",
            str(t / "emb.npz"),
            "--picture",
            str(_user_file(t / "me.png")),
        ],
        "--picture",
    ),
    (
        "make-offline-assets into a user's folder",
        lambda t: ["make-offline-assets", str(_user_file(t / "d" / "head.pkl").parent)],
        "which diffhead did not write",
    ),
    (
        "make-offline-assets into a bundle",
        lambda t: ["make-offline-assets", str(_bundle(t / "bundle")), "--overwrite"],
        "diffhead bundle",
    ),
    (
        "make-offline-assets into its own earlier folder without --overwrite",
        lambda t: [
            "make-offline-assets",
            str(_user_file(t / "assets" / OFFLINE_ASSETS_MARKER).parent),
        ],
        "--overwrite",
    ),
    (
        "toy-world check over an existing --json",
        lambda t: ["toy-world", "check", "--json", str(_user_file(t / "r.json"))],
        "--json",
    ),
    (
        "toy-world check over an existing --grid",
        lambda t: ["toy-world", "check", "--grid", str(_user_file(t / "g.png"))],
        "--grid",
    ),
    (
        "toy-world check with --json and --grid the same file",
        lambda t: ["toy-world", "check", "--json", str(t / "x"), "--grid", str(t / "x")],
        "its own path",
    ),
    (
        "toy-world measure into a user's folder",
        lambda t: ["toy-world", "measure", str(_user_file(t / "out" / "candidates.txt").parent)],
        "which diffhead did not write",
    ),
    (
        "toy-world train into a user's folder",
        lambda t: ["toy-world", "train", str(_user_file(t / "models" / "notes.txt").parent)],
        "which diffhead did not write",
    ),
    (
        "toy-world train into its own earlier output without --overwrite",
        lambda t: ["toy-world", "train", str(_user_file(t / "models" / TOY_MARKER).parent)],
        "--overwrite",
    ),
    (
        "toy-world train beside a work folder that is not its own",
        lambda t: [
            "toy-world",
            "train",
            str(_user_file(t / "models.train" / "tokenizer" / "notes.txt").parents[1])[:-6],
        ],
        "did not write",
    ),
    (
        "toy-world train resuming from a work folder that is not its own",
        lambda t: [
            "toy-world",
            "train",
            str(_user_file(t / "models.train" / "checkpoint.pt").parent)[:-6],
            "--resume",
        ],
        "did not write",
    ),
    (
        "generate beside a run folder that is not its own",
        lambda t: [
            "generate",
            "x",
            "--preset",
            "smoke",
            "--out",
            str(_user_file(t / "a.run" / "checkpoint.pt").parent)[:-4],
        ],
        "is not diffhead's run folder",
    ),
    (
        "render over an existing video",
        lambda t: [
            "render",
            str(_bundle(t / "b")),
            "--turntable",
            "--out",
            str(_user_file(t / "v.mp4")),
        ],
        "--out",
    ),
    (
        "evaluate over an existing report",
        lambda t: [
            "evaluate",
            str(_bundle(t / "b")),
            "--clip",
            "clip",
            "--json",
            str(_user_file(t / "r.json")),
        ],
        "--json",
    ),
    (
        "export over an existing file",
        lambda t: ["export", str(_bundle(t / "b")), "--out", str(_user_file(t / "x.glb"))],
        "--out",
    ),
]


@pytest.mark.parametrize("setup, fragment", [w[1:] for w in WRITERS], ids=[w[0] for w in WRITERS])
def test_no_command_writes_over_what_it_was_not_asked_to(tmp_path, capsys, setup, fragment):
    argv = setup(tmp_path)
    before = _snapshot(tmp_path)
    line = _refused(argv, capsys)
    assert fragment in line, line
    assert _snapshot(tmp_path) == before


def test_toy_world_train_keeps_the_users_files_in_its_earlier_output(tmp_path):
    """Replacing an earlier output (``--overwrite``) replaces only what the command writes,
    and its work folder keeps what the user put there."""
    small = [
        *("--images", "4", "--vae-steps", "1", "--unet-steps", "1", "--clip-steps", "1"),
        *("--segmenter-steps", "1", "--segmenter-images", "4"),
    ]
    out = tmp_path / "models"
    assert main(["toy-world", "train", str(out), *small]) == 0
    (out / "notes.txt").write_bytes(USERS)
    work = tmp_path / "models.train"
    work.mkdir()
    (work / WORK_MARKER).touch()
    (work / "mine.txt").write_bytes(USERS)  # the user's, in our marked work folder
    assert main(["toy-world", "train", str(out), *small, "--overwrite"]) == 0
    assert (out / "notes.txt").read_bytes() == USERS and (out / TOY_MARKER).is_file()
    assert sorted(os.listdir(work)) == [WORK_MARKER, "mine.txt"]  # its checkpoint gone, not these
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".models.")]  # no leftovers


# -- hangs and memory -----------------------------------------------------------------------------


def _child(tmp_path: Path, body: str) -> Path:
    """An executable "detector Python" that runs ``body`` whatever script it is given."""
    script = tmp_path / "child.py"
    script.write_text("import os, struct, sys, time\n" + body)
    launcher = tmp_path / "python"
    launcher.write_text(f"#!/bin/sh\nexec {sys.executable} {script}\n")
    launcher.chmod(0o755)
    return launcher


GREET = 'os.write(1, b"DHFM")\n'
TAKE_IMAGE = "sys.stdin.buffer.read(12 + 32 * 32 * 3)\n"
CHILDREN = [
    ("never answers", "time.sleep(100000)\n", "gave no answer in 2 s to load its model"),
    ("greets, then stops", GREET + "time.sleep(100000)\n", "gave no answer in 2 s for a 32 x 32"),
    (
        "a count of 0xFFFFFFFF",
        GREET + TAKE_IMAGE + 'os.write(1, struct.pack("<I", 0xFFFFFFFF)); time.sleep(100)\n',
        "answered 4294967295 landmarks",
    ),
    (
        "5 landmarks",
        GREET + TAKE_IMAGE + 'os.write(1, struct.pack("<I", 5) + bytes(120)); time.sleep(100)\n',
        "answered 5 landmarks",
    ),
    (
        "NaN landmarks",
        GREET
        + TAKE_IMAGE
        + 'os.write(1, struct.pack("<I", 478) + struct.pack("<d", float("nan")) * 1434)\n'
        + "time.sleep(100)\n",
        "non-finite",
    ),
    ("a Python without mediapipe", "sys.exit('No module named mediapipe')\n", "mediapipe"),
]


@pytest.mark.parametrize("body, fragment", [c[1:] for c in CHILDREN], ids=[c[0] for c in CHILDREN])
def test_a_detector_child_that_breaks_the_protocol_is_stopped_and_named(tmp_path, body, fragment):
    python = _child(tmp_path, body)
    start = time.monotonic()
    with pytest.raises(DetectorError) as caught:
        with FaceMeshDetector(python, start_seconds=2, image_seconds=2) as detect:
            detect(np.zeros((32, 32, 3), np.uint8))
    message = str(caught.value)
    assert fragment in message and str(python) in message, message
    assert "seek of closed file" not in message and "broadcast" not in message
    assert time.monotonic() - start < 20


def _deflated_zeros(path: Path, shape=(100_000, 1000)) -> Path:
    """An .npz of float32 zeros of ``shape``, deflated: under a megabyte on disk."""
    header = np.lib.format.header_data_from_array_1_0(np.zeros((1,), np.float32))
    header["shape"] = shape
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        with zf.open("expression.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_1_0(fh, header)
            row = bytes(4 * shape[1])
            for _ in range(shape[0]):
                fh.write(row)
    return path


def test_a_deflated_sequence_that_declares_gigabytes_is_refused_from_its_header(tmp_path):
    from optimizer.view.server import MAX_SEQUENCE_VALUES, dropped_sequence_json, sequence_json

    path = _deflated_zeros(tmp_path / "zeros.npz")
    assert path.stat().st_size < 1_000_000
    load_sequence(path)  # within the format's own bounds: a reader that asks for no less reads it
    for read in (lambda: sequence_json(path), lambda: dropped_sequence_json(path.read_bytes())):
        with pytest.raises(SequenceTooLarge, match=f"more than the {MAX_SEQUENCE_VALUES:,}"):
            read()


def test_a_dropped_sequence_that_declares_gigabytes_is_413(tmp_path):
    import http.client

    from tests.view.conftest import running
    from tests.view.test_viewer import _fake_three, _tiny_glb

    data = _deflated_zeros(tmp_path / "zeros.npz").read_bytes()
    with running(_tiny_glb(tmp_path / "m.glb"), _fake_three(tmp_path / "three")) as server:
        connection = http.client.HTTPConnection("127.0.0.1", server.port, timeout=60)
        connection.request(
            "POST",
            "/sequence?name=zeros.npz",
            body=data,
            headers={"Content-Type": "application/octet-stream"},
        )
        response = connection.getresponse()
        body = response.read().decode()
    assert response.status == 413 and "zeros.npz" in body and "numbers" in body, body


def test_measure_caps_its_jobs_at_the_cpus(tmp_path):
    lines: list[str] = []
    measure(tmp_path / "m", runs=[], jobs=1_000_000_000, report=lines.append, edit=False)
    assert lines[0] == (
        f"--jobs 1000000000: {usable_cpus()} at once, as many as the CPUs this process may use"
    )
    assert (tmp_path / "m" / MEASURE_MARKER).is_file()


def test_a_stop_reaches_measures_children_and_a_second_one_prints_no_traceback(tmp_path):
    """SIGTERM to ``toy-world measure`` while its generate child runs: the child is asked to
    checkpoint and stop (it exits 130), the measurement exits 130 at once, not when the child
    would have finished; a second SIGTERM during the teardown prints no traceback."""
    out = tmp_path / "m"
    command = [sys.executable, "-m", "optimizer", "toy-world", "measure", str(out)]
    command += ["--groups", "main", "--seeds", "1", "--jobs", "1", "--no-edit"]
    proc = subprocess.Popen(
        command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    logs = out / "logs"
    deadline = time.monotonic() + 300
    while not any("it_per_s" in p.read_text(errors="replace") for p in logs.glob("*.log")):
        if time.monotonic() > deadline or proc.poll() is not None:  # it never started iterating
            proc.kill()
            pytest.fail(f"no generate child iterated: {proc.communicate()[1][-2000:]}")
        time.sleep(0.5)
    stopped = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)  # a second one, during the shutdown
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert time.monotonic() - stopped < 90
    assert "Traceback" not in err and "Exception ignored" not in err, err[-2000:]
    bundle = next((out / "avatars").iterdir(), None)
    assert bundle is None or not (bundle / "avatar.json").exists()
    runs = list((out / "avatars").glob("*.run"))
    assert runs and (runs[0] / "checkpoint.pt").is_file(), "the child checkpointed to resume"


# -- tracebacks and nonsense accepted -------------------------------------------------------------

ARGPARSE = [
    (["toy-world", "measure", "OUT", "--iterations", "-5"], "--iterations"),
    (["toy-world", "measure", "OUT", "--jobs", "0"], "--jobs"),
    (["toy-world", "measure", "OUT", "--seeds", "-1"], "--seeds"),
    (["toy-world", "check", "--steps", "0"], "--steps"),
    (["toy-world", "check", "--samples", "0"], "--samples"),
    (["toy-world", "check", "--guidance-scale", "nan"], "--guidance-scale"),
    (["toy-world", "train", "OUT", "--threads", "0"], "--threads"),
    (["landmarks", "embed", "--out", "x.npz", "--size", "0"], "--size"),
]


@pytest.mark.parametrize(
    "argv, flag", ARGPARSE, ids=[" ".join(a[:2] + a[-2:]) for a, _ in ARGPARSE]
)
def test_a_count_or_scale_out_of_range_is_one_line_before_anything_is_made(
    tmp_path, capsys, monkeypatch, argv, flag
):
    monkeypatch.chdir(tmp_path)
    line = _refused(argv, capsys)
    assert flag in line, line
    assert not os.listdir(tmp_path)  # no folder made first


SETTINGS = [
    "template.enlarge_spatial_sigma=0",
    "render.radius=0",
    "render.sigma=0",
    "render.faces_per_pixel=0",
    "run.background_pool=0",
    "render.max_candidates=-1",
    "schedule.alpha_min=2",
    "schedule.texture_block=-1",
    "segment.threshold=2",
    "run.elevation=1000",
]


@pytest.mark.parametrize("setting", SETTINGS)
def test_a_setting_that_cannot_work_is_refused_before_anything_loads(setting):
    key = setting.split("=")[0]
    with pytest.raises(ValueError, match=f"{key} must "):
        build_config("x", "smoke", overrides=[setting])


def test_a_setting_out_of_range_is_one_line_from_generate(tmp_path, capsys):
    argv = ["generate", "x", "--preset", "smoke", "--out", str(tmp_path / "a")]
    line = _refused(argv + ["--set", "render.sigma=0"], capsys)
    assert line == "diffhead: error: config: render.sigma must be in (0, inf), found 0", line
    assert not os.listdir(tmp_path)


@pytest.mark.parametrize(
    "names, fragment",
    [
        (["root", "root", "jaw", "jaw", "jaw"], "repeat ['jaw', 'root']"),
        (['ro"ot', "neck", "jaw", "left_eye", "right_eye"], "quote"),
        (["r" * 64, "neck", "jaw", "left_eye", "right_eye"], "63 bytes"),
    ],
    ids=["repeated", "a quote", "64 characters"],
)
def test_a_bundle_whose_joint_names_cannot_be_bones_is_refused_by_the_reader(
    tmp_path, names, fragment
):
    folder = _bundle(tmp_path / "b")  # the writer refuses such names: edited in afterwards
    meta = json.loads((folder / "avatar.json").read_text())
    meta["joint_names"] = names
    (folder / "avatar.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError) as caught:
        read_bundle(folder)
    assert "joint_names" in str(caught.value) and fragment in str(caught.value), caught.value


@pytest.mark.parametrize(
    "arrays, fragment",
    [
        (
            {"expression": np.full((3, 4), np.iinfo(np.uint64).max, np.uint64)},
            "magnitude 1.84e+19",
        ),
        (
            {
                "expression": np.zeros((3, 4)),
                "eyes_pose": np.zeros((3, 6)),
                "left_eye_pose": np.ones((3, 3)),
            },
            "both 'eyes_pose' and 'left_eye_pose'",
        ),
        (
            {"expression": np.zeros((3, 4)), "exp": np.ones((3, 4))},
            "both 'expression' and 'exp'",
        ),
        (
            {
                "expression": np.zeros((3, 4)),
                "pose": np.zeros((3, 15)),
                "jaw_pose": np.ones((3, 3)),
            },
            "both 'pose' and 'jaw_pose'",
        ),
    ],
    ids=["uint64 maximum", "both eye layouts", "two expression names", "pose and a part"],
)
def test_a_sequence_that_cannot_be_an_animation_is_refused(tmp_path, arrays, fragment):
    path = tmp_path / "s.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError) as caught:
        load_sequence(path)
    assert fragment in str(caught.value) and str(path) in str(caught.value)


def test_a_detector_python_without_mediapipe_names_itself_and_the_install(tmp_path, monkeypatch):
    python = _child(
        tmp_path, "sys.stderr.write('ModuleNotFoundError: mediapipe\\n'); sys.exit(1)\n"
    )
    monkeypatch.setenv("DIFFHEAD_DETECTOR_PYTHON", str(python))
    with pytest.raises(DetectorError) as caught:
        FaceMeshDetector()
    message = str(caught.value)
    assert str(python) in message and "--install-detector" in message, message
    assert "ModuleNotFoundError: mediapipe" in message and "seek of closed file" not in message


def _small_disk(blocks: int):
    """In the child: files larger than ``blocks`` KiB cannot be written (EFBIG), as on a full
    disk (Python ignores SIGXFSZ, so the write fails instead of killing)."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (blocks * 1024, blocks * 1024))

    return limit


def test_toy_world_train_on_a_full_disk_is_one_line_and_leaves_no_partial_file(tmp_path):
    out = tmp_path / "models"
    small = [
        *("--images", "4", "--vae-steps", "1", "--unet-steps", "1", "--clip-steps", "1"),
        *("--segmenter-steps", "1", "--segmenter-images", "4"),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "optimizer", "toy-world", "train", str(out), *small],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
        preexec_fn=_small_disk(2000),  # the checkpoint is about 2 MB
    )
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert "could not write the checkpoint" in lines[-1] and "free disk space" in lines[-1]
    work = tmp_path / "models.train"
    files = sorted(str(p.relative_to(work)) for p in work.rglob("*") if p.is_file())
    # no partial checkpoint and no models: only the work folder's marker and the tokenizer it
    # builds first (remade by the next run), nothing beside the folders
    assert not out.exists() and sorted(os.listdir(tmp_path)) == ["models.train"]
    assert all(f == WORK_MARKER or f.startswith("tokenizer/") for f in files), files


def test_a_failed_measurement_child_is_one_line(tmp_path, capsys):
    """A generate child that fails (here: no such model folder) ends the measurement with one
    line naming its log, exit 1, not a RuntimeError traceback."""
    argv = ["toy-world", "measure", str(tmp_path / "m"), "--groups", "main", "--seeds", "1"]
    code = main(argv + ["--jobs", "1", "--no-edit", "--model", str(tmp_path / "no-model")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and "failed (exit 2); its output is in" in err[-1], err
