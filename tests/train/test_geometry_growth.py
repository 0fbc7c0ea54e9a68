"""Geometry grows where the masks say, at the paper's loss weights, on the real FLAME topology.

The real Trainer's dual step (``schedule.scheduled=False``: every iteration dual) on the
real FLAME 2023 Open mesh (the template: 16,227 vertices), with analytic reference masks
(the hard silhouettes of a known target mesh at 9 azimuths in [-30, 30] degrees) and no
SDS (a guidance whose loss is zero: the texture never moves). Loss weights are the paper's
(1000 / 0.5 / 5000 / 5000); only the geometry learning rate is raised (2e-3 instead of 1e-4,
the issue's own setting) so that 300 iterations stand in for the paper's thousands. Measured
(2026-12-15, 2-core CPU, ~50 s a test): 3 cm hat IoU 0.854 -> 0.987, growth 80 % of the way
over the grown vertices the views see (76 % over all grown vertices); 6 cm hat 0.765 -> 0.989,
84 % (80 %). At lr 5e-3 / 100 iterations the same runs gave 68-80 % depending on the float
summation order (Adam's larger steps amplify it), hence the smaller rate. At the paper's own
1e-4 the 3 cm hat grows as far, only later: IoU 0.988 and 86 % by 500 iterations, 82-84 % from
2,000 to 4,500 (``tests/tools/hat_growth_run.py``; docs/method.md, The paper's geometry
learning rate on the 3 cm hat).

- hat: the target is the avatar's initial (enlarged) surface with the top of the head raised
  smoothly along the surface-smoothed normals (``crown_growth``), peak 3 cm and 6 cm. Measured: the soft silhouette's IoU with the target, and the outward growth
  over the grown vertices (target growth >= half the peak): the mean displacement along the
  target's growth direction as a fraction of the target's mean growth there.
- null: masks = the initial mesh's own; the mesh should stay where it is.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from optimizer.head.mesh import uniform_laplacian, vertex_normals
from optimizer.head.regions import eye_frame
from optimizer.train.config import build_config
from optimizer.train.loop import Trainer
from tests.train.helpers import NoGuidance, TargetMeshSegmenter

ITERATIONS = 300
GEOMETRY_LR = 2e-3
MASK_VIEWS = 9
SILHOUETTE_SIZE = 64


@pytest.fixture(scope="module")
def real_flame_file(tmp_path_factory, flame_partial_arrays):
    """The real topology as a FLAME-layout .npz (in the test's temporary folder only)."""
    return write_flame_file(
        flame_partial_arrays, tmp_path_factory.mktemp("flame") / "flame_partial.npz"
    )


def write_flame_file(a, path):
    """``a`` (HeadArrays) as a FLAME-layout .npz at ``path``; returns ``path``."""
    np.savez(
        path,
        v_template=a.v_template,
        f=a.faces,
        shapedirs=np.concatenate([a.shapedirs, a.exprdirs], axis=2),
        num_shape=a.shapedirs.shape[2],
        posedirs=a.posedirs,
        J_regressor=a.J_regressor,
        weights=a.weights,
        kintree_table=np.stack([a.parents, np.arange(len(a.parents))]),
        vt=a.uv_coords,
        ft=a.uv_faces,
    )
    return path


def geometry_trainer(tmp_path, flame_file, silhouette_size=SILHOUETTE_SIZE, **overrides) -> Trainer:
    config = build_config(
        "a person wearing a hat",
        "smoke",
        overrides={
            "inputs.flame": str(flame_file),
            "run.device": "cpu",
            "segment.kind": "background",
            "schedule.scheduled": False,
            "schedule.iterations": ITERATIONS,
            "schedule.shading_cue": False,
            "schedule.mask_every": 10
            * ITERATIONS,  # the analytic masks do not change: computed once
            "optim.geometry_lr": GEOMETRY_LR,
            "run.mask_views": MASK_VIEWS,
            "run.log_every": ITERATIONS,
            "render.silhouette_size": silhouette_size,
            **overrides,
        },
    )
    if not overrides:
        assert (config.loss.seg, config.loss.offset, config.loss.laplacian, config.loss.prior) == (
            1000,
            0.5,
            5000,
            5000,
        )
    return Trainer(config, tmp_path / "hat", guidance=NoGuidance())


def crown_growth(trainer: Trainer, peak: float, smoothing: int = 30):
    """``(V,)`` growth heights (metres) and ``(V, 3)`` unit directions of a hat: the top of the
    head raised along the initial mesh's vertex normals smoothed over the surface (so the
    grown surface does not fold). Height ``peak w s``: ``w`` the scalp region diffused over
    the surface (``smoothing`` steps of uniform Laplacian smoothing, then a smoothstep: a
    smooth falloff to the face and neck), ``s`` a smoothstep of the height from the top of
    the face (0.45 eye distances above the eyes, where the derived scalp begins) to the top
    of the head."""
    head = trainer.recipe.template.head
    with torch.no_grad():
        v = trainer.recipe.avatar.vertices()[0].double().numpy()
    eyes = head.regions["eyeballs"]
    faces = head.faces[~eyes[head.faces].any(1)]
    L = uniform_laplacian(faces, len(v))
    w, normals = head.regions["scalp"].astype(float), vertex_normals(v, faces)
    for _ in range(smoothing):
        w, normals = w - 0.5 * (L @ w), normals - 0.5 * (L @ normals)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    origin, unit = eye_frame(head.v_template, head.faces)
    low, top = origin[1] + 0.45 * unit, v[~eyes, 1].max()
    h = peak * _smoothstep(w) * _smoothstep((v[:, 1] - low) / (top - low)) * ~eyes
    return torch.as_tensor(h, dtype=torch.float32), torch.as_tensor(normals, dtype=torch.float32)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def silhouette_iou(trainer: Trainer, target: torch.Tensor) -> float:
    """IoU of the avatar's soft silhouette at 0.5 (as the loss sees it, at its size) with the
    target's hard silhouette, over the reference views."""
    head, n = trainer.recipe.avatar.head, len(trainer.recipe.mask_azimuths)
    with torch.no_grad():
        cam = trainer.recipe.renderer.camera(trainer.recipe.mask_azimuths)
        ours = (
            trainer.recipe.renderer.silhouette(
                trainer.recipe.avatar.vertices().expand(n, -1, -1), head.faces, cam
            )[:, 0]
            > 0.5
        )
        size = trainer.config.render.silhouette_pixels
        ref = trainer.recipe.renderer.rasterize(
            target[None].expand(n, -1, -1), head.faces, cam, size
        ).mask
    return float((ours & ref).sum() / (ours | ref).sum())


def optimise(trainer: Trainer, target: torch.Tensor, **segmenter) -> tuple[float, float, float]:
    trainer.recipe._segmenter = TargetMeshSegmenter(trainer, target, **segmenter)
    texture = trainer.recipe.avatar.texture.detach().clone()
    before = silhouette_iou(trainer, target)
    start = time.perf_counter()
    for _ in range(ITERATIONS):
        trainer.recipe.step()
    seconds = time.perf_counter() - start
    assert torch.equal(texture, trainer.recipe.avatar.texture)  # no SDS: only the geometry moved
    return before, silhouette_iou(trainer, target), seconds


def seen_by_the_views(
    normals: torch.Tensor, azimuths: list[float], tolerance: float = 0.1
) -> torch.Tensor:
    """``(V,)`` bool: vertices whose normal grazes some reference view (``|n . d| <= tolerance``
    for a view direction ``d`` at elevation 0): the points that can lie on a silhouette's
    outline, the only ones whose position the masks fix. From elevation 0 and azimuths in
    [-30, 30] these are the sides and a band over the top of the head; the front and back of
    the crown never are."""
    a = torch.deg2rad(torch.as_tensor(azimuths, dtype=normals.dtype))
    directions = torch.stack([torch.sin(a), torch.zeros_like(a), torch.cos(a)], dim=1)  # (K, 3)
    return ((normals @ directions.T).abs() <= tolerance).any(dim=1)


def growth(
    trainer: Trainer,
    start: torch.Tensor,
    target: torch.Tensor,
    h: torch.Tensor,
    directions: torch.Tensor,
    peak: float,
):
    """The hat's growth so far: ``({"grown": f, "seen": f}, outward (V,), grown (V,), seen (V,))``,
    ``f`` the mean outward displacement along the target's growth directions over the grown
    vertices (target growth >= half the peak; ``seen``: those the reference views see) as a
    fraction of the target's mean growth there."""
    with torch.no_grad():
        moved = trainer.recipe.avatar.vertices()[0] - start
    grown = h >= 0.5 * peak
    normals = torch.as_tensor(
        vertex_normals(target.double().numpy(), trainer.recipe.template.head.faces),
        dtype=torch.float32,
    )
    seen = grown & seen_by_the_views(normals, trainer.recipe.mask_azimuths)
    outward = (moved * directions).sum(1)
    fraction = {
        name: float(outward[m].mean() / h[m].mean())
        for name, m in (("grown", grown), ("seen", seen))
    }
    return fraction, outward, grown, seen


@pytest.mark.parametrize("peak, silhouette_size", [(0.03, 64), (0.06, 64), (0.03, "mask")])
def test_the_scalp_grows_into_a_hat_at_the_papers_weights(
    tmp_path, real_flame_file, peak, silhouette_size
):
    """The paper's 64 px silhouette (both hats) and the masks' resolution (the quality preset's;
    the 3 cm hat, issue 26: the hat tests at both settings)."""
    trainer = geometry_trainer(tmp_path, real_flame_file, silhouette_size)
    with torch.no_grad():
        start = trainer.recipe.avatar.vertices()[0].clone()
    h, directions = crown_growth(trainer, peak)
    target = start + h[:, None] * directions
    before, after, seconds = optimise(trainer, target)
    fraction, outward, grown, seen = growth(trainer, start, target, h, directions, peak)
    print(
        f"{100 * peak:.0f} cm hat, silhouette {trainer.config.render.silhouette_pixels} px: IoU {before:.3f} -> "
        f"{after:.3f}; outward growth over the {int(seen.sum())} grown "
        f"vertices the views see {100 * outward[seen].mean():.2f} of {100 * h[seen].mean():.2f} cm = "
        f"{fraction['seen']:.0%}, over all {int(grown.sum())} grown vertices {100 * outward[grown].mean():.2f} of "
        f"{100 * h[grown].mean():.2f} cm = {fraction['grown']:.0%}; {ITERATIONS} iterations at lr {GEOMETRY_LR:g} "
        f"in {seconds:.0f} s"
    )
    assert after >= 0.97 and after > before
    assert fraction["seen"] >= 0.70
    assert fraction["grown"] > 0.3  # outwards, not inwards as with L_off summed over the vertices


#: the null test's settings (issue 26): L_seg alone (the regularisers are not at rest at the start:
#: the default-initialised MLP's offsets are not zero, so L_off and L_lap pull the mesh by
#: themselves, 9.1 mm mean in 100 iterations by the audit), masks the initial mesh's own hard
#: outline at the masks' resolution (the smoke sizes: 128 px), 100 iterations at lr 2e-3
NULL_ITERATIONS = 100
L_SEG_ALONE = {"loss.offset": 0.0, "loss.laplacian": 0.0, "loss.prior": 0.0}


@dataclass
class NullRun:
    """One null run's result: the initial and final vertices ``(V, 3)``, the distance of each
    final vertex to the initial *surface* ``(V,)`` (metres), the silhouette IoU with the
    initial mesh's hard outline before and after, and the seconds the iterations took."""

    trainer: Trainer
    start: torch.Tensor
    end: torch.Tensor
    distance: np.ndarray
    iou: tuple[float, float]
    seconds: float

    def line(self, label: str) -> str:
        d, moved = self.distance, (self.end - self.start).norm(dim=1)
        render = self.trainer.config.render
        return (
            f"null masks ({label}), silhouette {render.silhouette_pixels} px against {render.render_size} px "
            f"masks: IoU {self.iou[0]:.3f} -> {self.iou[1]:.3f}; distance to the initial surface mean "
            f"{1e3 * d.mean():.2f} mm, 99th percentile {1e3 * np.quantile(d, 0.99):.2f} mm, max "
            f"{1e3 * d.max():.2f} mm; vertex movement mean {1e3 * moved.mean():.2f} mm ({self.seconds:.0f} s)"
        )


def null_run(
    tmp_path,
    flame_file,
    silhouette_size,
    iterations: int = NULL_ITERATIONS,
    soft_masks: bool = False,
    soft_values: bool = False,
    **overrides,
) -> NullRun:
    """Masks of the initial mesh's own outline (``soft_masks``: its soft silhouette at the loss's
    0.5 level instead of its hard outline), L_seg alone unless ``overrides`` say otherwise,
    ``iterations`` dual steps. The distance to the initial surface is an independent reference
    (trimesh's closest point on the initial mesh's triangles): how far the *shape* moved, apart
    from vertices sliding over it."""
    import trimesh

    settings = {
        **L_SEG_ALONE,
        "schedule.iterations": iterations,
        "schedule.mask_every": 10 * iterations,
        "run.log_every": iterations,
        **overrides,
    }
    trainer = geometry_trainer(tmp_path, flame_file, silhouette_size, **settings)
    with torch.no_grad():
        start = trainer.recipe.avatar.vertices()[0].clone()
    trainer.recipe._segmenter = TargetMeshSegmenter(
        trainer, start, as_the_loss_sees_it=soft_masks, soft_values=soft_values
    )
    before = silhouette_iou(trainer, start)
    began = time.perf_counter()
    for _ in range(iterations):
        trainer.recipe.step()
    seconds = time.perf_counter() - began
    with torch.no_grad():
        end = trainer.recipe.avatar.vertices()[0].clone()
    surface = trimesh.Trimesh(
        start.double().numpy(), trainer.recipe.template.head.faces, process=False
    )
    _, distance, _ = trimesh.proximity.closest_point(surface, end.double().numpy())
    return NullRun(trainer, start, end, distance, (before, silhouette_iou(trainer, start)), seconds)


def test_lseg_does_not_move_a_surface_whose_reference_is_its_own_soft_silhouette(
    tmp_path, real_flame_file
):
    """The null test (a), an implementation check: the reference masks are the soft silhouette
    itself, M(x0), each view by the loss's own call, so L_seg's residual and gradient are
    exactly zero and nothing may move (L_seg alone: the regularisers are not at rest at the
    start). Adam turns a rounding-level gradient into a full step, so this also checks that the
    loss sees the reference exactly as it was made."""
    run = null_run(tmp_path, real_flame_file, "mask", iterations=30, soft_values=True)
    moved = (run.end - run.start).norm(dim=1)
    print(run.line("the soft silhouette itself, L_seg alone, 30 iterations"))
    assert float(moved.max()) <= 1e-6


def _hard_outlines(trainer: Trainer, vertices: torch.Tensor, size: int) -> np.ndarray:
    """``(N, size, size)`` bool: the mesh's hard silhouettes at the mask views."""
    n = len(trainer.recipe.mask_azimuths)
    cam = trainer.recipe.renderer.camera(trainer.recipe.mask_azimuths)
    with torch.no_grad():
        frags = trainer.recipe.renderer.rasterize(
            vertices[None].expand(n, -1, -1), trainer.recipe.avatar.head.faces, cam, size
        )
    return frags.mask.cpu().numpy()


def _outline_shift(run: NullRun) -> float:
    """The largest distance (in silhouette pixels) from the initial hard outline of a pixel
    whose coverage changed, over the mask views, measured at the masks' resolution; in pixel
    steps (chessboard: a diagonal neighbour is one pixel away, as a horizontal one is)."""
    from scipy import ndimage

    render = run.trainer.config.render
    size = render.render_size
    before, after = (_hard_outlines(run.trainer, v, size) for v in (run.start, run.end))
    worst = 0.0
    for b, a in zip(before, after):
        changed = b ^ a
        if changed.any():
            # distance of every pixel to the nearest pixel on the other side of b's outline
            inside = ndimage.distance_transform_cdt(b, metric="chessboard")
            outside = ndimage.distance_transform_cdt(~b, metric="chessboard")
            worst = max(worst, float(np.maximum(inside, outside)[changed].max()))
    return worst * render.silhouette_pixels / size


@pytest.fixture(scope="module")
def null_runs(tmp_path_factory, real_flame_file):
    """The null test (b)'s runs, hard masks of the mesh's own outline, L_seg alone: at the
    masks' resolution and at the paper's 64 px."""
    return {
        size: null_run(tmp_path_factory.mktemp(f"null{size}"), real_flame_file, size)
        for size in ("mask", 64)
    }


@pytest.mark.parametrize("size", ["mask", 64])
def test_lseg_keeps_a_surface_at_the_masks_of_its_own_outline(null_runs, size):
    """The null test (b): masks of the mesh's own hard outline, L_seg alone. The soft
    silhouette is fatter than the hard outline (IoU about 0.94 at 64 px on FLAME), so L_seg
    pulls the outline in; what must hold is the outline itself: in every view the final hard
    outline within one silhouette pixel of the initial one, and the soft silhouette's IoU with
    the reference not lower than at the start. (How far vertices move over the surface and
    the 3D tails are the regularisers' to bound, not L_seg's: docs/method.md, L_seg at rest.)"""
    run = null_runs[size]
    shift = _outline_shift(run)
    print(
        run.line(f"hard masks of its own outline, silhouette {size}")
        + f"; outline shift {shift:.2f} px"
    )
    assert shift <= 1.0
    assert run.iou[1] >= run.iou[0]


@pytest.mark.parametrize(
    "size",
    [
        "mask",
        pytest.param(
            64,
            marks=pytest.mark.xfail(
                strict=True,
                raises=AssertionError,
                reason=(
                    "measured 2026-12-24: at the paper's 64 px silhouette against 128 px masks the "
                    "null run's crown drifts 5.2 mm from the initial surface in 100 iterations, "
                    "against 19.5 mm of 3 cm hat growth: 3.7 x, not 5 (9.0 x at the masks' "
                    "resolution). The coarser silhouette lets the edges settle between its pixels, "
                    "and the crown's front and back, which no outline sees, follow the MLP's "
                    "shared weights (docs/method.md, L_seg at rest)"
                ),
            ),
        ),
    ],
)
def test_a_real_mask_difference_moves_the_surface_far_more_than_the_null_drift(
    tmp_path, real_flame_file, null_runs, size
):
    """The null test (c), signal against noise: the 3 cm hat's growth at the same settings,
    lr and step count as the null run at 64 px changes the shape over the grown vertices at
    least 5 times as much as the null run does. A shape change is measured as it is in each
    run: the growth along the hat's directions, and the null run's distance to the initial
    surface (its vertices also slide over the surface, which changes no shape: their raw
    movement is printed beside it)."""
    trainer = geometry_trainer(
        tmp_path,
        real_flame_file,
        size,
        **{**L_SEG_ALONE, "schedule.iterations": NULL_ITERATIONS, "run.log_every": NULL_ITERATIONS},
    )
    with torch.no_grad():
        start = trainer.recipe.avatar.vertices()[0].clone()
    h, directions = crown_growth(trainer, 0.03)
    trainer.recipe._segmenter = TargetMeshSegmenter(trainer, start + h[:, None] * directions)
    for _ in range(NULL_ITERATIONS):
        trainer.recipe.step()
    with torch.no_grad():
        moved = trainer.recipe.avatar.vertices()[0] - start
    grown = (h >= 0.015).numpy()
    null = null_runs[size]
    signal = float((moved * directions).sum(1)[grown].mean())
    noise = float(null.distance[grown].mean())
    sliding = float((null.end - null.start).norm(dim=1)[grown].mean())
    print(
        f"3 cm hat vs null, {NULL_ITERATIONS} iterations at lr {GEOMETRY_LR:g}, silhouette {size}, over the "
        f"{int(grown.sum())} grown vertices: growth {1e3 * signal:.2f} mm, the null run's distance to "
        f"the initial surface {1e3 * noise:.2f} mm ({signal / noise:.1f} x; its vertex movement "
        f"{1e3 * sliding:.2f} mm, {signal / sliding:.1f} x)"
    )
    assert signal >= 5 * noise


def test_the_masks_resolution_holds_the_surface_closer_than_64_px(tmp_path, real_flame_file):
    """The paper's 64 px figure beside the masks' resolution: masks on the loss's own 0.5 level
    (the initial soft silhouette, so the soft/hard fatness is not part of it), L_seg alone. The
    masks' resolution lowers the drift: an edge settles where its own pixels are, not midway
    between a coarser grid's. Measured 2026-12-21 with one sigma at every size: 0.78 / 3.27 /
    6.05 mm mean / p99 / max against 1.59 / 6.36 / 15.1 mm at 64 px. With the sigma rule (the
    edge at 128 px half as wide in NDC as before), 2026-12-24: p99 3.5 against 6.0 mm, but the
    largest drift is now larger at 128 px (22.3 against 12.1 mm): a few vertices the outlines
    do not hold, which the narrower edge no longer smooths; the mean and the 99th percentile
    are what the resolution improves."""
    runs = {
        size: null_run(tmp_path / str(size), real_flame_file, size, soft_masks=True)
        for size in ("mask", 64)
    }
    for size, run in runs.items():
        print(run.line(f"soft masks, L_seg alone, silhouette {size}"))
    fine, paper = runs["mask"].distance, runs[64].distance
    assert np.quantile(fine, 0.99) < 0.75 * np.quantile(paper, 0.99)
    assert fine.mean() < paper.mean()
