import json

import numpy as np
import torch

from optimizer.bundle import read_bundle
from optimizer.bundle.views import BundleViews, noise_backgrounds
from optimizer.cli import main
from optimizer.evaluate.prompts import PREFIX
from optimizer.evaluate.run import render_looks, sample_views


def test_evaluation_renders_follow_the_protocol(smoke_bundle):
    bundle = read_bundle(smoke_bundle)
    g = torch.Generator().manual_seed(0)
    views = sample_views(bundle.num_expression, 64, g, 30.0)
    azimuths = np.array([v.azimuth for v in views])
    assert azimuths.min() >= -30 and azimuths.max() <= 30 and azimuths.std() > 10
    assert all(v.elevation == 0 for v in views)
    moving = [v for v in views if np.abs(v.expression).max() > 0]
    assert 0.6 * len(views) < len(moving) < len(views)  # the sampler's neutral share is 0.1
    looks = render_looks(BundleViews(bundle, 64), views[:4], g, batch=2)
    assert {k: tuple(v.shape) for k, v in looks.items()} == {"color": (4, 3, 64, 64), "geo": (4, 3, 64, 64)}
    # over noise: the corner pixels differ between images and between looks
    corners = looks["color"][:, :, :4, :4]
    assert corners.std() > 0.2 and not torch.allclose(looks["color"][:, :, :4, :4], looks["geo"][:, :, :4, :4])
    # the textureless look is grey where the head is
    centre = looks["geo"][:, :, 28:36, 28:36]
    assert torch.allclose(centre[:, 0], centre[:, 1]) and torch.allclose(centre[:, 1], centre[:, 2])


def test_noise_backgrounds_are_per_pixel_uniform():
    bg = noise_backgrounds(2, 32, torch.Generator().manual_seed(0))
    assert bg.shape == (2, 3, 32, 32) and 0.45 < float(bg.mean()) < 0.55 and float(bg.std()) > 0.25


def test_evaluate_command_on_the_tiny_clip(smoke_bundle, offline_models, tmp_path, capsys):
    clip = str(offline_models["clip"])
    code = main(["evaluate", str(smoke_bundle), "--clip", clip, "--renders", "6", "--size", "64",
                 "--json", str(tmp_path / "report.json"), "--markdown", str(tmp_path / "table.md"), "--device", "cpu"])
    assert code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["prefix"] == PREFIX and "a zombie" in report["candidates"] and report["num_candidates"] >= 138
    (row,) = report["rows"]
    assert row["prompt"] == "a zombie" and set(row["scores"]) == {clip}
    for look in ("color", "geo"):
        value = row["scores"][clip][look]
        assert 0 <= value <= 1 and abs(value * 6 - round(value * 6)) < 1e-6  # a share of 6 renders
    table = (tmp_path / "table.md").read_text()
    assert table in capsys.readouterr().out  # the command prints the table it wrote
    assert table.splitlines()[0] == "| Avatar | clip Color | clip Geo | Average Color | Average Geo |"
    assert table.splitlines()[2].startswith("| a zombie |")


def test_evaluate_rejects_bad_input_before_loading_models(smoke_bundle, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nothing"), "--clip", "x/y"]) == 2
    assert "no such bundle folder" in capsys.readouterr().err
    assert main(["evaluate", str(smoke_bundle), "--clip", "x/y", "--renders", "0"]) == 2
    assert "renders must be positive" in capsys.readouterr().err


def test_evaluate_decoded_color_goes_through_the_vae(smoke_bundle, offline_models, tmp_path):
    code = main(["evaluate", str(smoke_bundle), "--clip", str(offline_models["clip"]), "--renders", "2", "--size", "64",
                 "--texture", "decoded", "--model", str(offline_models["sd"]), "--markdown", str(tmp_path / "t.md"),
                 "--device", "cpu"])
    assert code == 0
    assert "Color: the latent texture decoded by the VAE" in (tmp_path / "t.md").read_text()
