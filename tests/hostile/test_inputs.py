"""Hostile inputs (issue 15, items 10-13 and 17): every bad input is one clear line, exit 2,
before any model loads, and nothing the user had is changed.

The cases are data: ``(family, name, make, argv, fragment)``. ``make(tmp, bundle)`` builds the
bad input in ``tmp`` (``bundle`` is a good bundle to copy) and returns a mapping for the
``{placeholders}`` of ``argv``; the command then runs in this process (``optimizer.cli.main``)
and must exit 2 with ``fragment`` in its ``diffhead: error:`` line, no traceback, every file
that was in ``tmp`` before byte for byte unchanged, and nothing new written but what the case
allows (no ``OUT.run/``, no video, no report).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from optimizer.cli import main


def _copy(tmp: Path, bundle: Path) -> Path:
    out = tmp / "bundle"
    shutil.copytree(bundle, out)
    return out


def _edit_meta(**changes):
    def make(tmp, bundle):
        out = _copy(tmp, bundle)
        meta = json.loads((out / "avatar.json").read_text())
        for key, value in changes.items():
            if value is _DELETE:
                meta.pop(key, None)
            else:
                meta[key] = value(meta) if callable(value) else value
        (out / "avatar.json").write_text(json.dumps(meta))
        return {"bundle": out}

    return make


_DELETE = object()


def _texture(data: bytes | None = None, transform=None):
    def make(tmp, bundle):
        out = _copy(tmp, bundle)
        png = out / "texture.png"
        png.write_bytes(transform(png.read_bytes()) if transform else data)
        return {"bundle": out}

    return make


def _huge_png_header(data: bytes) -> bytes:
    return data[:16] + (60000).to_bytes(4, "big") + (60000).to_bytes(4, "big") + data[24:]


def _rig(**changes):
    def make(tmp, bundle):
        out = _copy(tmp, bundle)
        with np.load(out / "avatar.npz") as z:
            rig = {k: z[k] for k in z.files}
        for key, fn in changes.items():
            rig[key] = fn(rig[key])
        np.savez(out / "avatar.npz", **rig)
        return {"bundle": out}

    return make


def _kintree_out_of_range(k):
    k = k.copy()
    k[0, 2] = 7
    return k


def _sequence(**arrays):
    def make(tmp, bundle):
        path = tmp / "seq.npz"
        if arrays.get("raw") is not None:
            path.write_bytes(arrays["raw"])
        else:
            np.savez(path, **arrays)
        return {"bundle": bundle, "sequence": path}

    return make


def _config_file(content: str):
    def make(tmp, bundle):
        path = tmp / "config.json"
        path.write_text(content)
        return {"config": path}

    return make


def _checkpoint(content: bytes | None, directory: bool = False):
    def make(tmp, bundle):
        run = tmp / "out.run"
        run.mkdir()
        (run / ".diffhead-run").touch()
        if directory:
            (run / "checkpoint.pt").mkdir()
        else:
            (run / "checkpoint.pt").write_bytes(content)
        return {}

    return make


def _checkpoint_of(state):
    def make(tmp, bundle):
        import torch

        run = tmp / "out.run"
        run.mkdir()
        (run / ".diffhead-run").touch()
        torch.save(state, run / "checkpoint.pt")
        return {}

    return make


class _SelfHolding:
    """A chumpy-like object whose array is itself."""

    def __init__(self):
        self.x = self


class _HugeSparse:
    """A scipy.sparse-like state declaring 5 x 10^12 elements (931 GiB dense)."""

    def __init__(self):
        self._shape = (5, 10**12)
        self.data, self.row, self.col = np.ones(1), np.zeros(1, np.int64), np.zeros(1, np.int64)


def _flame_pickle(**changes):
    def make(tmp, bundle):
        from tests.flame_files import fake_module_pickle, random_flame

        model = random_flame(num_components=400)
        model.update({k: v() for k, v in changes.items()})
        path = tmp / "flame.pkl"
        path.write_bytes(
            fake_module_pickle(
                model,
                {"chumpy.ch.Ch": _SelfHolding, "scipy.sparse.hostile.coo_matrix": _HugeSparse},
            )
        )
        return {"flame": path}

    return make


def _flame_npz(**changes):
    def make(tmp, bundle):
        from tests.flame_files import random_flame

        model = random_flame(num_components=400)
        model.update({k: v(model[k]) for k, v in changes.items()})
        path = tmp / "flame.npz"
        np.savez(path, **model)
        return {"flame": path}

    return make


def _nothing(tmp, bundle):
    return {"bundle": bundle}


TEMPLATE = ["template", "{flame}", "--out", "{tmp}/template.obj"]
GENERATE = ["generate", "a zombie", "--out", "{tmp}/out", "--preset", "smoke"]
RENDER = [
    "render",
    "{bundle}",
    "--out",
    "{tmp}/video.mp4",
    "--turntable",
    "--frames",
    "2",
    "--size",
    "32",
    "--device",
    "cpu",
]
SEQUENCE = [
    "render",
    "{bundle}",
    "--out",
    "{tmp}/video.mp4",
    "--sequence",
    "{sequence}",
    "--size",
    "32",
    "--device",
    "cpu",
]
T, E = 6, 10

CASES = [
    # -- FLAME files (items 14, 17): bounded before allocation, named, nothing written ----------------
    (
        "flame",
        "a chumpy array holding itself",
        _flame_pickle(v_template=_SelfHolding),
        TEMPLATE,
        "nested more than 8 deep",
    ),
    (
        "flame",
        "a sparse J_regressor of 5 x 10^12",
        _flame_pickle(J_regressor=_HugeSparse),
        TEMPLATE,
        "(5, 1000000000000): a FLAME matrix has two dimensions and at most",
    ),
    (
        "flame",
        "faces as int8 for 246 vertices",
        _flame_npz(f=lambda f: f.astype(np.int8)),
        TEMPLATE,
        "too small to index 246 vertices",
    ),
    (
        "flame",
        "a negative face index",
        _flame_npz(f=lambda f: np.where(f == f.max(), -1, f.astype(np.int64))),
        TEMPLATE,
        "'f' holds vertex indices from -1 to",
    ),
    (
        "flame",
        "--flame a folder",
        lambda tmp, bundle: {"flame": tmp},
        TEMPLATE,
        "is a folder; pass the FLAME model",
    ),
    # -- command lines and configs (item 13): refused before anything loads, no OUT.run/ left ----
    (
        "config",
        "log_every 0",
        _nothing,
        GENERATE + ["--set", "run.log_every=0"],
        "run.log_every must be at least 1",
    ),
    (
        "config",
        "views_per_iteration 0",
        _nothing,
        GENERATE + ["--set", "run.views_per_iteration=0"],
        "run.views_per_iteration must be at least 1",
    ),
    (
        "config",
        "mask_views 0",
        _nothing,
        GENERATE + ["--set", "run.mask_views=0"],
        "run.mask_views must be at least 1",
    ),
    (
        "config",
        "texture_size -1",
        _nothing,
        GENERATE + ["--set", "avatar.texture_size=-1"],
        "avatar.texture_size must be at least 1",
    ),
    (
        "config",
        "bake_size 0",
        _nothing,
        GENERATE + ["--set", "run.bake_size=0"],
        "run.bake_size must be at least 1",
    ),
    (
        "config",
        "azimuth_range a number",
        _nothing,
        GENERATE + ["--set", "run.azimuth_range=5"],
        "run.azimuth_range must be a list of 2 finite numbers, found 5",
    ),
    (
        "config",
        "azimuth_range reversed",
        _nothing,
        GENERATE + ["--set", "run.azimuth_range=[30, -30]"],
        "low < high",
    ),
    (
        "config",
        "iterations a word",
        _nothing,
        GENERATE + ["--set", 'schedule.iterations="abc"'],
        "schedule.iterations must be an integer, found 'abc'",
    ),
    (
        "config",
        "device tpu",
        _nothing,
        GENERATE + ["--set", 'run.device="tpu"'],
        "run.device must be auto, cpu, cuda",
    ),
    (
        "config",
        "render size without its latent size",
        _nothing,
        GENERATE[:-2] + ["--set", "render.render_size=256"],
        "must be 8 x render.latent_size (64)",
    ),
    (
        "config",
        "a NaN learning rate",
        _nothing,
        GENERATE + ["--set", "optim.texture_lr=NaN"],
        "optim.texture_lr must be a finite number",
    ),
    (
        "config",
        "a section that is a number",
        _nothing,
        GENERATE + ["--set", "run=3"],
        "must name section.key",
    ),
    (
        "config",
        "--config a JSON list",
        _config_file("[1, 2]"),
        GENERATE + ["--config", "{config}"],
        "expected a JSON object of sections",
    ),
    (
        "config",
        "--config not JSON",
        _config_file("{run: 1"),
        GENERATE + ["--config", "{config}"],
        "--config",
    ),
    (
        "config",
        "--config a section a list",
        _config_file('{"run": [1]}'),
        GENERATE + ["--config", "{config}"],
        "config: run must be a section",
    ),
    (
        "config",
        "--out under a file",
        lambda tmp, bundle: (tmp / "afile").write_text("mine") and {},
        ["generate", "a zombie", "--out", "{tmp}/afile/b", "--preset", "smoke"],
        "afile is a file, not a folder",
    ),
    (
        "config",
        "--out . in a folder of the user's",
        lambda tmp, bundle: (tmp / "thesis.txt").write_text("mine") and {},
        ["generate", "a zombie", "--out", "{tmp}/.", "--preset", "smoke"],
        "is not a diffhead bundle (holds thesis.txt)",
    ),
    # -- size settings (issue 24): an upper bound each, named, before anything loads ------------------
    (
        "config",
        "views_per_iteration 100000",
        _nothing,
        GENERATE + ["--set", "run.views_per_iteration=100000"],
        "run.views_per_iteration is 100000, more than the 16 it may be",
    ),
    (
        "config",
        "hidden 10^8",
        _nothing,
        GENERATE + ["--set", "avatar.hidden=100000000"],
        "avatar.hidden is 100000000, more than the 4096 it may be",
    ),
    (
        "config",
        "texture_size 100000",
        _nothing,
        GENERATE + ["--set", "avatar.texture_size=100000"],
        "avatar.texture_size is 100000, more than the 4096 it may be",
    ),
    (
        "config",
        "bake_size 200000",
        _nothing,
        GENERATE + ["--set", "run.bake_size=200000"],
        "run.bake_size is 200000, more than the 8192 it may be",
    ),
    (
        "config",
        "mask_views 10^6",
        _nothing,
        GENERATE + ["--set", "run.mask_views=1000000"],
        "run.mask_views is 1000000, more than the 720 it may be",
    ),
    (
        "config",
        "bake_azimuths 1000 of them",
        _nothing,
        GENERATE + ["--set", f"run.bake_azimuths={[0.0] * 1000}"],
        "run.bake_azimuths holds 1000 values, more than the 360 it may be",
    ),
    # -- every setting applied or refused (issue 24): --iterations would silently replace it ----------
    (
        "config",
        "iterations twice",
        _nothing,
        GENERATE + ["--iterations", "5", "--set", "schedule.iterations=7"],
        "the iterations are given twice: 5 (--iterations",
    ),
    (
        "config",
        "an edit's iterations by --set",
        _nothing,
        ["edit", "{bundle}", "a ghost", "--out", "{tmp}/e", "--set", "schedule.iterations=3"],
        "give --iterations N alone",
    ),
    (
        "config",
        "a prompt that is not UTF-8",
        _nothing,
        ["generate", "a \udcff zombie", "--out", "{tmp}/out", "--preset", "smoke"],
        "the prompt is not valid UTF-8 text (bytes b'\\xff' at character 2)",
    ),
    # -- checkpoints (item 11): what is wrong and what to do, the file left as it was -------------
    (
        "checkpoint",
        "truncated",
        _checkpoint(b"PK\x03\x04garbage"),
        GENERATE + ["--resume"],
        "cannot be read as a checkpoint",
    ),
    (
        "checkpoint",
        "random bytes",
        _checkpoint(bytes(range(256)) * 8),
        GENERATE + ["--resume"],
        "cannot be read as a checkpoint",
    ),
    (
        "checkpoint",
        "empty",
        _checkpoint(b""),
        GENERATE + ["--resume"],
        "cannot be read as a checkpoint",
    ),
    (
        "checkpoint",
        "a directory",
        _checkpoint(None, directory=True),
        GENERATE + ["--resume"],
        "not a file",
    ),
    (
        "checkpoint",
        "an empty dict",
        _checkpoint_of({}),
        GENERATE + ["--resume"],
        "not a diffhead checkpoint",
    ),
    (
        "checkpoint",
        "another state",
        _checkpoint_of(
            {
                "config": {"prompt": "a zombie"},
                "iteration": 3,
                "generator": 0,
                "avatar": {},
                "texture_optim": {},
                "geometry_optim": {},
            }
        ),
        GENERATE + ["--resume"],
        "other settings that change the result",
    ),
    # -- bundles (items 10, 17) into render ------------------------------------------------------------
    (
        "bundle",
        "texture.png is text",
        _texture(b"hello, I am not an image"),
        RENDER,
        "not a PNG image",
    ),
    ("bundle", "texture.png is empty", _texture(b""), RENDER, "not a PNG image (0 bytes)"),
    (
        "bundle",
        "texture.png truncated",
        _texture(transform=lambda d: d[: len(d) // 2]),
        RENDER,
        "truncated PNG",
    ),
    (
        "bundle",
        "texture.png declares 60000 x 60000",
        _texture(transform=_huge_png_header),
        RENDER,
        "a 60000 x 60000 image",
    ),
    (
        "bundle",
        "version true",
        _edit_meta(version=True),
        RENDER,
        "format version True is not supported",
    ),
    (
        "bundle",
        "3 joint names for 5 joints",
        _edit_meta(joint_names=["a", "b", "c"]),
        RENDER,
        "'joint_names' must be 5 names",
    ),
    (
        "bundle",
        "integer joint names",
        _edit_meta(joint_names=[0, 1, 2, 3, 4]),
        RENDER,
        "'joint_names' must be 5 names",
    ),
    (
        "bundle",
        "a garbage latent_to_rgb",
        _edit_meta(latent_to_rgb="purple"),
        RENDER,
        "'latent_to_rgb' must be 4 rows of 3 finite numbers",
    ),
    (
        "bundle",
        "a file outside the bundle",
        _edit_meta(files=lambda m: {**m["files"], "texture": "../../etc/passwd"}),
        RENDER,
        "outside the bundle folder",
    ),
    (
        "bundle",
        "files a list",
        _edit_meta(files=["avatar.npz"]),
        RENDER,
        "'files' must be a mapping",
    ),
    (
        "bundle",
        "kintree parent out of range",
        _rig(kintree_table=_kintree_out_of_range),
        RENDER,
        "'kintree_table' parents",
    ),
    (
        "bundle",
        "faces as floats",
        _rig(f=lambda f: f.astype(np.float32)),
        RENDER,
        "'f' holds float32 values",
    ),
    (
        "bundle",
        "a negative face index",
        _rig(f=lambda f: np.where(np.arange(f.size).reshape(f.shape) == 0, -1, f)),
        RENDER,
        "'f' holds vertex indices from -1",
    ),
    # -- sequences (item 12) into render ------------------------------------------------------------
    (
        "sequence",
        "fps a list",
        _sequence(expression=np.zeros((T, E)), pose=np.zeros((T, 15)), fps=[25, 30]),
        SEQUENCE,
        "'fps' must be one number",
    ),
    (
        "sequence",
        "fps inf",
        _sequence(expression=np.zeros((T, E)), pose=np.zeros((T, 15)), fps=np.inf),
        SEQUENCE,
        "'fps' is inf",
    ),
    (
        "sequence",
        "fps negative",
        _sequence(expression=np.zeros((T, E)), pose=np.zeros((T, 15)), fps=-25.0),
        SEQUENCE,
        "'fps' is -25.0",
    ),
    (
        "sequence",
        "fps NaN",
        _sequence(expression=np.zeros((T, E)), pose=np.zeros((T, 15)), fps=np.nan),
        SEQUENCE,
        "'fps' is nan",
    ),
    (
        "sequence",
        "fps 1e-6",
        _sequence(expression=np.zeros((T, E)), pose=np.zeros((T, 15)), fps=1e-6),
        SEQUENCE,
        "expected a frame rate in [1, 1000]",
    ),
    (
        "sequence",
        "pose (15, T)",
        _sequence(expression=np.zeros((T, E)), pose=np.zeros((15, T))),
        SEQUENCE,
        "'pose' has shape (15, 6), expected (6, 15)",
    ),
    (
        "sequence",
        "zero frames",
        _sequence(expression=np.zeros((0, E)), pose=np.zeros((0, 15))),
        SEQUENCE,
        "expected (T, E) with T >= 1 frames",
    ),
    (
        "sequence",
        "strings",
        _sequence(expression=np.array([["a"] * E] * T), pose=np.zeros((T, 15))),
        SEQUENCE,
        "'expression' holds <U1 values, expected numbers",
    ),
    (
        "sequence",
        "a jaw of the wrong width",
        _sequence(expression=np.zeros((T, E)), jaw_pose=np.zeros((T, 4))),
        SEQUENCE,
        "'jaw_pose' has shape (6, 4), expected (6, 3)",
    ),
    (
        "sequence",
        "too many frames",
        _sequence(expression=np.zeros((100_001, 1), np.float32)),
        SEQUENCE,
        "more than the 100000 a sequence may have",
    ),
    (
        "sequence",
        "not a zip",
        _sequence(raw=b"expression,pose\n1,2\n"),
        SEQUENCE,
        "not a readable .npz sequence",
    ),
    (
        "sequence",
        "a folder",
        lambda tmp, bundle: {"bundle": bundle, "sequence": tmp},
        SEQUENCE,
        "is a folder, expected a sequence .npz file",
    ),
]


def test_a_protocol_2_pickle_with_an_empty_array_is_read(tmp_path):
    """Python writes ``b""`` in protocol 2 as ``__builtin__.bytes()``: allowed (``bytes(n)`` of a
    count, which would allocate, is not)."""
    import pickle

    from optimizer.head.safe_pickle import UnsafePickleError, safe_load

    path = tmp_path / "empty.pkl"
    path.write_bytes(pickle.dumps({"a": np.zeros(0), "b": b""}, protocol=2))
    assert b"bytes" in path.read_bytes()
    loaded = safe_load(path)
    assert loaded["a"].shape == (0,) and loaded["b"] == b""
    path.write_bytes(b"\x80\x02c__builtin__\nbytes\nJ\x00\xca\x9a;\x85R.")  # bytes(10**9)
    with pytest.raises(UnsafePickleError, match="refusing bytes"):
        safe_load(path)


def test_a_checkpoint_that_cannot_be_written_keeps_the_previous_one(tmp_path, monkeypatch):
    """A full disk during a checkpoint (torch.save reports it as a RuntimeError): one OSError line
    saying the earlier checkpoint is kept, and its bytes are."""
    import torch

    from optimizer.train.checkpoint import write_checkpoint

    path = tmp_path / "out.run" / "checkpoint.pt"
    write_checkpoint(path, {"prompt": "x"}, {"iteration": 1})
    before = path.read_bytes()

    def full_disk(obj, fh):
        fh.write(b"partial")
        raise RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(
        OSError, match="could not write the checkpoint .*the previous checkpoint is kept"
    ):
        write_checkpoint(path, {"prompt": "x"}, {"iteration": 2})
    assert path.read_bytes() == before and sorted(p.name for p in path.parent.iterdir()) == [
        "checkpoint.pt"
    ]


def test_written_files_follow_the_umask(tmp_path):
    import os

    from optimizer.atomic import atomic_write

    old = os.umask(0o022)
    try:
        with atomic_write(tmp_path / "a.json", "w") as fh:
            fh.write("{}")
        os.umask(0o077)
        with atomic_write(tmp_path / "b.json", "w") as fh:
            fh.write("{}")
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o600


def test_a_progress_reader_that_goes_away_stops_the_run_with_a_checkpoint(
    tmp_path, offline_models, standin_path
):
    """``--progress json | head -1``: the run stops at the next iteration boundary, checkpointed
    (exit 130, "continue with --resume"), instead of a BrokenPipeError; ``--resume`` finishes it."""
    import subprocess
    import sys

    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "optimizer",
        "generate",
        "a zombie",
        "--out",
        str(out),
        "--preset",
        "smoke",
        "--flame",
        str(standin_path),
        "--model",
        str(offline_models["sd"]),
        "--segmenter",
        "background",
        "--device",
        "cpu",
        "--progress",
        "json",
    ]
    reader = subprocess.Popen(["head", "-1"], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL)
    result = subprocess.run(
        cmd, stdout=reader.stdin, stderr=subprocess.PIPE, text=True, timeout=600
    )
    reader.stdin.close()
    reader.wait()
    assert result.returncode == 130, result.stderr[-2000:]
    assert "BrokenPipeError" not in result.stderr and "continue with --resume" in result.stderr
    assert (tmp_path / "out.run" / "checkpoint.pt").is_file() and not out.exists()
    done = subprocess.run(cmd[:-2] + ["--resume"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (out / "avatar.json").is_file()


def _tree(folder: Path) -> dict[str, bytes | None]:
    return {
        str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
        for p in sorted(folder.rglob("*"))
    }


@pytest.mark.parametrize(
    "family, name, make, argv, fragment", CASES, ids=[f"{c[0]}: {c[1]}" for c in CASES]
)
def test_a_bad_input_is_one_clear_error_and_changes_nothing(
    tmp_path, smoke_bundle, capsys, family, name, make, argv, fragment
):
    places = make(tmp_path, smoke_bundle) or {}
    before = _tree(tmp_path)
    args = [a.format(tmp=tmp_path, **places) for a in argv]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, err
    errors = [line for line in err.splitlines() if line.startswith("diffhead: error:")]
    assert len(errors) == 1 and fragment in errors[0], err
    assert "Traceback" not in err
    assert _tree(tmp_path) == before  # nothing changed, nothing new (no OUT.run/, no video)
