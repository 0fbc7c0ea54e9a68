import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from diffhead_formats.bundle import load_avatar, read_bundle
from optimizer.train.loop import RunInterrupted, Trainer
from tests.train.helpers import smoke_config


def test_cli_smoke_run_writes_a_valid_bundle(tmp_path, offline_models):
    out = tmp_path / "zombie"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "optimizer",
            "generate",
            "a zombie",
            "--out",
            str(out),
            "--preset",
            "smoke",
            "--model",
            str(offline_models["sd"]),
            "--segmenter",
            "background",
            "--device",
            "cpu",
            "--progress",
            "json",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    events = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    progress = [e for e in events if e["event"] == "progress"]
    assert progress[-1]["iteration"] == progress[-1]["total"] == 24
    assert {"phase", "losses", "it_per_s", "eta_s", "preview"} <= set(progress[-1])
    assert any(e["event"] == "note" and "stand-in" in e["message"] for e in events)
    # every step of seconds outside the iterations is said as it starts, in this order
    stages = [e["message"] for e in events if e["event"] == "stage"]
    assert stages[0].startswith("preparing the template")
    assert stages[1] == f"loading the diffusion model {offline_models['sd']}"
    assert stages[-1].startswith("baking the texture") and "writing the bundle" in stages[-1]
    refreshes = [m for m in stages if "segmenting the" in m and "mask views" in m]
    assert refreshes and "loading the background segmenter" in stages
    assert stages.index("loading the background segmenter") < stages.index(refreshes[0])
    assert events[-1] == {
        "event": "done",
        "iteration": 24,
        "total": 24,
        "bundle": str(out),
        "device": "cpu",
    }
    bundle = read_bundle(out)
    assert bundle.prompt == "a zombie" and bundle.meta["config"]["preset"] == "smoke"
    assert bundle.texture_png.is_file() and bundle.texture_latent.shape == (4, 64, 64)
    assert (out / "previews" / "final.png").is_file() and (
        out / "previews" / "losses.png"
    ).is_file()
    assert not out.with_name("zombie.run").exists()


def test_bad_arguments_exit_2(tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "optimizer",
            "generate",
            "x",
            "--out",
            str(tmp_path / "o"),
            "--preset",
            "smoke",
            "--set",
            "render.no_such_key=1",
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "render.no_such_key" in result.stderr


def _trainer(tmp_path, name, tiny_guidance, **overrides):
    return Trainer(smoke_config(tmp_path, **overrides), tmp_path / name, guidance=tiny_guidance)


@pytest.mark.parametrize(
    "sets",
    [
        {},
        {
            "run.shading_encoder": "vae",
            "run.background_pool": 6,
            "render.candidate_budget": "fixed",
        },
        {"run.shading_encoder": "tiny_vae", "run.background_pool": 6},
    ],
    ids=["linear", "vae-pool-fixed", "tiny-vae-pool"],
)
def test_resumed_run_ends_where_the_uninterrupted_one_does(
    tmp_path, tiny_guidance, one_thread, sets
):
    straight = _trainer(tmp_path, "a", tiny_guidance, **sets)
    straight.run()
    interrupted = _trainer(tmp_path, "b", tiny_guidance, **sets)
    with pytest.raises(RunInterrupted):
        interrupted.run(stop_after=11)  # mid dual block, masks already computed
    assert interrupted.checkpoint_path.is_file() and not (tmp_path / "b").exists()
    saved = torch.load(interrupted.checkpoint_path, weights_only=True)
    if sets:  # the pooled backgrounds were drawn once, before the interruption, and are resumed
        assert saved["pool_draw"]["square"].shape == (6,)
    if interrupted.recipe.state.budgets:  # and the budgets as sized
        assert saved["budgets"] == {n: b.pairs for n, b in interrupted.recipe.state.budgets.items()}
    resumed = _trainer(tmp_path, "b", tiny_guidance, **sets)
    resumed.run(resume=True)
    assert (
        resumed.recipe.state.notes[-1] == "resumed at iteration 11"
        or "resumed at iteration 11" in resumed.recipe.state.notes
    )
    for (name, p), q in zip(
        straight.recipe.avatar.state_dict().items(), resumed.recipe.avatar.state_dict().values()
    ):
        assert torch.equal(p, q), name
    a, b = read_bundle(tmp_path / "a"), read_bundle(tmp_path / "b")
    assert np.array_equal(a.rig["v_template"], b.rig["v_template"])
    assert np.array_equal(a.texture_latent, b.texture_latent)


class _StopInside:
    """Wraps the real guidance; its ``at``-th call sends this process SIGTERM from inside the
    guidance, as a Cancel arriving while the UNet runs would, and keeps going."""

    def __init__(self, inner, at):
        self.inner, self.calls, self.at, self.returned_after_signal = inner, 0, at, False

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def loss(self, latents, prompt, progress=0.0, generator=None, context=None):
        import signal

        self.calls += 1
        if self.calls == self.at:
            signal.raise_signal(signal.SIGTERM)
            self.returned_after_signal = True  # never reached: the iteration is abandoned
        return self.inner.loss(latents, prompt, progress, generator, context)


def test_a_stop_inside_an_iteration_abandons_it_and_the_resumed_run_ends_where_the_straight_one_does(
    tmp_path, tiny_guidance, one_thread
):
    """Issue 28 #3: a stop request ends the run without finishing the iteration (at the paper's
    sizes on a CPU, minutes); the checkpoint holds the boundary before it, draws included."""
    sets = {"run.shading_encoder": "tiny_vae", "run.background_pool": 6}
    straight = _trainer(tmp_path, "a", tiny_guidance, **sets)
    straight.run()
    stopping = _StopInside(tiny_guidance, at=14)  # iteration 14 (index 13): mid dual block
    interrupted = Trainer(smoke_config(tmp_path, **sets), tmp_path / "b", guidance=stopping)
    with pytest.raises(
        RunInterrupted, match=r"during iteration 14 of 24 \(abandoned\).* at iteration 13"
    ):
        interrupted.run()
    assert not stopping.returned_after_signal and stopping.calls == 14
    saved = torch.load(interrupted.checkpoint_path, weights_only=True)
    assert saved["iteration"] == 13
    resumed = _trainer(tmp_path, "b", tiny_guidance, **sets)
    resumed.run(resume=True)
    assert "resumed at iteration 13" in resumed.recipe.state.notes
    for (name, p), q in zip(
        straight.recipe.avatar.state_dict().items(), resumed.recipe.avatar.state_dict().values()
    ):
        assert torch.equal(p, q), name
    assert np.array_equal(
        read_bundle(tmp_path / "a").texture_latent, read_bundle(tmp_path / "b").texture_latent
    )


class _NaNOnce:
    """Wraps the real guidance; the 5th call returns a NaN loss (fault injection)."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def loss(self, latents, prompt, progress=0.0, generator=None, context=None):
        loss, g, t = self.inner.loss(latents, prompt, progress, generator, context)
        self.calls += 1
        if self.calls == 5:
            loss = loss * float("nan")
        return loss, g, t


def test_nan_rolls_back_lowers_the_learning_rate_and_writes_a_finite_bundle(
    tmp_path, tiny_guidance
):
    trainer = Trainer(smoke_config(tmp_path), tmp_path / "nan", guidance=_NaNOnce(tiny_guidance))
    events = []
    trainer.recipe.progress = events.append
    trainer.run()
    assert trainer.recipe.state.rollbacks == 1 and trainer.recipe.state.lr_scale == 0.5
    assert trainer.recipe.texture_optim.param_groups[0]["lr"] == pytest.approx(0.5 * 8e-3)
    assert any(e.get("event") == "rollback" and e["iteration"] == 4 for e in events)
    bundle = read_bundle(tmp_path / "nan")
    assert any("rolled back" in n for n in bundle.meta["notes"])


def test_bundle_articulation_matches_the_optimiser_and_smplx(tmp_path, tiny_guidance):
    import smplx.lbs

    trainer = _trainer(tmp_path, "rig", tiny_guidance)
    with torch.no_grad():  # move the geometry away from the template so the check means something
        trainer.recipe.avatar.beta.normal_(0, 1)
        trainer.recipe.avatar.features.normal_(0, 0.5)
    bundle_dir = trainer.write_bundle()
    avatar = load_avatar(bundle_dir)
    rng = np.random.default_rng(0)
    E = avatar.num_expression
    expression = rng.normal(size=(4, E)) * 1.5
    pose = rng.normal(size=(4, 5, 3)) * 0.4
    with torch.no_grad():
        ours = (
            trainer.recipe.avatar.vertices(
                torch.as_tensor(expression, dtype=torch.float32),
                torch.as_tensor(pose, dtype=torch.float32),
            )
            .double()
            .numpy()
        )
    numpy_lbs = avatar.vertices(expression, pose)
    rig = {
        k: torch.as_tensor(v.astype(np.float64) if v.dtype.kind == "f" else v)
        for k, v in avatar.rig.items()
    }
    V = rig["v_template"].shape[0]
    parents = rig["kintree_table"][0].clone()
    parents[0] = -1
    ref, _ = smplx.lbs.lbs(
        torch.as_tensor(expression),
        torch.as_tensor(pose.reshape(4, -1)),
        rig["v_template"],
        rig["shapedirs"],
        rig["posedirs"].reshape(V * 3, -1).T,
        rig["J_regressor"],
        parents,
        rig["weights"],
    )
    err_smplx = np.abs(numpy_lbs - ref.numpy()).max()
    err_ours = np.abs(numpy_lbs - ours).max()
    print(f"bundle LBS vs smplx {err_smplx:.2g} m, vs the optimiser's avatar {err_ours:.2g} m")
    assert err_smplx < 1e-5 and err_ours < 1e-5


def test_sigint_checkpoints_and_resume_finishes(tmp_path, offline_models):
    import signal

    out = tmp_path / "sig"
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
        "--model",
        str(offline_models["sd"]),
        "--segmenter",
        "background",
        "--device",
        "cpu",
        "--progress",
        "json",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("{") and json.loads(line).get("iteration", 0) >= 3:
            proc.send_signal(signal.SIGINT)
            break
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err[-1000:]
    assert "--resume" in err
    assert (tmp_path / "sig.run" / "checkpoint.pt").is_file() and not out.exists()
    done = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    events = [json.loads(l) for l in done.stdout.splitlines() if l.startswith("{")]
    assert any(
        e.get("event") == "note" and e["message"].startswith("resumed at iteration") for e in events
    )
    assert read_bundle(out).meta["counts"]["iterations"] == 24


def test_a_nan_between_checks_is_caught_at_the_next_check_and_rolled_back(tmp_path, tiny_guidance):
    # losses are read every 4 iterations: the NaN of step 4 is found at the check after step 7
    trainer = Trainer(
        smoke_config(tmp_path, **{"run.log_every": 4}),
        tmp_path / "nan4",
        guidance=_NaNOnce(tiny_guidance),
    )
    events = []
    trainer.recipe.progress = events.append
    trainer.run()
    assert trainer.recipe.state.rollbacks == 1 and trainer.recipe.state.lr_scale == 0.5
    assert [e["iteration"] for e in events if e.get("event") == "rollback"] == [7]
    assert all(torch.isfinite(p).all() for p in trainer.recipe.avatar.parameters())
    assert all(math.isfinite(v) for h in trainer.recipe.state.history for v in h.values())
    assert np.isfinite(read_bundle(tmp_path / "nan4").texture_latent).all()


def test_an_overflowed_rasteriser_budget_is_grown_and_its_iterations_redone(
    tmp_path, tiny_guidance
):
    trainer = Trainer(
        smoke_config(tmp_path, **{"render.candidate_budget": "fixed"}),
        tmp_path / "grow",
        guidance=tiny_guidance,
    )
    _, good = trainer.guard.check(trainer.recipe.step())
    assert good and trainer.recipe.state.budgets["render"].pairs is not None
    checked = {k: v.clone() for k, v in trainer.recipe.avatar.state_dict().items()}
    redo_from = trainer.recipe.state.generator.get_state()
    render = trainer.recipe.state.budgets["render"]
    render.pairs = 1000  # far fewer pairs than a 128 px render needs
    trainer.recipe.step()
    _, good = trainer.guard.check(trainer.recipe.step())
    assert not good and render.pairs > 1000
    for (
        name,
        value,
    ) in trainer.recipe.avatar.state_dict().items():  # the short renders' updates are gone
        assert torch.equal(value, checked[name]), name
    assert trainer.recipe.state.iteration == 1 and torch.equal(
        trainer.recipe.state.generator.get_state(), redo_from
    )  # to be redone
    assert (
        trainer.recipe.state.rollbacks == 0 and trainer.recipe.state.lr_scale == 1.0
    )  # not a numerical failure
    assert sum("grew it to" in n for n in trainer.recipe.state.notes) == 1
    trainer.run()
    assert (
        sum("grew it to" in n for n in trainer.recipe.state.notes) == 1
    )  # grown once, enough for the rest
    assert read_bundle(tmp_path / "grow").meta["counts"]["iterations"] == 24


def test_resume_refuses_settings_that_change_the_result_and_names_them(tmp_path, tiny_guidance):
    sets = {"run.shading_encoder": "tiny_vae", "run.background_pool": 6}
    with pytest.raises(RunInterrupted):
        _trainer(tmp_path, "p", tiny_guidance, **sets).run(stop_after=3)
    changed = {**sets, "run.background_pool": 9, "guidance.guidance_scale": 50.0, "loss.seg": 10.0}
    with pytest.raises(ValueError) as error:
        _trainer(tmp_path, "p", tiny_guidance, **changed).run(resume=True)
    message = str(error.value)
    for key in (
        "run.background_pool: checkpoint 6, now 9",
        "guidance.guidance_scale: checkpoint 100.0, now 50.0",
        "loss.seg: checkpoint 1000.0, now 10.0",
    ):
        assert key in message, message
    assert (
        "checkpoint.pt" in message and (tmp_path / "p.run" / "checkpoint.pt").is_file()
    )  # nothing lost
    # where it runs and how often it reports may change
    resumed = _trainer(
        tmp_path,
        "p",
        tiny_guidance,
        **{**sets, "run.log_every": 2, "run.checkpoint_every": 4, "run.preview_every": 6},
    )
    resumed.run(resume=True)
    assert read_bundle(tmp_path / "p").meta["counts"]["iterations"] == 24


def test_changed_settings_ignores_only_device_and_cadence():
    from optimizer.train.checkpoint import RESUMABLE_SETTINGS, changed_settings
    from optimizer.train.config import build_config

    base = build_config("a zombie", "smoke").to_dict()
    other = build_config(
        "a zombie",
        "smoke",
        overrides=[
            'run.device="cuda"',
            "run.log_every=7",
            "run.checkpoint_every=3",
            "run.preview_every=9",
        ],
    ).to_dict()
    assert changed_settings(base, other) == []
    assert RESUMABLE_SETTINGS == {
        "run.device",
        "run.checkpoint_every",
        "run.preview_every",
        "run.log_every",
    }
    for override, key in (
        ("run.bake_size=64", "run.bake_size"),
        ('segment.kind="background"', "segment.kind"),
        ('guidance.weighting="dreamfusion"', "guidance.weighting"),
        ("optim.texture_lr=0.1", "optim.texture_lr"),
    ):
        diff = changed_settings(
            base, build_config("a zombie", "smoke", overrides=[override]).to_dict()
        )
        assert [d.split(":")[0] for d in diff] == [key]
    assert changed_settings(base, build_config("a ghost", "smoke").to_dict()) == [
        "prompt: checkpoint 'a zombie', now 'a ghost'"
    ]


def test_a_checkpoint_from_before_issue_19_resumes_with_the_settings_it_ran_with():
    """A checkpoint's config without the settings added for issue 19 ran with the values that
    reproduce it (SDS, the paper's azimuths, no view prompts): not a changed setting."""
    from optimizer.train.checkpoint import ADDED_SETTINGS, changed_settings
    from optimizer.train.config import build_config

    now = build_config("a zombie", "smoke", overrides=_BEFORE_ISSUE_26).to_dict()
    # the masks' random per-view background had no setting: a checkpoint without
    # run.mask_background cannot be resumed as it ran (below); the rest can
    no_value = {"run.mask_background"}

    def without(keys):
        return {
            s: (
                {k: v for k, v in values.items() if f"{s}.{k}" not in keys}
                if isinstance(values, dict)
                else values
            )
            for s, values in now.items()
        }

    old = without(set(ADDED_SETTINGS) - no_value)
    assert "guidance.method" in ADDED_SETTINGS and "method" not in old["guidance"]
    assert old != now and changed_settings(old, now) == []
    assert changed_settings(without(set(ADDED_SETTINGS)), now) == [
        "run.mask_background: checkpoint None, now [0.5, 0.5, 0.5]"
    ]
    quality = build_config(
        "a zombie",
        "smoke",
        overrides={**_BEFORE_ISSUE_26, "guidance.method": "nfsd", "run.azimuth_mode": "full"},
    )
    diff = changed_settings(old, quality.to_dict())
    assert (
        "guidance.method: checkpoint 'sds', now 'nfsd'" in diff
        and "run.azimuth_mode: checkpoint 'range', now 'full'" in diff
    )


#: SAM's mask choice before issue 26 (point + box prompt, no background guard)
_BEFORE_ISSUE_26 = {"segment.prompt": "point_box", "segment.max_background_fraction": 1.0}


def test_a_checkpoint_from_before_issue_26_resumes_with_the_point_box_prompt(
    tmp_path, tiny_guidance
):
    """A checkpoint whose config has neither ``segment.prompt`` nor ``max_background_fraction``
    ran with SAM prompted by point and box and no guard: today's defaults (the paper's rule)
    would change its result, so they are refused by name; with those two settings it resumes."""
    from optimizer.train.checkpoint import CheckpointError

    sets = {"segment.kind": "background", "run.device": "cpu", "run.checkpoint_every": 4}
    with pytest.raises(RunInterrupted):
        _trainer(tmp_path, "old", tiny_guidance, **sets, **_BEFORE_ISSUE_26).run(stop_after=8)
    path = tmp_path / "old.run" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    for key in _BEFORE_ISSUE_26:  # as a checkpoint written before issue 26 holds it
        del state["config"]["segment"][key.split(".")[1]]
    del state["mask_background_rejections"]
    torch.save(state, path)
    with pytest.raises(
        CheckpointError,
        match="segment.max_background_fraction: checkpoint 1.0, now 0.2; "
        "segment.prompt: checkpoint 'point_box', now 'point'",
    ):
        _trainer(tmp_path, "old", tiny_guidance, **sets).run(resume=True)
    resumed = _trainer(tmp_path, "old", tiny_guidance, **sets, **_BEFORE_ISSUE_26)
    resumed.run(resume=True)
    assert (
        resumed.recipe.state.iteration == 24
        and resumed.recipe.state.mask_background_rejections == 0
    )
    assert read_bundle(tmp_path / "old").meta["counts"]["iterations"] == 24


class _NaNUNetOnce:
    """Wraps a real noise predictor; its 5th call returns NaN in one element (fault injection:
    what a half-precision overflow in the UNet looks like)."""

    def __init__(self, inner):
        self.inner, self.calls = inner, 0
        self.alphas_cumprod = inner.alphas_cumprod

    def __call__(self, x_t, t, embeddings):
        out = self.inner(x_t, t, embeddings)
        self.calls += 1
        if self.calls == 5:
            out = out.clone()
            out.view(-1)[123] = float("nan")
        return out


def test_a_non_finite_unet_output_is_rolled_back_and_counted(tmp_path, offline_models):
    from optimizer.guidance import GuidanceConfig, StableDiffusionGuidance

    guidance = StableDiffusionGuidance(GuidanceConfig(model=str(offline_models["sd"])))
    guidance.predictor = _NaNUNetOnce(guidance.predictor)
    trainer = Trainer(smoke_config(tmp_path), tmp_path / "unet-nan", guidance=guidance)
    events = []
    trainer.recipe.progress = events.append
    trainer.run()
    # not a silent zero gradient: the step is rolled back and the rates lowered
    assert (
        trainer.recipe.state.rollbacks == 1
        and trainer.recipe.state.lr_scale == 0.5
        and trainer.recipe.state.guidance_nonfinite == 1
    )
    progress = [e for e in events if e.get("event") == "progress"]
    assert [e["guidance_nonfinite"] for e in progress][3:5] == [
        0,
        1,
    ]  # the 5th iteration, read at its check
    # (the tiny random VAE's decoded views differ from their backgrounds all over the frame: the
    # background segmenter's whole-frame masks are rejected as implausible and counted too)
    assert (
        progress[-1]["rollbacks"] == 1
        and progress[-1]["mask_fallbacks"] == trainer.recipe.state.mask_fallbacks
    )
    meta = read_bundle(tmp_path / "unet-nan").meta
    assert meta["stability"] == {
        "rollbacks": 1,
        "guidance_nonfinite": 1,
        "mask_fallbacks": trainer.recipe.state.mask_fallbacks,
        "mask_background_rejections": 0,
    }  # the background segmenter has no such guard
    assert any("non-finite SDS gradient" in n for n in meta["notes"])


def test_a_smoke_run_with_the_quality_presets_distillation_and_views(tmp_path, offline_models):
    """The quality preset's settings (NFSD, annealed timesteps, full circle, elevations, view
    prompts) and Perp-Neg at smoke sizes, through the real guidance class with the tiny offline models,
    to a bundle; the text encoder ran only before the loop, for the three view variants, the
    empty prompt and NFSD's negative prompt."""
    from optimizer.guidance import StableDiffusionGuidance
    from optimizer.guidance.sds import NFSD_NEGATIVE_PROMPT
    from optimizer.train.config import PRESETS

    quality = PRESETS["quality"]
    sets = {
        f"{section}.{key}": value
        for section, values in quality.items()
        for key, value in values.items()
    }
    config = smoke_config(
        tmp_path, **sets, **{"guidance.model": str(offline_models["sd"]), "guidance.perp_neg": 1.0}
    )
    assert config.guidance.method == "nfsd" and config.guidance.guidance_scale == 7.5
    trainer = Trainer(config, tmp_path / "quality")
    guidance = trainer.recipe.guidance
    assert isinstance(guidance, StableDiffusionGuidance)
    encoded = []
    encode = guidance._encode_text
    guidance._encode_text = lambda texts: (encoded.extend(texts), encode(texts))[1]
    rows, unet = [], guidance.predictor

    class CountingRows:  # the real UNet predictor, its batch sizes recorded
        alphas_cumprod = unet.alphas_cumprod

        def __call__(self, x_t, t, embeddings):
            rows.append(x_t.shape[0])
            return unet(x_t, t, embeddings)

    guidance.predictor = CountingRows()
    bundle = read_bundle(trainer.run())
    # one UNet call per iteration: the empty prompt, the view prompt, NFSD's negative, Perp-Neg's front view
    assert rows == [4] * config.schedule.iterations
    prefix = config.guidance.prompt_prefix
    assert sorted(encoded) == sorted(
        ["", NFSD_NEGATIVE_PROMPT]
        + [f"{prefix}a zombie, {v} view" for v in ("front", "side", "back")]
    )
    assert guidance._text is None  # released before the loop, never loaded again
    saved = bundle.meta["config"]
    assert saved["guidance"]["method"] == "nfsd" and saved["run"]["azimuth_mode"] == "full"
    assert bundle.texture_latent.shape == (4, 64, 64) and np.isfinite(bundle.texture_latent).all()
