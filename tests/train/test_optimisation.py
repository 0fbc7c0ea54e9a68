"""The optimisation really optimises: analytic guidance and segmentation with known answers."""

import math

import pytest
import torch

from optimizer.train.loop import Trainer
from tests.train.helpers import TargetMeshSegmenter, TargetTextureGuidance, smoke_config


def _psnr(a, b):
    return 10 * math.log10(1.0 / max(float(((a - b) ** 2).mean()), 1e-12))


def _texture_oracle(tmp_path, name, iterations, render_size, latent_size, **guidance):
    """A trainer whose guidance is optimal for a known smooth target texture, and the render
    PSNR of its latent texture against the target's at four training-range azimuths."""
    config = smoke_config(
        tmp_path,
        **{
            "schedule.geometry": False,
            "schedule.iterations": iterations,
            "render.render_size": render_size,
            "render.latent_size": latent_size,
            "optim.texture_lr": 0.03,
        },
    )
    trainer = Trainer(config, tmp_path / name)
    g = torch.Generator().manual_seed(5)
    target = torch.nn.functional.interpolate(
        torch.randn(1, 4, 8, 8, generator=g), size=64, mode="bilinear", align_corners=False
    )
    trainer.recipe._guidance = TargetTextureGuidance(trainer, target, **guidance)
    head = trainer.recipe.avatar.head

    def render_psnr():
        with torch.no_grad():
            cam = trainer.recipe.renderer.camera([-25.0, -5.0, 10.0, 28.0])
            v = trainer.recipe.avatar.vertices().expand(4, -1, -1)
            ours = trainer.recipe.renderer.features(
                v, head.faces, head.uv_coords, head.uv_faces, trainer.recipe.avatar.texture, cam
            )
            ref = trainer.recipe.renderer.features(
                v, head.faces, head.uv_coords, head.uv_faces, target, cam
            )
            covered = ref.alpha > 0.99
            scale = float(ref.image.abs().max())
            return _psnr(
                (ours.image / scale)[covered.expand_as(ours.image)],
                (ref.image / scale)[covered.expand_as(ref.image)],
            )

    return trainer, target, render_psnr


def test_texture_converges_to_the_target(tmp_path):
    trainer, _, render_psnr = _texture_oracle(tmp_path, "tex", 200, 256, 32)
    before = render_psnr()
    for _ in range(200):
        trainer.recipe.step()
    after = render_psnr()
    print(
        f"render PSNR of the latent texture against the target: {before:.1f} dB before, {after:.1f} dB after"
    )
    assert after > 30 and after > before + 15


@pytest.mark.parametrize("method,scale", [("csd", 1.0), ("nfsd", 7.5)])
def test_texture_converges_to_the_target_with_csd_and_nfsd(tmp_path, method, scale):
    """The loop with each method's gradient (``sds_gradient``, as the product computes it) at
    its default scale. Neither subtracts the drawn noise, so with the oracle's Gaussians the
    gradient is c(t) (sqrt(a) (z - z*) + sqrt(1 - a) eps): at the constant rate the texture
    jitters about the target (measured at 128 px renders, 200 iterations: SDS at scale 1 37.8 dB,
    CSD 25.0 dB, NFSD 25.2 dB, from 8.5 dB)."""
    trainer, _, render_psnr = _texture_oracle(
        tmp_path, method, 200, 128, 16, method=method, guidance_scale=scale
    )
    before = render_psnr()
    for _ in range(200):
        trainer.recipe.step()
    after = render_psnr()
    print(
        f"{method}: render PSNR of the latent texture against the target: {before:.1f} dB before, {after:.1f} dB after"
    )
    assert after > 22 and after > before + 12


def _texels_seen(trainer, azimuths, elevations):
    """``(S, S)`` bool: the latent-texture texels whose values reach the renders of the given
    views (neutral head): those whose gradient of the rendered features' sum is not zero."""
    av, head, renderer = trainer.recipe.avatar, trainer.recipe.avatar.head, trainer.recipe.renderer
    texture = av.texture.detach().clone().requires_grad_(True)
    views = [(a, e) for e in elevations for a in azimuths]
    cam = renderer.camera([a for a, _ in views], [e for _, e in views])
    vertices = av.vertices().detach().expand(len(views), -1, -1)
    renderer.features(
        vertices, head.faces, head.uv_coords, head.uv_faces, texture, cam
    ).image.sum().backward()
    return texture.grad.abs().sum(1)[0] > 0


@pytest.mark.parametrize("mode", ["full", "range"])
def test_full_circle_training_reaches_every_texel_the_bake_sees(tmp_path, mode):
    """Issue 19 part 3. With the paper's azimuths in [-30, 30] at elevation 0, the texels of the
    back, sides and crown that the bake's views (every 30 degrees of the front half, the back,
    elevations -20 / 0 / 25) look at never get a gradient and keep their initial (zero) latent,
    so a turntable's back view is flat; with full-circle views (the quality preset's: 360
    degrees front-weighted, elevations -20 to 25) every one of them is trained. Measured (200
    iterations, 128 px renders, 64 px texture): of 3,328 texels the bake sees, 1,272 untouched
    with "range", 0 with "full"; the back view's feature variance 3.9e-5 against 0.41."""
    from optimizer.guidance.prompts import view_suffix

    sets = {
        "schedule.geometry": False,
        "schedule.iterations": 200,
        "optim.texture_lr": 0.03,
        "run.bake_azimuths": [-90.0, -60.0, -30.0, 0.0, 30.0, 60.0, 90.0, 180.0],
        "run.bake_elevations": [-20.0, 0.0, 25.0],
        "run.view_prompts": True,
    }
    if mode == "full":
        sets.update({"run.azimuth_mode": "full", "run.elevation_range": [-20.0, 25.0]})
    config = smoke_config(tmp_path, **sets)
    trainer = Trainer(config, tmp_path / mode)
    g = torch.Generator().manual_seed(5)
    target = torch.nn.functional.interpolate(
        torch.randn(1, 4, 8, 8, generator=g), size=64, mode="bilinear", align_corners=False
    )
    guidance = TargetTextureGuidance(trainer, target)
    trainer.recipe._guidance = guidance
    assert trainer.recipe.training_prompts() == [
        "a zombie, front view",
        "a zombie, side view",
        "a zombie, back view",
    ]
    # the reference mask views follow the training azimuths (smoke: 5 views)
    assert trainer.recipe.mask_azimuths == (
        [-180.0, -108.0, -36.0, 36.0, 108.0] if mode == "full" else [-30.0, -15.0, 0.0, 15.0, 30.0]
    )
    seen = _texels_seen(trainer, config.run.bake_azimuths, config.run.bake_elevations)
    initial = trainer.recipe.avatar.texture.detach().clone()
    touched = torch.zeros_like(seen)
    for _ in range(200):
        trainer.recipe.step()
        touched |= trainer.recipe.avatar.texture.grad.abs().sum(1)[0] > 0
    texture = trainer.recipe.avatar.texture.detach()
    at_initial = (texture == initial).all(1)[0]
    # each view was asked for with its own suffix
    assert all(
        p == [f"a zombie{view_suffix(a)}" for a in az.tolist()]
        for p, az in zip(guidance.prompts, guidance.azimuths)
    )
    suffixes = {p[0].rsplit(",", 1)[1] for p in guidance.prompts}
    head = trainer.recipe.avatar.head
    with torch.no_grad():  # the turntable's back view
        back = trainer.recipe.renderer.features(
            trainer.recipe.avatar.vertices(),
            head.faces,
            head.uv_coords,
            head.uv_faces,
            texture,
            trainer.recipe.renderer.camera([180.0]),
        )
        inside = back.alpha[0, 0] > 0.99
        variance = float(back.image[0][:, inside].var(1).mean())
    print(
        f"{mode}: of {int(seen.sum())} texels the bake sees, {int((seen & ~touched).sum())} got no gradient and "
        f"{int((seen & at_initial).sum())} kept their initial value; back view feature variance {variance:.2e}"
    )
    if mode == "full":
        assert not (seen & ~touched).any() and not (seen & at_initial).any()
        assert variance > 0.05 and suffixes == {" front view", " side view", " back view"}
    else:
        assert (seen & ~touched).sum() > 0.2 * seen.sum() and torch.equal(
            seen & ~touched, seen & at_initial
        )
        assert variance < 1e-3 and suffixes == {" front view"}


def test_silhouette_converges_to_a_known_deformed_head(tmp_path, tiny_guidance, one_thread):
    # the target is 8 % narrower and taller everywhere; at the paper's weights (L_off a mean
    # over vertices: with the old sum over them the offset term held the IoU near 0.94 and the
    # test needed a tenth of the paper's 0.5)
    config = smoke_config(
        tmp_path,
        **{
            "schedule.scheduled": False,
            "schedule.iterations": 100,
            "optim.geometry_lr": 2e-3,
            "run.mask_views": 5,
            "render.silhouette_size": 64,
        },
    )
    assert (config.loss.seg, config.loss.offset, config.loss.laplacian, config.loss.prior) == (
        1000,
        0.5,
        5000,
        5000,
    )
    trainer = Trainer(config, tmp_path / "geo", guidance=tiny_guidance)
    base = trainer.recipe.avatar.head.v_template
    centre = base.mean(0)
    target = centre + (base - centre) * torch.tensor(
        [0.92, 1.08, 1.0]
    )  # narrower and taller than the template
    trainer.recipe._segmenter = TargetMeshSegmenter(trainer, target)
    head = trainer.recipe.avatar.head

    def iou():
        with torch.no_grad():
            cam = trainer.recipe.renderer.camera(trainer.recipe.mask_azimuths)
            n = len(trainer.recipe.mask_azimuths)
            # the avatar's silhouette as the loss sees it: the soft silhouette at the loss's
            # size (its sigma), upsampled as the loss upsamples it, at 0.5
            soft = trainer.recipe.renderer.silhouette(
                trainer.recipe.avatar.vertices().expand(n, -1, -1), head.faces, cam
            )
            up = torch.nn.functional.interpolate(
                soft, size=(128, 128), mode="bilinear", align_corners=False
            )
            ours = up[:, 0] > 0.5
            ref = trainer.recipe.renderer.rasterize(
                target[None].expand(n, -1, -1), head.faces, cam, 128
            ).mask
            return float((ours & ref).sum() / (ours | ref).sum())

    before = iou()
    for _ in range(100):
        trainer.recipe.step()
    after = iou()
    print(f"silhouette IoU with the target head: {before:.3f} before, {after:.3f} after")
    assert after >= 0.95 and after > before


def _geometry_state(trainer):
    return [p.detach().clone() for p in trainer.recipe.avatar.geometry_parameters()]


def _changed(a, b):
    return any(not torch.equal(x, y) for x, y in zip(a, b))


def test_each_ablation_switches_off_exactly_its_part(tmp_path, tiny_guidance):
    def run(name, **sets):
        trainer = Trainer(smoke_config(tmp_path, **sets), tmp_path / name, guidance=tiny_guidance)
        start = _geometry_state(trainer)
        texture = trainer.recipe.avatar.texture.detach().clone()
        records = [trainer.recipe.step() for _ in range(3)]
        early = _geometry_state(trainer)
        records += [trainer.recipe.step() for _ in range(9)]
        return trainer, start, early, texture, records

    full, start, early, tex0, rec = run("full")
    assert not _changed(start, early) and _changed(
        early, _geometry_state(full)
    )  # geometry only after warm-up
    assert rec[0]["alpha"] == 0.0 and any(r["alpha"] < 1 for r in rec[8:])  # shading cue on
    assert not torch.equal(tex0, full.recipe.avatar.texture)

    seg, start, _, tex0, rec = run("seg", **{"schedule.geometry": False})
    assert not _changed(start, _geometry_state(seg)) and not torch.equal(
        tex0, seg.recipe.avatar.texture
    )
    assert all("seg" not in r for r in rec) and any(r["alpha"] < 1 for r in rec)

    sched, start, early, _, rec = run("schedule", **{"schedule.scheduled": False})
    assert _changed(start, early) and "seg" in rec[0]  # dual optimisation from the first iteration

    shade, start, early, _, rec = run("shading", **{"schedule.shading_cue": False})
    assert all(r["alpha"] == 1.0 for r in rec)
    assert not _changed(start, early) and _changed(
        early, _geometry_state(shade)
    )  # schedule untouched
