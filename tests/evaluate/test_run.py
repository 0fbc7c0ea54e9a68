import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diffhead_formats.bundle import read_bundle
from optimizer.bundle.renders import BundleViews, noise_backgrounds
from optimizer.cli import main
from optimizer.evaluate.candidates import PREFIX, candidate_prompts
from optimizer.evaluate.run import EvaluateConfig, render_looks, sample_views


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
    assert {k: tuple(v.shape) for k, v in looks.items()} == {
        "color": (4, 3, 64, 64),
        "geo": (4, 3, 64, 64),
    }
    # over noise: the corner pixels differ between images and between looks
    corners = looks["color"][:, :, :4, :4]
    assert corners.std() > 0.2 and not torch.allclose(
        looks["color"][:, :, :4, :4], looks["geo"][:, :, :4, :4]
    )
    # the textureless look is grey where the head is
    centre = looks["geo"][:, :, 28:36, 28:36]
    assert torch.allclose(centre[:, 0], centre[:, 1]) and torch.allclose(centre[:, 1], centre[:, 2])


def _per_pixel_noise_statistics(pixels):
    """Mean and std per channel, and the largest |correlation| between horizontal and vertical
    neighbours and between channels, of ``(B, 3, H, W)`` images (NaN where masked out)."""

    def corr(a, b):
        keep = ~(torch.isnan(a) | torch.isnan(b))
        return float(torch.corrcoef(torch.stack([a[keep], b[keep]]))[0, 1])

    channels = [pixels[:, c] for c in range(3)]
    mean = [float(ch[~torch.isnan(ch)].mean()) for ch in channels]
    std = [float(ch[~torch.isnan(ch)].std()) for ch in channels]
    neighbours = max(
        max(abs(corr(ch[:, :, 1:], ch[:, :, :-1])), abs(corr(ch[:, 1:], ch[:, :-1])))
        for ch in channels
    )
    between = max(abs(corr(channels[i], channels[j])) for i, j in ((0, 1), (0, 2), (1, 2)))
    return mean, std, neighbours, between


def test_noise_backgrounds_are_per_pixel_uniform_rgb():
    bg = noise_backgrounds(4, 128, torch.Generator().manual_seed(0))
    assert bg.shape == (4, 3, 128, 128) and 0 <= float(bg.min()) and float(bg.max()) < 1
    mean, std, neighbours, between = _per_pixel_noise_statistics(bg)
    assert np.allclose(mean, 0.5, atol=0.005) and np.allclose(std, 12**-0.5, atol=0.003)  # U(0, 1)
    assert neighbours < 0.01 and between < 0.01  # independent per pixel and per channel
    assert not torch.equal(bg, noise_backgrounds(4, 128, torch.Generator().manual_seed(1)))


def test_both_looks_keep_the_noise_per_pixel_around_the_head(smoke_bundle, offline_models):
    """Outside the head the evaluation images are the RGB noise itself, the VAE-decoded Color
    look included (the VAE would blur it into 8-pixel blocks)."""
    from optimizer.guidance.sds import load_vae, vae_decode

    bundle = read_bundle(smoke_bundle)
    vae = load_vae(str(offline_models["sd"]))
    views_of = BundleViews(bundle, 96)
    views = sample_views(bundle.num_expression, 4, torch.Generator().manual_seed(0), 30.0)
    looks = render_looks(
        views_of,
        views,
        torch.Generator().manual_seed(1),
        batch=4,
        decode=lambda latents: vae_decode(vae, latents),
    )
    frags = views_of.renderer.rasterize(
        views_of.vertices(views), views_of.faces, views_of._camera(views_of.renderer, views)
    )
    # 2x supersampled and anti-aliased: an output pixel sees about 3 render pixels either way
    near = torch.nn.functional.max_pool2d(frags.mask[:, None].float(), 6, 2, 2)
    assert 0.05 < float(near.mean()) < 0.9 and (views_of.coverage(views)[near == 0] == 0).all()
    outside = (near == 0).expand(-1, 3, -1, -1)
    for look in ("color", "geo"):
        pixels = torch.where(outside, looks[look], torch.nan)
        mean, std, neighbours, between = _per_pixel_noise_statistics(pixels)
        assert np.allclose(mean, 0.5, atol=0.02) and np.allclose(std, 12**-0.5, atol=0.01), (
            look,
            mean,
            std,
        )
        assert neighbours < 0.05 and between < 0.05, (look, neighbours, between)
    # the two looks and the images have their own noise
    assert not torch.equal(looks["color"][outside], looks["geo"][outside])


def test_evaluate_command_on_the_tiny_clip(smoke_bundle, offline_models, tmp_path, capsys):
    clip = str(offline_models["clip"])
    code = main(
        [
            "evaluate",
            str(smoke_bundle),
            "--clip",
            clip,
            "--renders",
            "6",
            "--size",
            "64",
            "--model",
            str(offline_models["sd"]),  # the smoke bundle names the real SD 1.5
            "--json",
            str(tmp_path / "report.json"),
            "--markdown",
            str(tmp_path / "table.md"),
            "--device",
            "cpu",
        ]
    )
    assert code == 0
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["prefix"] == PREFIX and "a zombie" in report["candidates"]
    # the paper's candidates: 50 head prompts (the bundle's among them) and 277 gallery prompts
    assert report["num_candidates"] == 327 and report["candidates"] == candidate_prompts(
        ["a zombie"]
    )
    assert report["gallery"] == {
        "file": "optimizer/evaluate/data/dreamfusion_prompts.json",
        "seed": 0,
    }
    # the paper's look by default: the latent texture decoded by the VAE (the bundle's model)
    assert (
        report["config"]["texture"] == "decoded"
        and EvaluateConfig(clip_models=["x"]).texture == "decoded"
    )
    (row,) = report["rows"]
    assert row["prompt"] == "a zombie" and set(row["scores"]) == {clip}
    for look in ("color", "geo"):
        value = row["scores"][clip][look]
        assert 0 <= value <= 1 and abs(value * 6 - round(value * 6)) < 1e-6  # a share of 6 renders
    table = (tmp_path / "table.md").read_text()
    assert table in capsys.readouterr().out  # the command prints the table it wrote
    assert (
        table.splitlines()[0] == "| Avatar | clip Color | clip Geo | Average Color | Average Geo |"
    )
    assert table.splitlines()[2].startswith("| a zombie |")
    assert (
        "327 candidate prompts" in table and "Color: the latent texture decoded by the VAE" in table
    )


def test_evaluate_rejects_bad_input_before_loading_models(smoke_bundle, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nothing"), "--clip", "x/y"]) == 2
    assert "no such bundle folder" in capsys.readouterr().err
    assert main(["evaluate", str(smoke_bundle), "--clip", "x/y", "--renders", "0"]) == 2
    assert "renders must be positive" in capsys.readouterr().err


def test_evaluate_baked_color_needs_no_model(smoke_bundle, offline_models, tmp_path):
    code = main(
        [
            "evaluate",
            str(smoke_bundle),
            "--clip",
            str(offline_models["clip"]),
            "--renders",
            "2",
            "--size",
            "64",
            "--texture",
            "baked",
            "--model",
            str(tmp_path / "no-such-model"),
            "--markdown",
            str(tmp_path / "t.md"),
            "--device",
            "cpu",
        ]
    )
    assert code == 0
    assert "Color: the baked RGB texture" in (tmp_path / "t.md").read_text()


@pytest.mark.parametrize("flag, name", [("--json", "notes.json"), ("--markdown", "README.md")])
def test_evaluate_refuses_to_replace_a_report_it_did_not_write(tmp_path, capsys, flag, name):
    (tmp_path / name).write_text("the user's own text")
    # refused before anything loads: neither the bundle nor the CLIP model exists
    assert (
        main(["evaluate", str(tmp_path / "no-bundle"), "--clip", "x/y", flag, str(tmp_path / name)])
        == 2
    )
    assert (
        f"{flag} {tmp_path / name}: exists and was not written by diffhead"
        in capsys.readouterr().err
    )
    assert (tmp_path / name).read_text() == "the user's own text"


def test_write_report_replaces_its_own_reports_and_others_only_with_overwrite(tmp_path):
    from optimizer.evaluate.run import write_report
    from optimizer.outputs import OutputError

    report = {
        "metric": "CLIP R-Precision (R=1), test",
        "prefix": "a photo of ",
        "num_candidates": 2,
        "renders_per_bundle": 1,
        "config": {"texture": "baked"},
        "rows": [
            {
                "prompt": "a",
                "scores": {"m": {"color": 1.0, "geo": 0.0}},
                "average": {"color": 1.0, "geo": 0.0},
            }
        ],
        "mean": {
            "scores": {"m": {"color": 1.0, "geo": 0.0}},
            "average": {"color": 1.0, "geo": 0.0},
        },
    }
    j, md = tmp_path / "r.json", tmp_path / "r.md"
    write_report(report, str(j), str(md))
    write_report(report, str(j), str(md))  # its own: replaced
    md.write_text("# my notes\n")
    with pytest.raises(OutputError, match="not written by diffhead"):
        write_report(report, str(j), str(md))
    assert md.read_text() == "# my notes\n"
    write_report(report, str(j), str(md), overwrite=True)
    assert md.read_text().startswith("| Avatar |")


def test_candidates_replace_the_papers_prompts(smoke_bundle, offline_models, tmp_path):
    # a world's own candidate list (the toy world's CLIP knows no other words); the bundle's
    # own prompt is added, duplicates (case-insensitive) once
    listing = tmp_path / "candidates.txt"
    listing.write_text("a blue person\nA Zombie\n\na red person\na blue person\n")
    config = EvaluateConfig(
        clip_models=[str(offline_models["clip"])],
        renders=2,
        size=64,
        texture="baked",
        candidates=str(listing),
    )
    from optimizer.evaluate.run import evaluate

    report = evaluate([smoke_bundle], config, progress=False)
    assert report["candidates"] == ["a blue person", "A Zombie", "a red person"]
    assert report["num_candidates"] == 3 and report["gallery"] is None
    (row,) = report["rows"]
    assert row["prompt"] == "a zombie"  # found as "A Zombie"


def _world_like_model_folder(tmp_path, clip_folder) -> "Path":
    """A guidance model folder that names its CLIP and candidate prompts, as the world's does."""
    import shutil

    from optimizer.guidance.loading import EVALUATION_FILE

    folder = tmp_path / "world-like-sd"
    shutil.copytree(clip_folder, folder / "clip")
    (folder / "candidates.txt").write_text("a blue person\na zombie\na red person\n")
    (folder / EVALUATION_FILE).write_text(
        json.dumps({"clip": "clip", "candidates": "candidates.txt"})
    )
    return folder


def test_a_bundle_records_the_scoring_its_model_folder_names(offline_models, tmp_path):
    from optimizer.bundle.writer import _evaluation_of
    from optimizer.guidance.loading import EVALUATION_FILE, ModelLoadError, evaluation_hint
    from optimizer.toy_world.measure import candidates
    from optimizer.train.presets import TOY_WORLD_MODEL

    folder = _world_like_model_folder(tmp_path, offline_models["clip"])
    assert evaluation_hint(str(folder)) == {
        "clip": str((folder / "clip").resolve()),
        "candidates": str((folder / "candidates.txt").resolve()),
    }
    assert evaluation_hint(str(offline_models["sd"])) is None  # a folder that names none
    assert evaluation_hint("runwayml/stable-diffusion-v1-5") is None  # a hub id
    # the shipped world names its own CLIP and every colour combination's prompt
    world = evaluation_hint(str(TOY_WORLD_MODEL))
    assert world["clip"] == str((TOY_WORLD_MODEL / "clip").resolve())
    assert Path(world["candidates"]).read_text().splitlines() == candidates()
    # a hint naming a path outside its folder, or one not there, is refused by name; the
    # bundle writer then records nothing rather than losing the run
    (folder / EVALUATION_FILE).write_text(
        json.dumps({"clip": "../x", "candidates": "candidates.txt"})
    )
    with pytest.raises(ModelLoadError, match="'clip' must name a path inside"):
        evaluation_hint(str(folder))
    assert _evaluation_of(str(folder)) is None
    (folder / EVALUATION_FILE).write_text(json.dumps({"clip": "clip", "candidates": "gone.txt"}))
    with pytest.raises(ModelLoadError, match="gone.txt, which is not there"):
        evaluation_hint(str(folder))


def _bundle_recording(smoke_bundle, tmp_path, evaluation) -> Path:
    """A copy of the smoke bundle whose ``avatar.json`` records ``evaluation``."""
    import shutil

    copy = tmp_path / "recorded"
    shutil.copytree(smoke_bundle, copy)
    meta = json.loads((copy / "avatar.json").read_text())
    meta["evaluation"] = evaluation
    (copy / "avatar.json").write_text(json.dumps(meta))
    return copy


def test_evaluate_without_clip_uses_what_the_bundle_records(
    smoke_bundle, offline_models, tmp_path, capsys
):
    from optimizer.guidance.loading import evaluation_hint

    folder = _world_like_model_folder(tmp_path, offline_models["clip"])
    bundle = _bundle_recording(smoke_bundle, tmp_path, evaluation_hint(str(folder)))
    args = ["evaluate", str(bundle), "--renders", "2", "--size", "64", "--texture", "baked"]
    assert main([*args, "--json", str(tmp_path / "r.json"), "--device", "cpu"]) == 0
    err = capsys.readouterr().err
    assert f"with the CLIP the bundles record, {(folder / 'clip').resolve()}" in err
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["candidates"] == ["a blue person", "a zombie", "a red person"]
    assert list(report["mean"]["scores"]) == [str((folder / "clip").resolve())]
    # a bundle that records nothing: the line says to name --clip, before anything loads
    assert main(["evaluate", str(smoke_bundle), "--renders", "2"]) == 2
    assert "records no CLIP to score it with" in capsys.readouterr().err
    # a recorded CLIP that has since moved is named
    moved = _bundle_recording(
        smoke_bundle,
        tmp_path / "b",
        {"clip": str(tmp_path / "moved"), "candidates": str(folder / "candidates.txt")},
    )
    assert main(["evaluate", str(moved), "--renders", "2"]) == 2
    assert "is not there (moved since the avatar was made?)" in capsys.readouterr().err


def test_a_late_failure_keeps_what_evaluate_measured(
    smoke_bundle, offline_models, tmp_path, capsys
):
    from optimizer.evaluate import run as evaluate_run

    def failing_detector():
        def detect(images):  # the landmark step failing as a missing module made it fail
            raise ModuleNotFoundError("No module named 'rtree'")

        return detect, "MediaPipe face mesh"

    good, missing = str(offline_models["clip"]), str(tmp_path / "no-such-clip")
    config = EvaluateConfig(clip_models=[good, missing], renders=2, size=64, texture="baked")
    report = evaluate_run.evaluate(
        [smoke_bundle], config, progress=False, detector=failing_detector
    )
    assert len(report["failures"]) == 2
    assert "landmark alignment" in report["failures"][0] and "rtree" in report["failures"][0]
    assert report["failures"][1].startswith(f"CLIP {missing} failed")
    (row,) = report["rows"]
    assert set(row["scores"]) == {good} and list(report["mean"]["scores"]) == [good]
    assert "rtree" in row["landmark_alignment"]["note"]
    table = evaluate_run.markdown_table(report)
    assert (
        table.splitlines()[0] == "| Avatar | clip Color | clip Geo | Average Color | Average Geo |"
    )
    assert f"Not measured: CLIP {missing} failed" in table
    # through the command: the table is written, the failure named, the exit status 1
    code = main(
        [
            "evaluate",
            str(smoke_bundle),
            "--clip",
            good,
            "--clip",
            missing,
            "--renders",
            "2",
            "--size",
            "64",
            "--texture",
            "baked",
            "--markdown",
            str(tmp_path / "t.md"),
            "--device",
            "cpu",
        ]
    )
    assert code == 1
    assert f"diffhead evaluate: CLIP {missing} failed" in capsys.readouterr().err
    assert (tmp_path / "t.md").read_text().startswith("| Avatar | clip Color")
