"""Geometry grows where the masks say, at the paper's loss weights, on the real FLAME topology.

The real Trainer's dual step (``schedule.scheduled=False``: every iteration dual) on the
real FLAME 2023 Open mesh (subdivided, 16,262 vertices), with analytic reference masks
(the hard silhouettes of a known target mesh at 9 azimuths in [-30, 30] degrees) and no
SDS (a guidance whose loss is zero: the texture never moves). Loss weights are the paper's
(1000 / 0.5 / 5000 / 5000); only the geometry learning rate is raised (5e-3 instead of 1e-4)
so that 100 iterations stand in for the paper's thousands.

- hat: the target is the avatar's initial (enlarged) surface plus a smooth bump on the crown
  (a Gaussian in space around the top of the head, along the surface-smoothed normals), peak
  3 cm and 6 cm. Measured: the soft silhouette's IoU with the target, and the outward growth
  over the grown vertices (target growth >= half the peak): the mean displacement along the
  target's growth direction as a fraction of the target's mean growth there.
- null: masks = the initial mesh's own; the mesh should stay where it is.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from optimizer.head.mesh import uniform_laplacian, vertex_normals
from optimizer.train.config import build_config
from optimizer.train.loop import Trainer
from tests.train.helpers import NoGuidance, TargetMeshSegmenter

ITERATIONS = 100
GEOMETRY_LR = 5e-3
MASK_VIEWS = 9
SILHOUETTE_SIZE = 64


@pytest.fixture(scope="module")
def real_flame_file(tmp_path_factory, flame_partial_arrays):
    """The real topology as a FLAME-layout .npz (in the test's temporary folder only)."""
    a = flame_partial_arrays
    path = tmp_path_factory.mktemp("flame") / "flame_partial.npz"
    np.savez(path, v_template=a.v_template, f=a.faces, shapedirs=np.concatenate([a.shapedirs, a.exprdirs], axis=2),
             num_shape=a.shapedirs.shape[2], posedirs=a.posedirs, J_regressor=a.J_regressor, weights=a.weights,
             kintree_table=np.stack([a.parents, np.arange(len(a.parents))]), vt=a.uv_coords, ft=a.uv_faces)
    return path


def geometry_trainer(tmp_path, flame_file) -> Trainer:
    config = build_config("a person wearing a hat", "smoke", overrides={
        "inputs.flame": str(flame_file), "run.device": "cpu", "segment.kind": "background",
        "schedule.scheduled": False, "schedule.iterations": ITERATIONS, "schedule.shading_cue": False,
        "schedule.mask_every": 10 * ITERATIONS,  # the analytic masks do not change: computed once
        "optim.geometry_lr": GEOMETRY_LR, "run.mask_views": MASK_VIEWS, "run.log_every": ITERATIONS,
        "render.silhouette_size": SILHOUETTE_SIZE})
    assert (config.loss.seg, config.loss.offset, config.loss.laplacian, config.loss.prior) == (1000, 0.5, 5000, 5000)
    return Trainer(config, tmp_path / "hat", guidance=NoGuidance())


def crown_growth(trainer: Trainer, peak: float, radius: float = 0.04):
    """``(V,)`` growth heights (metres) and ``(V, 3)`` unit directions of a smooth bump on the
    crown: ``peak exp(-|v - top|^2 / (2 radius^2))`` around the highest head vertex, along
    the initial mesh's vertex normals smoothed over the surface (so the grown surface does
    not fold), zero on the eyeballs."""
    head = trainer.template.head
    with torch.no_grad():
        v = trainer.avatar.vertices()[0].double().numpy()
    eyes = head.regions["eyeballs"]
    faces = head.faces[~eyes[head.faces].any(1)]
    L = uniform_laplacian(faces, len(v))
    normals = vertex_normals(v, faces)
    for _ in range(30):
        normals = normals - 0.5 * (L @ normals)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    top = v[np.flatnonzero(~eyes)[np.argmax(v[~eyes, 1])]]
    h = peak * np.exp(-0.5 * (np.linalg.norm(v - top, axis=1) / radius) ** 2) * ~eyes
    return torch.as_tensor(h, dtype=torch.float32), torch.as_tensor(normals, dtype=torch.float32)


def silhouette_iou(trainer: Trainer, target: torch.Tensor) -> float:
    """IoU of the avatar's soft silhouette at 0.5 (as the loss sees it, at its size) with the
    target's hard silhouette, over the reference views."""
    head, n = trainer.avatar.head, len(trainer.mask_azimuths)
    with torch.no_grad():
        cam = trainer.renderer.camera(trainer.mask_azimuths)
        ours = trainer.renderer.silhouette(trainer.avatar.vertices().expand(n, -1, -1), head.faces, cam)[:, 0] > 0.5
        ref = trainer.renderer.rasterize(target[None].expand(n, -1, -1), head.faces, cam, SILHOUETTE_SIZE).mask
    return float((ours & ref).sum() / (ours | ref).sum())


def optimise(trainer: Trainer, target: torch.Tensor) -> tuple[float, float, float]:
    trainer._segmenter = TargetMeshSegmenter(trainer, target)
    texture = trainer.avatar.texture.detach().clone()
    before = silhouette_iou(trainer, target)
    start = time.perf_counter()
    for _ in range(ITERATIONS):
        trainer.step()
    seconds = time.perf_counter() - start
    assert torch.equal(texture, trainer.avatar.texture)  # no SDS: only the geometry moved
    return before, silhouette_iou(trainer, target), seconds


@pytest.mark.parametrize("peak", [0.03, 0.06])
def test_the_scalp_grows_into_a_hat_at_the_papers_weights(tmp_path, real_flame_file, peak):
    trainer = geometry_trainer(tmp_path, real_flame_file)
    with torch.no_grad():
        start = trainer.avatar.vertices()[0].clone()
    h, directions = crown_growth(trainer, peak)
    target = start + h[:, None] * directions
    before, after, seconds = optimise(trainer, target)
    with torch.no_grad():
        moved = trainer.avatar.vertices()[0] - start
    grown = h >= 0.5 * peak
    outward = (moved * directions).sum(1)
    fraction = float(outward[grown].mean() / h[grown].mean())
    print(f"{100 * peak:.0f} cm hat ({int(grown.sum())} grown vertices, target growth {100 * h[grown].mean():.2f} cm): "
          f"IoU {before:.3f} -> {after:.3f}, outward growth {100 * outward[grown].mean():.2f} cm = {fraction:.0%} "
          f"of the target's; {ITERATIONS} iterations at lr {GEOMETRY_LR:g} in {seconds:.0f} s")
    assert after >= 0.97 and after > before
    assert fraction >= 0.70


def test_masks_of_the_initial_mesh_keep_it_in_place(tmp_path, real_flame_file):
    trainer = geometry_trainer(tmp_path, real_flame_file)
    with torch.no_grad():
        start = trainer.avatar.vertices()[0].clone()
    before, after, seconds = optimise(trainer, start)
    with torch.no_grad():
        moved = (trainer.avatar.vertices()[0] - start).norm(dim=1)
    print(f"null masks: IoU {before:.3f} -> {after:.3f}, vertex movement mean {1e3 * moved.mean():.2f} mm, "
          f"99th percentile {1e3 * moved.quantile(0.99):.2f} mm, max {1e3 * moved.max():.2f} mm "
          f"({ITERATIONS} iterations at lr {GEOMETRY_LR:g} in {seconds:.0f} s)")
    assert float(moved.max()) < 1e-3
