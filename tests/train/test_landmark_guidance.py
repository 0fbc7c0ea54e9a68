"""Landmark-locked guidance in a real run (issue 19 part 1): the real FLAME topology, the FLAME ->
MediaPipe embedding, the tiny random-weight ControlNet loaded from its folder; each iteration's
conditioning image is the annotation of the rendered mesh's own landmarks."""

import numpy as np
import pytest
import torch

from optimizer.train.config import build_config
from optimizer.train.loop import Trainer
from tests.conftest import FLAME_PARTIAL


@pytest.fixture(scope="module")
def real_flame(tmp_path_factory, flame_partial_arrays):
    a = flame_partial_arrays
    path = tmp_path_factory.mktemp("flame") / "flame_real_topology.npz"
    np.savez(
        path,
        v_template=a.v_template,
        f=a.faces,
        shapedirs=np.concatenate([a.shapedirs, a.exprdirs], 2),
        posedirs=a.posedirs,
        J_regressor=a.J_regressor,
        weights=a.weights,
        kintree_table=np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], np.uint32),
        num_shape=np.int64(a.shapedirs.shape[2]),
    )
    return path


def _config(real_flame, offline_models, **extra):
    sets = {
        "inputs.flame": str(real_flame),
        "inputs.landmarks": str(FLAME_PARTIAL),
        "guidance.model": str(offline_models["sd"]),
        "guidance.controlnet": str(offline_models["controlnet"]),
        "segment.kind": "background",
        "run.device": "cpu",
        **extra,
    }
    return build_config("a zombie", "smoke", overrides=sets)


@pytest.fixture(scope="module")
def trainer(tmp_path_factory, real_flame, offline_models):
    """One run's parts (the template of the real topology takes a while): first looked at, then run."""
    return Trainer(_config(real_flame, offline_models), tmp_path_factory.mktemp("run") / "zombie")


def test_the_annotation_lies_on_the_rendered_head(trainer):
    """The conditioning image's contours fall inside the head's silhouette of the same view."""
    draw = trainer.recipe.draw(0, False)
    scene = trainer.recipe.upload(draw)
    _, context = trainer.recipe.views.render(scene)
    with torch.no_grad():
        vertices = trainer.recipe.avatar.vertices(scene.expression, scene.pose)
        size = 8 * trainer.config.render.latent_size
        mask = trainer.recipe.renderer.rasterize(
            vertices, trainer.recipe.avatar.head.faces, scene.camera, size=size
        ).mask
    drawn = context.control.sum(1) > 0
    assert drawn.any() and (drawn & ~mask).sum() <= 0.02 * drawn.sum()


def test_each_iteration_conditions_the_unet_on_the_rendered_meshs_landmarks(
    trainer, offline_models
):
    seen = []
    predictor = trainer.recipe.guidance.predictor
    set_control = predictor.set_control
    predictor.set_control = lambda image: (seen.append(image.clone()), set_control(image))[1]
    bundle = trainer.run()
    assert (
        len(seen) == trainer.config.schedule.iterations
    )  # one image per iteration, every iteration
    size = 8 * trainer.config.render.latent_size
    assert all(img.shape == (trainer.config.run.views_per_iteration, 3, size, size) for img in seen)
    drawn = [float((img.sum(1) > 0).float().mean()) for img in seen]
    assert min(drawn) > 0.002  # the contours are there in every view
    assert (
        len({round(d, 6) for d in drawn}) > 1
    )  # and move with the iteration's camera, expression and jaw
    import json

    meta = json.loads((bundle / "avatar.json").read_text())
    assert len(meta["landmarks"]["mediapipe"]) == 107  # the 105 embedded points and two pupils
    assert meta["config"]["guidance"]["controlnet"] == str(offline_models["controlnet"])
    from diffhead_formats.bundle import read_bundle

    read_bundle(bundle)


def test_a_controlnet_without_landmarks_is_refused_before_anything_loads():
    with pytest.raises(ValueError, match="guidance.controlnet .* needs inputs.landmarks"):
        build_config("a zombie", "smoke", overrides={"guidance.controlnet": "some/controlnet"})
