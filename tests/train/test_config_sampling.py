import numpy as np
import pytest
import torch

from optimizer.train.config import PRESETS, build_config
from optimizer.train.sampling import ExpressionSampler, load_sequence
from optimizer.train.schedule import Schedule, ScheduleConfig


def test_presets_and_overrides():
    paper = build_config("a zombie", "paper")
    assert paper.schedule.iterations == 20000 and paper.guidance.guidance_scale == 100
    assert paper.optim.texture_lr == 8e-3 and paper.optim.geometry_lr == 1e-4
    assert (paper.loss.seg, paper.loss.offset, paper.loss.laplacian, paper.loss.prior) == (1000, 0.5, 5000, 5000)
    assert paper.render.render_size == 512 and paper.render.latent_size == 64 and paper.run.mask_views == 61
    fast = build_config("a zombie", "fast")
    assert fast.guidance.anneal == "linear" and fast.run.shading_encoder == "linear"
    c = build_config("x", "smoke", overrides=["render.fov=25", "guidance.negative_prompt=\"blurry\""])
    assert c.render.fov == 25 and c.guidance.negative_prompt == "blurry"
    assert c.to_dict()["render"]["fov"] == 25
    assert set(PRESETS) == {"paper", "fast", "smoke"}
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
    assert s.alpha(0, 0.3) == 0 and s.alpha(2000, 0.3) == 0.5 and s.alpha(5000, 0.5) == pytest.approx(0.8)


def test_sequence_files_and_tracker_layouts(tmp_path):
    T = 7
    np.savez(tmp_path / "flame.npz", expression=np.random.rand(T, 50), pose=np.random.rand(T, 15))
    seq = load_sequence(tmp_path / "flame.npz")
    assert seq.expression.shape == (T, 50) and seq.pose.shape == (T, 15)
    np.savez(tmp_path / "tracker.npz", exp=np.random.rand(T, 100), jaw_pose=np.ones((T, 3)), eyes_pose=2 * np.ones((T, 6)))
    seq = load_sequence(tmp_path / "tracker.npz")
    assert (seq.pose[:, 6:9] == 1).all() and (seq.pose[:, 9:] == 2).all() and (seq.pose[:, :6] == 0).all()
    np.savez(tmp_path / "bad.npz", pose=np.zeros((T, 15)))
    with pytest.raises(ValueError, match="bad.npz.*expression"):
        load_sequence(tmp_path / "bad.npz")
    sampler = ExpressionSampler(24, seq)
    expr, pose = sampler.sample(5, torch.Generator().manual_seed(0))
    assert expr.shape == (5, 24) and pose.shape == (5, 5, 3)  # longer sequences are cut to the model


def test_builtin_sampler_is_plausible():
    expr, pose = ExpressionSampler(24).sample(2000, torch.Generator().manual_seed(0))
    assert expr.shape == (2000, 24) and pose.shape == (2000, 5, 3)
    assert (pose[:, 0] == 0).all()  # no root rotation: the camera orbits instead
    assert pose[:, 2, 0].min() >= 0 and pose[:, 2, 0].max() <= 0.35  # jaw opens, not hyper-extends
    assert torch.equal(pose[:, 3], pose[:, 4])  # both eyes look the same way
    assert 0.1 < ((expr == 0).all(1)).float().mean() < 0.3  # some neutral frames
