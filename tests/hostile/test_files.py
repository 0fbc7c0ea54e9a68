"""Hostile files (issue 24: FLAME models, sequences, bundles, torch files): every bad file is one
clear line naming it, exit 2, nothing allocated for what a header merely declares, and what the
user had is unchanged; arrays a format does not name are ignored, neither loaded nor refused.

``CASES`` are ``(family, name, make, argv, fragment)`` as in ``test_inputs.py`` (its helpers
build the files): the command runs in this process and must exit 2 with ``fragment`` in its
``diffhead: error:`` line, no traceback, no advice to load a torch file with
``weights_only=False``, and every file in ``tmp`` unchanged. ``EXTRAS`` are files with members
their format does not name, which must read as if the extras were not there.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import tracemalloc
import zipfile
from pathlib import Path

import numpy as np
import pytest

from optimizer.cli import main
from tests.hostile.test_inputs import (
    GENERATE,
    RENDER,
    SEQUENCE,
    TEMPLATE,
    _checkpoint_of,
    _config_file,
    _copy,
    _nothing,
    _rig,
    _tree,
)

E, T = 10, 6


# -- building blocks -------------------------------------------------------------------------------


def _npy_header(shape: tuple[int, ...], descr: str = "<f8") -> bytes:
    """An ``.npy`` header declaring ``shape`` of ``descr``, with no data after it."""
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        out, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    return out.getvalue()


def _npy(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.save(out, array)
    return out.getvalue()


def _write_npz(
    path: Path,
    arrays: dict[str, np.ndarray],
    raw: dict[str, bytes] | None = None,
    zeros: dict[str, tuple[tuple[int, ...], str]] | None = None,
) -> Path:
    """``np.savez(path, **arrays)`` plus ``raw`` members (zip name -> bytes, as they are) and
    ``zeros`` members (name -> (shape, descr) of zeros, streamed deflated: a large array in a
    small file, as ``np.savez_compressed`` writes one)."""
    np.savez(path, **arrays)
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as zf:
        for name, data in (raw or {}).items():
            zf.writestr(name, data)
        for name, (shape, descr) in (zeros or {}).items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                fh.write(_npy_header(shape, descr))
                left = int(np.prod(shape)) * np.dtype(descr).itemsize
                chunk = bytes(1 << 24)
                while left:
                    fh.write(chunk[: min(left, len(chunk))])
                    left -= min(left, len(chunk))
    return path


class _Declared:
    """Pickles as numpy's ``_reconstruct(ndarray, shape, dtype)`` with no state after it: an
    array of any declared size from a few bytes of pickle."""

    def __init__(self, shape):
        self.shape = shape

    def __reduce__(self):
        return np.core.multiarray._reconstruct, (np.ndarray, self.shape, np.dtype("f8"))


class _Strided:
    """Pickles as ``numpy.ndarray(shape, float64, buffer=8 bytes, strides=0)``: any shape over one number."""

    def __init__(self, shape):
        self.shape = shape

    def __reduce__(self):
        return np.ndarray, (self.shape, np.dtype("f8"), bytes(8), 0, (0,) * len(self.shape))


class _RunsCode:
    """Pickles as a call of ``os.system``: what a torch file must never get to run."""

    def __reduce__(self):
        return os.system, ("true",)


def _changed_flame(changes: dict) -> dict:
    """``random_flame`` (400 components) with ``changes`` applied: ``name -> f(model) -> value``,
    None to remove the key."""
    from tests.flame_files import random_flame

    model = random_flame(num_components=400)
    for key, value in changes.items():
        if value is None:
            model.pop(key)
        else:
            model[key] = value(model)
    return model


def _flame_pickle(raw: bytes | None = None, **changes):
    """``random_flame`` (400 components: 300 identity + 100 expression) as a plain pickle, keys
    replaced by ``changes`` (``name -> f(model) -> value``, None to remove), or the bytes ``raw``."""

    def make(tmp, bundle):
        path = tmp / "flame.pkl"
        if raw is not None:
            path.write_bytes(raw)
            return {"flame": path}
        path.write_bytes(pickle.dumps(_changed_flame(changes), protocol=2))
        return {"flame": path}

    return make


def _flame_npz(raw: dict[str, bytes] | None = None, **changes):
    def make(tmp, bundle):
        return {"flame": _write_npz(tmp / "flame.npz", _changed_flame(changes), raw)}

    return make


def _components(total: int, identity: int):
    """A FLAME .npz whose shapedirs hold ``total`` components, ``identity`` of them identity."""
    return _flame_npz(
        shapedirs=lambda m: np.zeros((len(m["v_template"]), 3, total)), num_shape=lambda m: identity
    )


def _rig_member(raw: dict[str, bytes], drop: tuple[str, ...] = ()):
    """The good bundle with ``avatar.npz``'s members ``drop`` removed and ``raw`` ones added."""

    def make(tmp, bundle):
        out = _copy(tmp, bundle)
        with np.load(out / "avatar.npz") as z:
            rig = {k: z[k] for k in z.files if k not in drop}
        (out / "avatar.npz").unlink()
        _write_npz(out / "avatar.npz", rig, raw)
        return {"bundle": out}

    return make


def _latent(data: bytes):
    def make(tmp, bundle):
        out = _copy(tmp, bundle)
        assert (
            json.loads((out / "avatar.json").read_text())["files"]["texture_latent"]
            == "texture_latent.npy"
        )
        (out / "texture_latent.npy").write_bytes(data)
        return {"bundle": out}

    return make


def _meta_text(text: str):
    def make(tmp, bundle):
        out = _copy(tmp, bundle)
        (out / "avatar.json").write_text(text)
        return {"bundle": out}

    return make


def _avatar_state(state):
    def make(tmp, bundle):
        import torch

        out = _copy(tmp, bundle)
        torch.save(state, out / "avatar_state.pt")
        return {"bundle": out}

    return make


def _sequence_members(raw: dict[str, bytes], **arrays):
    def make(tmp, bundle):
        return {"bundle": bundle, "sequence": _write_npz(tmp / "seq.npz", arrays, raw)}

    return make


def _uv_changes():
    """``_flame_pickle`` changes that give the model its own UVs, so that a run writes no UV
    atlas cache beside it (the tree stays as it was up to the file under test)."""
    return {
        "vt": lambda m: np.random.default_rng(0).random((10, 2)),
        "ft": lambda m: (np.arange(3 * len(m["f"])) % 10).reshape(-1, 3),
    }


def _masks(masks: dict, flame_changes: dict | None = None):
    """``random_flame`` as ``{flame}`` and the pickle of ``masks`` as ``{masks}``."""

    def make(tmp, bundle):
        places = _flame_pickle(**(flame_changes or {}))(tmp, bundle)
        path = tmp / "FLAME_masks.pkl"
        path.write_bytes(pickle.dumps(masks, protocol=2))
        return {**places, "masks": path}

    return make


def _uv_npz(arrays: dict[str, np.ndarray], raw: dict[str, bytes] | None = None):
    """``random_flame`` as ``{flame}``, a UV ``.npz`` of ``arrays`` and ``raw`` members as ``{uv}``."""

    def make(tmp, bundle):
        return {
            **_flame_pickle()(tmp, bundle),
            "uv": _write_npz(tmp / "FLAME_texture.npz", arrays, raw),
        }

    return make


def _good_uv(faces: int = 320 + 2 * 80) -> dict[str, np.ndarray]:
    """vt, ft for ``random_flame``'s faces (a 320-face head and two 80-face eyeballs)."""
    return {
        "vt": np.random.default_rng(0).random((10, 2)),
        "ft": (np.arange(3 * faces) % 10).reshape(-1, 3),
    }


L = 5


def _good_embedding() -> dict[str, np.ndarray]:
    """An embedding of ``L`` landmarks on ``random_flame``'s head faces."""
    return {
        "lmk_face_idx": np.arange(L, dtype=np.int64) * 7,
        "lmk_b_coords": np.full((L, 3), 1 / 3),
        "landmark_indices": np.arange(L, dtype=np.int64),
    }


def _embedding(raw: dict[str, bytes] | None = None, zeros=None, **changes):
    """``random_flame`` with UVs as ``{flame}`` and an embedding ``.npz`` as ``{landmarks}``:
    ``_good_embedding`` with ``changes`` (None removes a member), ``raw`` and ``zeros`` members."""

    def make(tmp, bundle):
        arrays = {**_good_embedding(), **changes}
        arrays = {k: v for k, v in arrays.items() if v is not None}
        return {
            **_flame_pickle(**_uv_changes())(tmp, bundle),
            "landmarks": _write_npz(tmp / "embedding.npz", arrays, raw, zeros),
        }

    return make


def _text_files(**files: str):
    """Text files ``tmp/<path>`` (``name="path:text"``), each as ``{name}``."""

    def make(tmp, bundle):
        places = {"bundle": bundle}
        for name, spec in files.items():
            where, text = spec.split(":", 1)
            path = tmp / where
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            places[name] = path
        return places

    return make


def _uv_obj(text: str):
    def make(tmp, bundle):
        path = tmp / "head_template.obj"
        path.write_text(text)
        return {**_flame_pickle()(tmp, bundle), "uv": path}

    return make


EDIT = ["edit", "{bundle}", "a vampire", "--out", "{tmp}/edited", "--device", "cpu"]
#: protocol 2: ``_codecs.encode("abc", "..os")``
_CODECS_PICKLE = b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x04\x00\x00\x00..os\x86R."
_DEEP_JSON = "[" * 100_000
MASKS = TEMPLATE + ["--masks", "{masks}"]
UV = TEMPLATE + ["--uv", "{uv}"]
#: a run with the model's own UVs and a landmark embedding: refused when the embedding is read
LANDMARKS = GENERATE + ["--flame", "{flame}", "--landmarks", "{landmarks}", "--device", "cpu"]

CASES = [
    # -- FLAME files: sizes bounded before allocation, counts bounded, one clear line ----------------
    (
        "flame",
        "a pickle declaring shapedirs (246, 3, 300000) with no data",
        _flame_pickle(shapedirs=lambda m: _Declared((len(m["v_template"]), 3, 300_000))),
        TEMPLATE,
        "an array in a FLAME file has at most 200000000 elements",
    ),
    (
        "flame",
        "a pickle laying shapedirs over 8 bytes with zero strides",
        _flame_pickle(shapedirs=lambda m: _Strided((len(m["v_template"]), 3, 400))),
        TEMPLATE,
        "refusing to call numpy.ndarray directly",
    ),
    (
        "flame",
        "a pickle of shapedirs as one list repeated by reference",
        _flame_pickle(shapedirs=lambda m: [[[0.0] * 20_000] * 3] * len(m["v_template"])),
        TEMPLATE,
        "'shapedirs' is not a numeric array (ValueError: nested lists of more than 10000000 items",
    ),
    (
        "flame",
        "2000 components, 1700 of them expression",
        _components(2000, 300),
        TEMPLATE,
        "1700 expression components, more than the 300 a head model may have",
    ),
    (
        "flame",
        "1000 components, 900 of them identity",
        _components(1000, 900),
        TEMPLATE,
        "900 identity components, more than the 600 a head model may have",
    ),
    (
        "flame",
        "an .npz declaring v_template (10^12, 3)",
        _flame_npz(v_template=None, raw={"v_template.npy": _npy_header((10**12, 3))}),
        TEMPLATE,
        "'v_template' declares shape (1000000000000, 3) (3000000000000 elements), more than the 75000",
    ),
    (
        "flame",
        "an .npz whose shapedirs is not an .npy array",
        _flame_npz(shapedirs=None, raw={"shapedirs": b"\0" * 64}),
        TEMPLATE,
        "'shapedirs' is not a .npy array",
    ),
    (
        "flame",
        "a pickle with keys of mixed types",
        _flame_pickle(raw=pickle.dumps({1: 2, "a": 3})),
        TEMPLATE,
        "missing key 'v_template' (found: 'a', 1)",
    ),
    (
        "flame",
        "a pickle calling _codecs.encode('abc', '..os')",
        _flame_pickle(raw=_CODECS_PICKLE),
        TEMPLATE,
        "refusing _codecs.encode(str, '..os')",
    ),
    (
        "flame",
        "num_shape a word",
        _flame_npz(
            shapedirs=lambda m: m["shapedirs"][:, :, :20], num_shape=lambda m: np.array("ten")
        ),
        TEMPLATE,
        "'num_shape' must be one integer, found <U3 of shape ()",
    ),
    # -- FLAME_masks.pkl (--masks): every region indices or a full mask, named when it is not ------
    (
        "masks",
        "a region that is a dict",
        _masks({"face": {"a": 1}}),
        MASKS,
        "FLAME_masks.pkl: region 'face' holds object of shape (), expected vertex indices",
    ),
    (
        "masks",
        "a region that is None",
        _masks({"face": np.arange(5), "scalp": None}),
        MASKS,
        "FLAME_masks.pkl: region 'scalp' holds object of shape ()",
    ),
    (
        "masks",
        "a region that is a word",
        _masks({"face": "abc"}),
        MASKS,
        "FLAME_masks.pkl: region 'face' holds <U3 of shape (), expected vertex indices",
    ),
    (
        "masks",
        "a region of float indices with a NaN",
        _masks({"face": np.array([1.5, np.nan])}),
        MASKS,
        "FLAME_masks.pkl: region 'face' holds float64 of shape (2,), expected vertex indices (N,) as integers",
    ),
    (
        "masks",
        "a region indexing vertex 2^63 as uint64",
        _masks({"face": np.array([3, 2**63], np.uint64)}),
        MASKS,
        "FLAME_masks.pkl: region 'face' indexes vertex 9223372036854775808, but the model has 246 vertices",
    ),
    (
        "masks",
        "a boolean region of 10 values for 246 vertices",
        _masks({"face": np.ones(10, bool)}),
        MASKS,
        "FLAME_masks.pkl: region 'face' is a boolean mask of shape (10,), expected (246,)",
    ),
    (
        "masks",
        "ragged nested lists",
        _masks({"face": [[1, 2], [3]]}),
        MASKS,
        "FLAME_masks.pkl: region 'face' is not an array of vertex indices (ValueError",
    ),
    (
        "masks",
        "a region named by a number",
        _masks({1: np.arange(3), "face": np.arange(3)}),
        MASKS,
        "FLAME_masks.pkl: region names must be strings, found 1 (int)",
    ),
    (
        "masks",
        "300 regions",
        _masks({f"r{i}": np.arange(3) for i in range(300)}),
        MASKS,
        "FLAME_masks.pkl: 300 regions, more than the 256 a masks file may have",
    ),
    (
        "masks",
        "a region that is a dict, for generate",
        _masks({"face": {"a": 1}}),
        GENERATE + ["--flame", "{flame}", "--masks", "{masks}", "--device", "cpu"],
        "FLAME_masks.pkl: region 'face' holds object of shape ()",
    ),
    # -- UV .npz (--uv): only vt and ft read, each bounded from its header ---------------------------
    (
        "uv",
        "vt declaring (10^12, 2)",
        _uv_npz({"ft": _good_uv()["ft"]}, {"vt.npy": _npy_header((10**12, 2))}),
        UV,
        "FLAME_texture.npz: 'vt' declares shape (1000000000000, 2) (2000000000000 elements), more than the",
    ),
    (
        "uv",
        "vt stored as raw bytes, not .npy",
        _uv_npz({"ft": _good_uv()["ft"]}, {"vt": b"\0" * 160}),
        UV,
        "FLAME_texture.npz: 'vt' is not a .npy array",
    ),
    (
        "uv",
        "ft as words",
        _uv_npz({**_good_uv(), "ft": _good_uv()["ft"].astype("<U3")}),
        UV,
        "FLAME_texture.npz: 'ft' holds <U3, expected numbers",
    ),
    (
        "uv",
        "ft as fractions",
        _uv_npz({**_good_uv(), "ft": _good_uv()["ft"] + 0.5}),
        UV,
        "FLAME_texture.npz: 'ft' holds float64, expected integer indices into 'vt'",
    ),
    # -- landmark embedding .npz (--landmarks): the same -------------------------------------------
    (
        "landmarks",
        "lmk_face_idx declaring (10^12,)",
        _embedding(lmk_face_idx=None, raw={"lmk_face_idx.npy": _npy_header((10**12,), "<i8")}),
        LANDMARKS,
        "embedding.npz: 'lmk_face_idx' declares shape (1000000000000,) (1000000000000 elements), more than "
        "the 10000",
    ),
    (
        "landmarks",
        "lmk_b_coords stored as raw bytes, not .npy",
        _embedding(lmk_b_coords=None, raw={"lmk_b_coords": b"\0" * (L * 24)}),
        LANDMARKS,
        "embedding.npz: 'lmk_b_coords' is not a .npy array",
    ),
    (
        "landmarks",
        "lmk_face_idx as words",
        _embedding(lmk_face_idx=np.array(["0", "7", "14", "21", "28"])),
        LANDMARKS,
        "embedding.npz: 'lmk_face_idx' holds <U2, expected numbers",
    ),
    (
        "landmarks",
        "lmk_face_idx as fractions",
        _embedding(lmk_face_idx=np.arange(L) * 7 + 0.5),
        LANDMARKS,
        "embedding.npz: 'lmk_face_idx' holds float64, expected integer indices",
    ),
    # -- a model no avatar can be made of: refused before anything loads, not by the bundle writer ---
    (
        "flame",
        "no expression components, for generate",
        _flame_pickle(
            shapedirs=lambda m: m["shapedirs"][:, :, :20],
            num_shape=lambda m: np.array(20),
            **_uv_changes(),
        ),
        GENERATE + ["--flame", "{flame}", "--device", "cpu"],
        "flame.pkl: 0 expression components (all 20 of 'shapedirs' are identity): an avatar's rig needs 1 to 300",
    ),
    # -- JSON nested 100000 deep, wherever diffhead reads JSON: invalid JSON, not a RecursionError ----
    (
        "json",
        "--config nested 100000 deep",
        _config_file(_DEEP_JSON),
        GENERATE + ["--config", "{config}"],
        "config.json: nested too deeply",
    ),
    (
        "json",
        "a --set value nested 100000 deep",
        _nothing,
        GENERATE + ["--set", f"run.seed={_DEEP_JSON}"],
        "config: run.seed must be an integer, found '[[[[",
    ),
    (
        "json",
        "a prompts .json nested 100000 deep",
        _text_files(prompts=f"rows.json:{_DEEP_JSON}"),
        ["batch", "{prompts}", "--out", "{tmp}/batch", "--preset", "smoke"],
        "rows.json: not valid JSON (nested too deeply",
    ),
    (
        "json",
        "a batch manifest.json nested 100000 deep",
        _text_files(prompts="rows.txt:a zombie\n", manifest=f"batch/manifest.json:{_DEEP_JSON}"),
        ["batch", "{prompts}", "--out", "{tmp}/batch", "--preset", "smoke"],
        "manifest.json: not a readable batch manifest (nested too deeply",
    ),
    # (a manifest that is a list: tests/hostile/test_batch.py)
    (
        "json",
        "an evaluate --json target nested 100000 deep",
        _text_files(report=f"report.json:{_DEEP_JSON}"),
        ["evaluate", "{bundle}", "--clip", "{tmp}/no-clip", "--json", "{report}"],
        "report.json: exists and was not written by diffhead",
    ),
    # -- head_template.obj (--uv) ------------------------------------------------------------------
    (
        "uv",
        "an OBJ vertex with one coordinate",
        _uv_obj("v 1\nv 0 0 0\nvt 0 0\nf 1/1 2/1 2/1\n"),
        UV,
        "head_template.obj:1: cannot parse 'v 1'",
    ),
    # -- sequences ---------------------------------------------------------------------------------
    (
        "sequence",
        "pose stored as raw bytes, not .npy",
        _sequence_members({"pose": b"\0" * (T * 15 * 8)}, expression=np.zeros((T, E))),
        SEQUENCE,
        "'pose' is not a .npy array",
    ),
    (
        "sequence",
        "expression declared (6, 10^9)",
        _sequence_members({"expression.npy": _npy_header((T, 10**9))}),
        SEQUENCE,
        "'expression' declares shape (6, 1000000000) (6000000000 elements), more than the 100000000",
    ),
    # -- bundles -------------------------------------------------------------------------------------
    (
        "bundle",
        "avatar.npz declaring v_template (10^12, 3)",
        _rig_member({"v_template.npy": _npy_header((10**12, 3))}, drop=("v_template",)),
        RENDER,
        "'v_template' declares shape (1000000000000, 3) (3000000000000 elements), more than the 300000",
    ),
    (
        "bundle",
        "avatar.npz whose shapedirs is not an .npy array",
        _rig_member({"shapedirs": b"\0" * 64}, drop=("shapedirs",)),
        RENDER,
        "'shapedirs' is not a .npy array",
    ),
    (
        "bundle",
        "texture_latent.npy declaring (4, 10^6, 10^6)",
        _latent(_npy_header((4, 10**6, 10**6), "<f4")),
        RENDER,
        "'texture_latent' declares shape (4, 1000000, 1000000)",
    ),
    (
        "bundle",
        "avatar.json nested 100000 deep",
        _meta_text(_DEEP_JSON),
        RENDER,
        "avatar.json: not valid JSON (nested too deeply)",
    ),
    (
        "bundle",
        "a rig with zero expression components",
        _rig(shapedirs=lambda s: s[:, :, :0]),
        RENDER,
        "'shapedirs' has 0 expression components; a rig has 1 to 300",
    ),
    # -- torch files: refused without torch's advice to load them with weights_only=False -----------
    (
        "torch",
        "checkpoint.pt that calls os.system",
        _checkpoint_of({"config": {}, "iteration": _RunsCode()}),
        GENERATE + ["--resume"],
        "cannot be read as a checkpoint (refused: it holds posix.system, which is not a tensor",
    ),
    (
        "torch",
        "avatar_state.pt that calls os.system",
        _avatar_state({"format": "diffhead-avatar-state", "x": _RunsCode()}),
        EDIT,
        "not a readable avatar state (refused: it holds posix.system, which is not a tensor",
    ),
]


@pytest.mark.parametrize(
    "family, name, make, argv, fragment", CASES, ids=[f"{c[0]}: {c[1]}" for c in CASES]
)
def test_a_bad_file_is_one_clear_error_and_changes_nothing(
    tmp_path, smoke_bundle, capsys, family, name, make, argv, fragment
):
    places = make(tmp_path, smoke_bundle) or {}
    before = _tree(tmp_path)
    code = main([a.format(tmp=tmp_path, **places) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err[-3000:]
    errors = [line for line in err.splitlines() if line.startswith("diffhead: error:")]
    assert len(errors) == 1 and fragment in errors[0], err[-3000:]
    assert "Traceback" not in err and "weights_only" not in err
    assert _tree(tmp_path) == before


# -- members a format does not name: ignored, not loaded, not refused ------------------------------


def _read_sequence(path):
    from diffhead_formats.sequence import load_sequence

    seq = load_sequence(path)
    assert seq.expression.shape == (T, E) and seq.pose.shape == (T, 15)


def _read_rig(path):
    from diffhead_formats.bundle import read_bundle

    assert read_bundle(path).num_expression >= 1


def _read_flame(path):
    from optimizer.head.flame_file import read_head_file

    assert read_head_file(path).exprdirs.shape[2] == 100


def _read_embedding(path):
    from optimizer.landmarks.embedding import load_landmark_embedding
    from tests.flame_files import random_flame

    assert len(load_landmark_embedding(path, random_flame(num_components=1)["f"])) == L


def _embedding_with(raw=None, zeros=None):
    def make(tmp, bundle):
        return _embedding(raw, zeros)(tmp, bundle)["landmarks"]

    return make


def _sequence_with(raw=None, zeros=None):
    def make(tmp, bundle):
        return _write_npz(
            tmp / "seq.npz", {"expression": np.zeros((T, E)), "pose": np.zeros((T, 15))}, raw, zeros
        )

    return make


def _bundle_with(raw):
    def make(tmp, bundle):
        return _rig_member(raw)(tmp, bundle)["bundle"]

    return make


def _flame_with(raw):
    def make(tmp, bundle):
        return _flame_npz(raw)(tmp, bundle)["flame"]

    return make


#: ``(name, make(tmp, bundle) -> path, read(path), peak)``: ``read`` must succeed with at most
#: ``peak`` bytes allocated (tracemalloc, which numpy reports its arrays to)
EXTRAS = [
    (
        "a sequence with per-frame vertices of 100 M elements (a tracker's)",
        _sequence_with(zeros={"vertices": ((10_001, 10_000), "|u1")}),
        _read_sequence,
        1 << 20,
    ),
    (
        "a sequence with six extra (100000, 20) float64 arrays",
        _sequence_with(zeros={f"extra{i}": ((100_000, 20), "<f8") for i in range(6)}),
        _read_sequence,
        1 << 20,
    ),
    (
        "a sequence with an extra member declaring 10^12 elements",
        _sequence_with(raw={"translation.npy": _npy_header((10**12,))}),
        _read_sequence,
        1 << 20,
    ),
    (
        "avatar.npz with an extra member declaring 10^12 elements",
        _bundle_with({"extra.npy": _npy_header((10**12,))}),
        _read_rig,
        64 << 20,
    ),
    (
        "a FLAME .npz with an extra member declaring 10^12 elements",
        _flame_with({"J.npy": _npy_header((10**12, 3))}),
        _read_flame,
        64 << 20,
    ),
    (
        "a landmark embedding with an extra member declaring 10^12 elements",
        _embedding_with(raw={"lmk_names.npy": _npy_header((10**12,))}),
        _read_embedding,
        1 << 20,
    ),
    (
        "a landmark embedding with an extra 100 M element array",
        _embedding_with(zeros={"dense_weights": ((10_000, 10_000), "|u1")}),
        _read_embedding,
        1 << 20,
    ),
]


@pytest.mark.parametrize("name, make, read, peak", EXTRAS, ids=[e[0] for e in EXTRAS])
def test_members_a_format_does_not_name_are_not_read(
    tmp_path, smoke_bundle, name, make, read, peak
):
    path = make(tmp_path, smoke_bundle)
    tracemalloc.start()
    try:
        read(path)
        _, used = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert used < peak, f"{used / 2**20:.1f} MiB allocated"


# -- the same refusals, called directly -----------------------------------------------------------


def test_deep_json_in_avatar_json_is_a_bundle_error_naming_it(tmp_path, smoke_bundle):
    from diffhead_formats.bundle import BundleError, read_bundle

    out = _meta_text(_DEEP_JSON)(tmp_path, smoke_bundle)["bundle"]
    with pytest.raises(
        BundleError, match="avatar.json: not valid JSON \\(nested too deeply\\)"
    ) as info:
        read_bundle(out)
    assert str(info.value).startswith(str(out / "avatar.json"))


def test_an_array_a_pickle_declares_is_refused_before_it_is_allocated(tmp_path):
    """(246, 3, 300000) float64 is 1.8 GB: refused from the declared shape, with nothing of that
    size requested from the allocator."""
    from optimizer.head.safe_pickle import safe_load

    path = tmp_path / "declared.pkl"
    path.write_bytes(pickle.dumps({"shapedirs": _Declared((246, 3, 300_000))}, protocol=2))
    tracemalloc.start()
    try:
        with pytest.raises(
            ValueError, match=f"{path}: .*shape \\(246, 3, 300000\\).* at most 200000000 elements"
        ):
            safe_load(path)
        _, used = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert used < 1 << 20


def test_rig_and_head_limits_leave_room_for_what_the_product_makes(standin_path):
    """A head model at the reader's limits still makes a bundle within the bundle's (the template
    subdivides up to 4x), and the stand-in head and FLAME are well inside both."""
    from diffhead_formats import bundle
    from optimizer.head import flame_file
    from optimizer.head.flame_file import read_head_file

    assert (
        4 * flame_file.MAX_VERTICES <= bundle.MAX_VERTICES
        and 4 * flame_file.MAX_FACES <= bundle.MAX_FACES
    )
    assert flame_file.MAX_EXPRESSION_COMPONENTS <= bundle.MAX_EXPRESSION
    head = read_head_file(standin_path)
    assert 1 <= head.exprdirs.shape[2] <= flame_file.MAX_EXPRESSION_COMPONENTS
    assert 4 * head.num_vertices <= bundle.MAX_VERTICES and 4 * 5023 <= flame_file.MAX_VERTICES


# -- a model no avatar can be made of ------------------------------------------------------------

_NO_EXPRESSION = _flame_pickle(
    shapedirs=lambda m: m["shapedirs"][:, :, :20], num_shape=lambda m: np.array(20), **_uv_changes()
)


def test_a_model_without_expressions_makes_a_template_and_batch_rows_fail_unrun(
    tmp_path, offline_models, capsys
):
    """The FLAME reader accepts a model whose components are all identity (``template`` makes
    a template of it); every ``batch`` row with it fails in the row check, before its avatar
    starts, instead of after its run, when the bundle writer reads the bundle back."""
    flame = _NO_EXPRESSION(tmp_path, None)["flame"]
    assert main(["template", str(flame), "--out", str(tmp_path / "template.obj")]) == 0
    prompts = tmp_path / "rows.txt"
    prompts.write_text("a zombie\n")
    out = tmp_path / "out"
    code = main(
        [
            "batch",
            str(prompts),
            "--out",
            str(out),
            "--preset",
            "smoke",
            "--flame",
            str(flame),
            "--model",
            str(offline_models["sd"]),
            "--segmenter",
            "background",
            "--device",
            "cpu",
        ]
    )
    err = capsys.readouterr().err
    assert code == 1, err[-3000:]
    (row,) = json.loads((out / "manifest.json").read_text())["rows"]
    assert row["status"] == "failed" and row["attempts"] == 0, row
    assert f"{flame}: 0 expression components (all 20 of 'shapedirs' are identity)" in row["error"]
    assert sorted(os.listdir(out)) == ["manifest.json"]  # nothing of the avatar was started
    assert "Traceback" not in err


def test_a_progress_line_nested_too_deeply_is_not_an_event():
    """The Blender add-on and the batch read the optimiser's stdout a line at a time: a line that
    only looks like an event (a library's print) is skipped, however deep it nests."""
    from diffhead_formats.protocol import parse_event_line

    assert parse_event_line('{"event": ' + _DEEP_JSON) is None
    assert parse_event_line('{"event": "note", "message": "x"}') == {
        "event": "note",
        "message": "x",
    }
