"""``avatar_state.pt`` in a bundle, and ``diffhead edit`` continuing from it (tiny offline models,
smoke sizes, the stand-in head)."""

import hashlib
import json

import numpy as np
import pytest
import torch

from diffhead_formats.bundle import read_bundle
from optimizer.bundle.avatar_state import STATE_FILE, load_avatar_state, read_avatar_state
from optimizer.cli import main


def _digest(folder):
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def source(tmp_path_factory, offline_models, standin_path):
    out = tmp_path_factory.mktemp("edit") / "zombie"
    assert (
        main(
            [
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
        )
        == 0
    )
    return out


def _edit(source, out, *extra):
    return main(
        [
            "edit",
            str(source),
            "a zombie wearing a hat",
            "--out",
            str(out),
            "--iterations",
            "8",
            "--progress",
            "json",
            *extra,
        ]
    )


def test_a_bundle_keeps_its_avatar_state_and_it_is_the_trained_one(source):
    meta = json.loads((source / "avatar.json").read_text())
    assert meta["files"]["avatar_state"] == STATE_FILE
    state = read_avatar_state(source / STATE_FILE)
    latent = np.load(source / "texture_latent.npy")
    assert np.array_equal(state["parameters"]["texture"][0].numpy(), latent)  # the written texture
    read_bundle(source)  # the reader is unchanged by the extra file


@pytest.mark.parametrize("keep", [None, "geometry", "texture"])
def test_edit_continues_from_the_source_into_a_new_bundle_and_never_changes_the_source(
    source, tmp_path, keep
):
    before = _digest(source)
    out = tmp_path / f"edit-{keep}"
    assert _edit(source, out, *(["--keep", keep] if keep else [])) == 0
    assert _digest(source) == before
    a, b = read_bundle(source), read_bundle(out)
    assert b.prompt == "a zombie wearing a hat"
    assert b.meta["config"]["inputs"]["avatar_state"] == str(source / STATE_FILE)
    assert b.meta["counts"]["iterations"] == 8
    geometry_same = np.array_equal(a.rig["v_template"], b.rig["v_template"])
    texture_same = np.array_equal(a.texture_latent, b.texture_latent)
    if keep == "geometry":
        assert geometry_same and not texture_same
    elif keep == "texture":
        assert texture_same and not geometry_same
    else:
        assert not texture_same
    # started from the source, not from scratch: the texture moved a little from the source's
    change = np.abs(b.texture_latent - a.texture_latent).mean()
    scratch = np.abs(a.texture_latent).mean()
    assert change < 0.5 * scratch


def test_edit_refuses_what_it_cannot_continue(source, tmp_path, capsys):
    assert _edit(source, source) == 2
    assert "never changes its source" in capsys.readouterr().err
    import shutil

    old = tmp_path / "old"
    shutil.copytree(source, old)
    (old / STATE_FILE).unlink()
    assert _edit(old, tmp_path / "x") == 2
    assert "no avatar state" in capsys.readouterr().err
    (old / STATE_FILE).write_bytes(b"not a torch file")
    assert _edit(old, tmp_path / "x") == 2
    assert "not a readable avatar state" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_state_that_does_not_fit_the_avatar_is_refused_naming_the_parameter(source):
    state = read_avatar_state(source / STATE_FILE)
    model = torch.nn.Module()
    model.texture = torch.nn.Parameter(torch.zeros(1, 4, 8, 8))
    model.beta = torch.nn.Parameter(torch.zeros(3))
    small = {
        "format": state["format"],
        "version": 1,
        "parameters": {"texture": torch.zeros(1, 4, 4, 4), "beta": torch.zeros(3)},
    }
    with pytest.raises(
        ValueError, match="'texture' has shape \\(1, 4, 4, 4\\), this avatar's is \\(1, 4, 8, 8\\)"
    ):
        load_avatar_state(model, small, "s.pt")
    with pytest.raises(ValueError, match="missing"):
        load_avatar_state(model, {**small, "parameters": {"beta": torch.zeros(3)}}, "s.pt")
