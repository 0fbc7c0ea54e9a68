import re
from pathlib import Path

import numpy as np
import pytest
import torch

from optimizer.train.config import PRESETS, build_config, scaled_schedule
from optimizer.train.sampling import (
    ExpressionPrior,
    ExpressionSampler,
    expression_std,
    load_sequence,
)
from optimizer.train.schedule import Schedule, ScheduleConfig


def test_presets_and_overrides():
    paper = build_config("a zombie", "paper")
    assert paper.schedule.iterations == 20000 and paper.guidance.guidance_scale == 100
    assert paper.optim.texture_lr == 8e-3 and paper.optim.geometry_lr == 1e-4
    assert (paper.loss.seg, paper.loss.offset, paper.loss.laplacian, paper.loss.prior) == (
        1000,
        0.5,
        5000,
        5000,
    )
    assert (
        paper.render.render_size == 512
        and paper.render.latent_size == 64
        and paper.run.mask_views == 61
    )
    fast = build_config("a zombie", "fast")
    assert fast.guidance.anneal == "linear" and fast.run.shading_encoder == "linear"
    c = build_config("x", "smoke", overrides=["render.fov=25", 'guidance.negative_prompt="blurry"'])
    assert c.render.fov == 25 and c.guidance.negative_prompt == "blurry"
    assert c.to_dict()["render"]["fov"] == 25
    assert set(PRESETS) == {"paper", "fast", "quality", "toy", "smoke"}
    toy = build_config("a blue person wearing a hat", "toy")
    # the paper's schedule proportions at 400 iterations, the world's sizes and models
    assert (
        toy.schedule.iterations,
        toy.schedule.texture_warmup,
        toy.schedule.dual_block,
        toy.schedule.texture_block,
        toy.schedule.mask_every,
        toy.schedule.alpha_ramp,
    ) == (400, 120, 80, 40, 40, 80)
    assert scaled_schedule("paper", 400) == {
        k: getattr(toy.schedule, k) for k in scaled_schedule("paper", 400)
    }
    assert (toy.render.render_size, toy.render.latent_size, toy.avatar.texture_size) == (
        128,
        16,
        128,
    )
    assert (
        toy.segment.kind == "unet"
        and Path(toy.segment.model) == Path(toy.guidance.model) / "segmenter"
        and toy.guidance.method == "sds"
        and toy.optim == paper.optim
    )
    assert (Path(toy.guidance.model) / "model_index.json").is_file()
    with pytest.raises(ValueError, match="render.nope"):
        build_config("x", overrides=["render.nope=1"])
    with pytest.raises(ValueError, match="unknown preset"):
        build_config("x", "slow")
    with pytest.raises(ValueError, match="must be a multiple"):
        build_config("x", overrides={"render.latent_size": 48})


def test_the_papers_schedule():
    s = Schedule(ScheduleConfig())
    phases = [s.phase(i) for i in range(20000)]
    assert phases[:6000] == ["texture"] * 6000
    assert phases[6000:10000] == ["dual"] * 4000 and phases[10000:12000] == ["texture"] * 2000
    assert phases[12000:16000] == ["dual"] * 4000 and phases[16000:18000] == ["texture"] * 2000
    assert phases[18000:20000] == ["dual"] * 2000
    refreshes = [i for i in range(20000) if s.refresh_masks(i)]
    assert refreshes == [6000, 8000, 12000, 14000, 18000]  # every 2,000 geometry iterations
    assert (
        s.alpha(0, 0.3) == 0
        and s.alpha(2000, 0.3) == 0.5
        and s.alpha(5000, 0.5) == pytest.approx(0.8)
    )


def test_sequence_files_and_tracker_layouts(tmp_path):
    T = 7
    np.savez(tmp_path / "flame.npz", expression=np.random.rand(T, 50), pose=np.random.rand(T, 15))
    seq = load_sequence(tmp_path / "flame.npz")
    assert seq.expression.shape == (T, 50) and seq.pose.shape == (T, 15)
    np.savez(
        tmp_path / "tracker.npz",
        exp=np.random.rand(T, 100),
        jaw_pose=np.ones((T, 3)),
        eyes_pose=2 * np.ones((T, 6)),
    )
    seq = load_sequence(tmp_path / "tracker.npz")
    assert (
        (seq.pose[:, 6:9] == 1).all()
        and (seq.pose[:, 9:] == 2).all()
        and (seq.pose[:, :6] == 0).all()
    )
    np.savez(tmp_path / "bad.npz", pose=np.zeros((T, 15)))
    with pytest.raises(ValueError, match="bad.npz.*expression"):
        load_sequence(tmp_path / "bad.npz")
    sampler = ExpressionSampler(24, seq)
    expr, pose = sampler.sample(5, torch.Generator().manual_seed(0))
    assert expr.shape == (5, 24) and pose.shape == (
        5,
        5,
        3,
    )  # longer sequences are cut to the model


def _prior_draws(E=100, n=20000, seed=0):
    return ExpressionSampler(E).sample(n, torch.Generator().manual_seed(seed))


def test_builtin_prior_is_talking_like():
    """The default sampler's statistics on 20,000 draws (numbers in sampling.py's docstring)."""
    expr, pose = _prior_draws()
    assert expr.shape == (20000, 100) and pose.shape == (20000, 5, 3)
    assert (pose[:, 0] == 0).all()  # no root rotation: the camera orbits instead
    assert (
        torch.equal(pose[:, 3], pose[:, 4]) and (pose[:, 3:, 2] == 0).all()
    )  # one shared gaze, no roll
    opening = np.degrees(pose[:, 2, 0].numpy())
    assert opening.min() >= 0  # +x opens the mouth; the jaw never closes past the rest pose
    assert 0.78 < (opening < 5).mean() < 0.84  # mostly near closed (80.8 % measured)
    p95, p99 = np.percentile(opening, [95, 99])
    assert 12.0 < p95 < 14.0 and 16.5 < p99 < 19.5 and 19.0 < opening.max() <= 20.0 + 1e-4
    energy = (expr.double() ** 2).sum(0)
    assert (
        float(energy[:10].sum() / energy.sum()) > 0.85
    )  # energy in the leading components (90.0 %)
    neutral = (expr == 0).all(1) & (pose == 0).flatten(1).all(1)
    assert 0.09 < float(neutral.float().mean()) < 0.11
    moving = ~neutral
    neck = np.degrees(pose[moving, 1].numpy()).std(0)
    gaze = np.degrees(pose[moving, 3, :2].numpy()).std(0)
    side = np.degrees(pose[moving, 2, 1:].numpy()).std(0)
    assert (
        np.allclose(neck, 3.0, rtol=0.04)
        and np.allclose(gaze, 4.0, rtol=0.04)
        and np.allclose(side, 1.0, rtol=0.04)
    )


def test_builtin_prior_matches_its_distributions():
    """Against scipy's distributions: the jaw opening's CDF (mixture of two half-normals, the
    open one truncated) and the per-component expression std."""
    from scipy import stats

    prior = ExpressionPrior()
    expr, pose = _prior_draws()
    moving = ~((expr == 0).all(1))
    opening = np.sort(np.degrees(pose[moving, 2, 0].numpy()))
    closed = stats.halfnorm(scale=prior.jaw_closed_std)
    b = prior.jaw_max / prior.jaw_open_std
    wide = stats.truncnorm(-b, b, scale=prior.jaw_open_std)  # |.| of a symmetric truncation

    def cdf(x):
        return prior.jaw_closed * closed.cdf(x) + (1 - prior.jaw_closed) * (2 * wide.cdf(x) - 1)

    empirical = np.arange(1, len(opening) + 1) / len(opening)
    assert np.abs(empirical - cdf(opening)).max() < 0.015  # Kolmogorov-Smirnov distance
    std = expr[moving].double().std(0).numpy()
    expected = prior.expression_scale * np.exp(-np.arange(100) / prior.expression_decay)
    assert np.allclose(std, expected, rtol=0.04)
    assert np.allclose(expression_std(100, prior).numpy(), expected, rtol=1e-6)
    # the prior's numbers are the sampler's: a wider prior widens the draws
    _, wider = ExpressionSampler(10, prior=ExpressionPrior(jaw_closed=0.0, neck_std=6.0)).sample(
        20000, torch.Generator().manual_seed(0)
    )
    assert (
        np.degrees(wider[:, 1].std().item()) > 5.5
        and (np.degrees(wider[:, 2, 0].numpy()) < 5).mean() < 0.5
    )


def test_samplers_are_deterministic_and_the_sequence_path_reads_frames(tmp_path):
    a = _prior_draws(24, 500, seed=3)
    b = _prior_draws(24, 500, seed=3)
    c = _prior_draws(24, 500, seed=4)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and not torch.equal(a[0], c[0])
    # the sequence path: whole tracked frames, uniformly drawn by index, cut or zero-padded to E
    rng = np.random.default_rng(0)
    T = 9
    np.savez(
        tmp_path / "seq.npz", expression=rng.normal(size=(T, 6)), pose=rng.normal(size=(T, 15))
    )
    seq = load_sequence(tmp_path / "seq.npz")
    expr, pose = ExpressionSampler(8, seq).sample(300, torch.Generator().manual_seed(5))
    idx = torch.randint(T, (300,), generator=torch.Generator().manual_seed(5)).numpy()
    assert np.array_equal(expr[:, :6].numpy(), seq.expression[idx]) and (expr[:, 6:] == 0).all()
    assert np.array_equal(pose.reshape(300, 15).numpy(), seq.pose[idx])
    assert len(np.unique(idx)) == T


def test_vhap_tracking_file_loads_as_a_sequence(tmp_path):
    """The keys and shapes VHAP's FlameTracker.save_result writes (tracked_flame_params_<epoch>.npz)."""
    rng = np.random.default_rng(0)
    T = 5
    arrays = {
        "rotation": rng.normal(size=(T, 3)),
        "translation": rng.normal(size=(T, 3)),
        "neck_pose": rng.normal(size=(T, 3)),
        "jaw_pose": rng.normal(size=(T, 3)),
        "eyes_pose": rng.normal(size=(T, 6)),
        "shape": rng.normal(size=300),
        "expr": rng.normal(size=(T, 100)),
        "timestep_id": np.array([f"{t:05d}" for t in range(T)]),
        "n_processed_frames": np.array(T),
        "focal_length": np.array([1.5]),
        "image_size": np.array([512, 512]),
    }
    np.savez(tmp_path / "tracked_flame_params_30.npz", **arrays)
    seq = load_sequence(tmp_path / "tracked_flame_params_30.npz")
    assert np.allclose(seq.expression, arrays["expr"])
    expected = np.concatenate(
        [arrays[k] for k in ("rotation", "neck_pose", "jaw_pose", "eyes_pose")], 1
    )
    assert np.allclose(seq.pose, expected)


# -- issue 19: the paper preset unchanged; the quality preset; full-circle views -----------------


def test_the_paper_preset_is_what_it_was_before_issue_19():
    """Every setting of ``paper`` as main 9ae645f saved it (its ``to_dict``, recorded in
    tests/train/data), and each key added since at the value every earlier run had
    (``checkpoint.ADDED_SETTINGS``, which an old checkpoint resumes with)."""
    import json
    from pathlib import Path

    from optimizer.train.checkpoint import ADDED_SETTINGS

    before = json.loads(
        (Path(__file__).parent / "data" / "paper_config_main_9ae645f.json").read_text()
    )
    now = build_config("a zombie", "paper").to_dict()
    for section, values in before.items():
        if not isinstance(values, dict):
            assert now[section] == values, section
            continue
        for key, value in values.items():
            assert now[section][key] == value, (
                f"{section}.{key}: {now[section][key]!r}, was {value!r}"
            )
    added = {
        f"{s}.{k}": v
        for s, values in now.items()
        if isinstance(values, dict)
        for k, v in values.items()
        if k not in before.get(s, {})
    }
    # issue 26 changed, on purpose, how the paper's masks are chosen (the paper's rule: SAM's
    # candidates for the centre point alone, and a background guard); earlier runs had the rest
    chosen_since = {"segment.prompt": "point", "segment.max_background_fraction": 0.2}
    # and the masks' one known background (it was a random colour per view and refresh)
    chosen_since["run.mask_background"] = [0.5, 0.5, 0.5]
    assert added == {
        k: chosen_since.get(k, v)
        for k, v in ADDED_SETTINGS.items()
        if k.split(".")[1] in now[k.split(".")[0]]
    }
    assert {"guidance.method", "guidance.perp_neg", "run.azimuth_mode", "run.view_prompts"} <= set(
        added
    )
    assert set(now) == set(before)


def test_the_quality_preset():
    q = build_config("a zombie", "quality")
    assert (
        q.guidance.method == "nfsd" and q.guidance.guidance_scale == 7.5
    )  # NFSD's nominal scale, not CFG 100
    assert q.guidance.weighting == "dreamfusion" and q.guidance.anneal == "linear"
    assert q.run.azimuth_mode == "full" and q.run.view_prompts
    assert q.schedule.iterations == 20000 and q.render.render_size == 512  # the paper's otherwise
    assert (
        build_config(
            "a zombie", "quality", overrides={"guidance.guidance_scale": 5.0}
        ).guidance.guidance_scale
        == 5.0
    )
    assert (
        build_config(
            "a zombie", "quality", overrides={"guidance.method": "csd"}
        ).guidance.guidance_scale
        == 1.0
    )
    assert (
        build_config(
            "a zombie", "paper", overrides={"guidance.method": "nfsd"}
        ).guidance.guidance_scale
        == 7.5
    )


def test_view_settings_are_validated():
    with pytest.raises(ValueError, match="run.azimuth_mode must be 'range'"):
        build_config("x", overrides={"run.azimuth_mode": "around"})
    with pytest.raises(ValueError, match="run.front_share must be in"):
        build_config("x", overrides={"run.azimuth_mode": "full", "run.front_share": 1.5})
    with pytest.raises(ValueError, match=r"must lie in \[-180, 180\]"):
        build_config("x", overrides={"run.azimuth_mode": "full", "run.azimuth_range": [-200, 30]})
    with pytest.raises(ValueError, match="guidance.method must be one of"):
        build_config("x", overrides={"guidance.method": "SDS"})
    with pytest.raises(ValueError, match="run.view_prompts must be true or false"):
        build_config("x", overrides={"run.view_prompts": "yes"})


def test_full_circle_azimuths_weight_the_front():
    from optimizer.train.sampling import mask_azimuths, sample_azimuths

    g = torch.Generator().manual_seed(0)
    paper = sample_azimuths(5, "range", (-30.0, 30.0), 0.5, g)
    assert torch.equal(
        paper, -30 + 60 * torch.rand(5, generator=torch.Generator().manual_seed(0))
    )  # as main drew
    a = sample_azimuths(40000, "full", (-30.0, 30.0), 0.5, torch.Generator().manual_seed(1))
    assert a.min() >= -180 and a.max() < 180
    front, back = float((a.abs() <= 30).float().mean()), float((a.abs() > 135).float().mean())
    # half from the front range, half uniform on the circle: 0.5 + 0.5 * 60 / 360 and 0.5 * 90 / 360
    assert front == pytest.approx(0.5 + 0.5 / 6, abs=0.01) and back == pytest.approx(
        0.125, abs=0.01
    )
    assert float((a.abs() < 1).float().mean()) > 5 * float(
        ((a - 90).abs() < 1).float().mean()
    )  # the front weighted
    assert mask_azimuths("range", (-30.0, 30.0), 61) == [float(x) for x in range(-30, 31)]
    full = mask_azimuths("full", (-30.0, 30.0), 8)
    assert full == [-180.0, -135.0, -90.0, -45.0, 0.0, 45.0, 90.0, 135.0]


def test_view_dependent_prompt_suffixes():
    from optimizer.guidance.prompts import view_prompts, view_suffix

    assert [view_suffix(a) for a in (0, 44.9, -44.9, 45, -90, 135, 135.1, 180, -170, 190, 400)] == [
        ", front view",
        ", front view",
        ", front view",
        ", side view",
        ", side view",
        ", side view",
        ", back view",
        ", back view",
        ", back view",
        ", back view",
        ", front view",
    ]
    assert view_prompts("a zombie", torch.tensor([10.0, 100.0, -160.0])) == [
        "a zombie, front view",
        "a zombie, side view",
        "a zombie, back view",
    ]


def test_perp_neg_weights_and_its_requirement():
    from optimizer.guidance.prompts import perp_neg_weights

    w = perp_neg_weights(torch.tensor([0.0, 45.0, 90.0, -90.0, 135.0, 180.0, -170.0, 30.0]), 2.0)
    assert torch.allclose(w, torch.tensor([0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.0]))
    with pytest.raises(ValueError, match="guidance.perp_neg .* needs run.view_prompts"):
        build_config("x", overrides={"guidance.perp_neg": 1.0})
    with pytest.raises(ValueError, match="guidance.perp_neg must not be negative"):
        build_config("x", overrides={"guidance.perp_neg": -1.0, "run.view_prompts": True})
    assert (
        build_config("x", "quality", overrides={"guidance.perp_neg": 1.0}).guidance.perp_neg == 1.0
    )


def test_the_prior_form_is_a_setting_that_old_checkpoints_resume_with():
    """``loss.prior_form`` (issue 26): "norm" (the default, every preset's, every earlier run's) or
    "squared"; anything else is one line naming the key and both choices; a checkpoint without
    the key ran with "norm" (``ADDED_SETTINGS``), so it resumes, and "squared" is named."""
    from optimizer.train.checkpoint import ADDED_SETTINGS, changed_settings

    for preset in PRESETS:
        assert build_config("a zombie", preset).loss.prior_form == "norm"
    assert (
        build_config("a zombie", "smoke", overrides={"loss.prior_form": "squared"}).loss.prior_form
        == "squared"
    )
    with pytest.raises(
        ValueError, match=r"^loss.prior_form must be 'norm' or 'squared', got 'cubic'$"
    ):
        build_config("a zombie", "smoke", overrides={"loss.prior_form": "cubic"})
    assert ADDED_SETTINGS["loss.prior_form"] == "norm"
    now = build_config("a zombie", "smoke").to_dict()
    old = {**now, "loss": {k: v for k, v in now["loss"].items() if k != "prior_form"}}
    assert changed_settings(old, now) == []
    squared = build_config("a zombie", "smoke", overrides={"loss.prior_form": "squared"}).to_dict()
    assert changed_settings(old, squared) == ["loss.prior_form: checkpoint 'norm', now 'squared'"]


def test_a_mistyped_key_gets_the_nearest_known_one(tmp_path):
    """Issue 28 #10: an unknown key names the one it is likely to be, in its section or another."""
    for override, suggestion in (
        ({"render.silhouete_size": 64}, "did you mean render.silhouette_size?"),
        ({"run.iteratons": 5}, "did you mean schedule.iterations?"),
    ):
        with pytest.raises(ValueError, match=re.escape(suggestion)):
            build_config("a zombie", "smoke", overrides=override)
    with pytest.raises(ValueError) as info:
        build_config("a zombie", "smoke", overrides={"run.zzzz": 1})
    assert "did you mean" not in str(info.value) and "run.zzzz" in str(info.value)
