import json
import os

import numpy as np
import pytest

from diffhead_formats.bundle import RIG_KEYS, BundleError, latent_to_rgb, read_bundle
from optimizer.bundle.writer import write_bundle
from tests.flame_files import random_bundle_rig


def _rig():
    return random_bundle_rig(num_components=12)


def _write(folder, **kw):
    args = dict(
        meta={"prompt": "a zombie"},
        rig=_rig(),
        texture_rgb=np.zeros((8, 8, 3), np.uint8),
        texture_latent=np.zeros((4, 8, 8), np.float32),
        previews={"final": np.zeros((4, 4, 3), np.uint8)},
    )
    args.update(kw)
    return write_bundle(folder, **args)


def test_round_trip_and_articulation(tmp_path):
    folder = _write(tmp_path / "b")
    b = read_bundle(folder)
    assert (
        b.prompt == "a zombie" and b.meta["format"] == "diffhead-avatar" and b.meta["version"] == 1
    )
    assert set(b.rig) == set(RIG_KEYS) and b.texture_latent.shape == (4, 8, 8)
    assert (folder / "previews" / "final.png").is_file()
    np.testing.assert_allclose(b.vertices(), b.rig["v_template"], atol=1e-6)
    assert b.vertices(np.zeros((3, 2)), np.zeros((3, 5, 3))).shape == (
        3,
        len(b.rig["v_template"]),
        3,
    )
    assert oct(folder.stat().st_mode & 0o777) == "0o755"


def test_atomic_replace_under_an_injected_failure(tmp_path, monkeypatch):
    folder = _write(tmp_path / "b", meta={"prompt": "first"})
    before = {p.name: p.read_bytes() for p in folder.rglob("*") if p.is_file()}

    def boom(*args, **kwargs):
        raise OSError("disk full (injected)")

    monkeypatch.setattr(np, "save", boom)  # fails half-way: after avatar.npz, at texture_latent.npy
    with pytest.raises(OSError, match="injected"):
        _write(tmp_path / "b", meta={"prompt": "second"})
    after = {p.name: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    assert after == before and read_bundle(folder).prompt == "first"
    assert sorted(os.listdir(tmp_path)) == ["b"]  # no temporary folders left behind


def test_refuses_non_finite_and_reports_bad_bundles(tmp_path):
    rig = _rig()
    rig["v_template"][0, 0] = np.nan
    with pytest.raises(BundleError, match="v_template.*NaN"):
        _write(tmp_path / "nan", rig=rig)
    assert not (tmp_path / "nan").exists()
    with pytest.raises(BundleError, match="non-finite latent"):
        _write(tmp_path / "nan2", texture_latent=np.full((4, 8, 8), np.inf, np.float32))
    folder = _write(tmp_path / "ok")
    meta = json.loads((folder / "avatar.json").read_text())
    meta["version"] = 99
    (folder / "avatar.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="version 99 is not supported"):
        read_bundle(folder)
    with pytest.raises(BundleError, match="no avatar.json"):
        read_bundle(tmp_path)
    folder = _write(tmp_path / "cut")
    (folder / "avatar.npz").write_bytes(b"PK\x03\x04truncated")
    with pytest.raises(BundleError, match="avatar.npz"):
        read_bundle(folder)


def test_latent_to_rgb_matches_the_torch_map():
    import torch

    from optimizer.guidance.latent import latents_to_rgb_linear

    latent = np.random.default_rng(0).normal(size=(4, 6, 5)).astype(np.float32)
    ours = latent_to_rgb(latent)
    ref = (
        latents_to_rgb_linear(torch.as_tensor(latent)[None])[0].permute(1, 2, 0).numpy() * 255 + 0.5
    ).astype(np.uint8)
    assert np.abs(ours.astype(int) - ref.astype(int)).max() <= 1


def test_an_empty_folder_is_used_and_a_foreign_one_refused(tmp_path):
    from optimizer.outputs import OutputError

    (tmp_path / "empty").mkdir()
    assert read_bundle(_write(tmp_path / "empty")).prompt == "a zombie"
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.txt").write_text("thesis")
    with pytest.raises(OutputError, match=r"not a diffhead bundle \(holds thesis.txt\)"):
        _write(tmp_path / "mine")
    assert os.listdir(tmp_path / "mine") == ["thesis.txt"] and sorted(os.listdir(tmp_path)) == [
        "empty",
        "mine",
    ]
