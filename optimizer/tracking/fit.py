"""Fitting FLAME to detected face-mesh points: a perspective camera, the neck, jaw and eye
rotations and the expression of every frame, the identity once.

The head is articulated only at the vertices the landmark embedding uses
(:class:`LandmarkHead`: FLAME's blend shapes, correctives and skinning on that subset, the
joints regressed from the whole shaped mesh through precomputed sums), so a frame costs a few
thousand vertices whatever the mesh. The camera looks down -Z from the origin (image x right,
y down, pixel centres at integers as the detector gives them), its vertical field of view
stated (``TrackConfig.fov``); the head stands at a translation per frame and turns at the neck
(the root stays at rest, as an avatar's body does not exist). The energy per frame:

- the robust reprojection error of the embedded points (``sqrt(r^2 + c^2) - c`` in pixels,
  ``c = TrackConfig.robust_px``), the face oval's points left out (the detector puts them on
  whatever outline a view shows), the iris centres moving the eyes;
- small Gaussian priors on the expression and identity coefficients and the rotations;
- optionally, temporal smoothing: ``smoothing`` times the squared change of every parameter
  between neighbouring frames.

Everything is fitted at once over all frames (Adam), first the rigid pose, then everything.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import Tensor

from ..head import lbs as lbs_math
from ..head.flame_file import HeadArrays
from ..landmarks.embedding import LEFT_PUPIL, RIGHT_PUPIL, LandmarkEmbedding

#: the fit's arithmetic: float32 fits to the same pixel as float64 and runs up to 2.6 times
#: faster on a few frames (16 frames: 15.1 against 5.7 frames/s at 120 steps; 200 frames: 21.1
#: against 19.7; measured 2026-12-25)
DTYPE = torch.float32

__all__ = ["TrackConfig", "LandmarkHead", "Camera", "FitResult", "fit_frames", "OVAL"]

#: MediaPipe's face-oval points (FACEMESH_FACE_OVAL): left out of the fit
OVAL = frozenset(
    (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377,
     152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109)
)  # fmt: skip


@dataclasses.dataclass
class TrackConfig:
    fov: float = 30.0  # the camera's vertical field of view, degrees
    expression: int = 50  # expression components fitted (at most the head's)
    identity: int = 0  # identity components fitted once, shared by every frame (0: none)
    smoothing: float = 0.0  # temporal smoothing: weight of the squared change between frames
    robust_px: float = 3.0  # the robust error's scale, pixels at the image's size
    #: Adam steps of the full fit (the rigid stage takes a third as many). 120: 2.5 times the
    #: speed of 300 for 0.03 px more reprojection on the known-answer video and 0.1 px on the
    #: astronaut (docs/tracking.md, Speed)
    steps: int = 120
    lr: float = 0.02
    expression_prior: float = 1e-3  # weight of |psi|^2 (coefficients in units of sigma)
    identity_prior: float = 1e-3
    rotation_prior: float = 1e-3  # weight of the jaw's and eyes' |axis-angle|^2

    def validate(self) -> TrackConfig:
        if not 1.0 <= self.fov <= 150.0:
            raise ValueError(f"--fov {self.fov}: a field of view in degrees between 1 and 150")
        for name in ("smoothing", "robust_px", "expression_prior", "identity_prior"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be a non-negative number, got {getattr(self, name)}")
        if self.expression < 0 or self.identity < 0 or self.steps < 1:
            raise ValueError("expression and identity must be >= 0, steps >= 1")
        return self


class LandmarkHead:
    """A FLAME-layout head articulated at its landmarks only: ``(B, L, 3)`` points for
    ``(B, S + E)`` coefficients and ``(B, J, 3)`` axis-angles (FLAME's LBS on the subset)."""

    def __init__(self, arrays: HeadArrays, embedding: LandmarkEmbedding, E: int, S: int) -> None:
        f64 = DTYPE
        used, inverse = np.unique(embedding.vertices, return_inverse=True)
        dirs = np.concatenate([arrays.shapedirs[:, :, :S], arrays.exprdirs[:, :, :E]], axis=2)
        self.num_shape, self.num_expression = S, E
        self.v = torch.as_tensor(arrays.v_template[used], dtype=f64)
        self.dirs = torch.as_tensor(dirs[used], dtype=f64)
        self.posedirs = torch.as_tensor(arrays.posedirs[used], dtype=f64)
        self.weights = torch.as_tensor(arrays.weights[used], dtype=f64)
        J = torch.as_tensor(arrays.J_regressor, dtype=f64)
        self.joints0 = J @ torch.as_tensor(arrays.v_template, dtype=f64)
        self.joint_dirs = torch.einsum("jv,vck->jck", J, torch.as_tensor(dirs, dtype=f64))
        self.parents = [int(p) for p in arrays.parents]
        self.index = torch.as_tensor(inverse.reshape(embedding.vertices.shape), dtype=torch.long)
        self.barycentric = torch.as_tensor(embedding.barycentric, dtype=f64)
        self.mediapipe = np.asarray(embedding.mediapipe)

    def points(self, coefficients: Tensor, pose: Tensor) -> Tensor:
        shaped = self.v + torch.einsum("bk,vck->bvc", coefficients, self.dirs)
        joints = self.joints0 + torch.einsum("bk,jck->bjc", coefficients, self.joint_dirs)
        rotations = lbs_math.axis_angle_to_matrix(pose)
        feature = lbs_math.pose_feature(rotations)
        posed = shaped + torch.einsum("bp,vcp->bvc", feature, self.posedirs)
        _, transforms = lbs_math.rigid_transforms(rotations, joints, self.parents)
        skinned = lbs_math.skin(posed, self.weights, transforms)
        return (skinned[:, self.index] * self.barycentric[None, :, :, None]).sum(2)


@dataclasses.dataclass
class Camera:
    """A pinhole looking down -Z from the origin: ``focal`` pixels, principal point ``centre``."""

    focal: float
    centre: tuple[float, float]

    @classmethod
    def for_image(cls, width: int, height: int, fov: float) -> Camera:
        focal = 0.5 * height / math.tan(math.radians(fov) / 2)
        return cls(focal, ((width - 1) / 2, (height - 1) / 2))

    def project(self, points: Tensor) -> Tensor:
        """``(..., 3)`` camera-space points -> ``(..., 2)`` pixels (column, row)."""
        depth = (-points[..., 2]).clamp_min(1e-4)
        u = self.centre[0] + self.focal * points[..., 0] / depth
        v = self.centre[1] - self.focal * points[..., 1] / depth
        return torch.stack([u, v], -1)


@dataclasses.dataclass
class FitResult:
    expression: np.ndarray  # (T, E) float32
    pose: np.ndarray  # (T, 15) float32: root (0), neck, jaw, left eye, right eye
    translation: np.ndarray  # (T, 3) the head's place in camera space, metres
    shape: np.ndarray  # (S,) the identity fitted (empty when none was)
    error_px: np.ndarray  # (T, L) reprojection error of each point (NaN where not detected)
    mediapipe: np.ndarray  # (L,) the face-mesh index of each point


def _initial_translation(head: LandmarkHead, detected: np.ndarray, camera: Camera) -> np.ndarray:
    """``(T, 3)``: the head placed so that its landmarks' spread and centre match the detection's."""
    rest = head.points(
        torch.zeros(1, head.dirs.shape[2], dtype=DTYPE),
        torch.zeros(1, 5, 3, dtype=DTYPE),
    )[0].numpy()
    model_spread = np.linalg.norm(rest[:, :2] - rest[:, :2].mean(0), axis=1).mean()
    out = np.zeros((len(detected), 3))
    for t, points in enumerate(detected):
        spread = np.linalg.norm(points - points.mean(0), axis=1).mean()
        depth = camera.focal * model_spread / max(spread, 1e-6)
        centre = points.mean(0)
        out[t] = [
            (centre[0] - camera.centre[0]) * depth / camera.focal - rest[:, 0].mean(),
            -(centre[1] - camera.centre[1]) * depth / camera.focal - rest[:, 1].mean(),
            -depth - rest[:, 2].mean(),
        ]
    return out


def fit_frames(
    arrays: HeadArrays,
    embedding: LandmarkEmbedding,
    detected: np.ndarray,
    size: tuple[int, int],
    config: TrackConfig,
    progress=None,
) -> FitResult:
    """Fit every frame of ``detected (T, 478, 2)`` (pixels of ``size = (width, height)`` images;
    every frame has a face) through ``embedding`` on the head ``arrays``."""
    config = config.validate()
    T = len(detected)
    E = min(config.expression, arrays.exprdirs.shape[2])
    S = min(config.identity, arrays.shapedirs.shape[2])
    head = LandmarkHead(arrays, embedding, E, S)
    camera = Camera.for_image(*size, config.fov)
    index = head.mediapipe
    if index.max() >= detected.shape[1]:
        raise ValueError(
            f"the embedding names face-mesh point {index.max()}, the detection has {detected.shape[1]}"
        )
    target = torch.as_tensor(detected[:, index], dtype=DTYPE)  # (T, L, 2)
    weight = torch.tensor([0.0 if int(i) in OVAL else 1.0 for i in index], dtype=DTYPE)
    pupils = torch.tensor([int(i) in (RIGHT_PUPIL, LEFT_PUPIL) for i in index])
    f64 = DTYPE
    translation = torch.tensor(
        _initial_translation(head, detected[:, index], camera), dtype=f64, requires_grad=True
    )
    neck = torch.zeros(T, 3, dtype=f64, requires_grad=True)
    jaw = torch.zeros(T, 3, dtype=f64, requires_grad=True)
    # the eyes turn about x and y only: a pupil is one point, and a twist about the line of
    # sight moves nothing the detector sees
    eyes_xy = torch.zeros(T, 2, 2, dtype=f64, requires_grad=True)
    psi = torch.zeros(T, E, dtype=f64, requires_grad=True)
    beta = torch.zeros(S, dtype=f64, requires_grad=True)
    c = config.robust_px

    def pose_of() -> Tensor:
        eyes = torch.cat([eyes_xy, torch.zeros(T, 2, 1, dtype=f64)], 2)
        return torch.cat([torch.zeros(T, 1, 3, dtype=f64), neck[:, None], jaw[:, None], eyes], 1)

    def energy(rigid: bool) -> tuple[Tensor, Tensor]:
        coefficients = torch.cat([beta.expand(T, S), psi], 1)
        points = head.points(coefficients, pose_of()) + translation[:, None]
        residual = (camera.project(points) - target).norm(dim=-1)  # (T, L)
        w = weight * (~pupils if rigid else torch.ones_like(pupils)).to(f64)
        data = ((residual**2 + c * c).sqrt() - c) * w
        total = data.sum() / w.sum().clamp_min(1.0)
        if not rigid:
            total = total + config.expression_prior * psi.square().sum() / T
            total = total + config.identity_prior * beta.square().sum()
            rotations = jaw.square().sum() + eyes_xy.square().sum()
            total = total + config.rotation_prior * rotations / T
        if config.smoothing > 0 and T > 1:
            for x in (translation, neck, jaw, eyes_xy, psi):
                total = total + config.smoothing * (x[1:] - x[:-1]).square().sum() / (T - 1)
        return total, residual

    stages = [(True, [translation, neck], max(1, config.steps // 3))]
    everything = [translation, neck, jaw, eyes_xy, psi] + ([beta] if S else [])
    stages.append((False, everything, config.steps))
    done, total_steps = 0, sum(n for _, _, n in stages)
    for rigid, parameters, steps in stages:
        optimiser = torch.optim.Adam(parameters, lr=config.lr)
        for _ in range(steps):
            optimiser.zero_grad(set_to_none=True)
            loss, _ = energy(rigid)
            loss.backward()
            with torch.no_grad():  # a translation in metres moves a pixel far more than an angle
                translation.grad *= 0.05
            optimiser.step()
            done += 1
            if progress is not None:
                progress(done, total_steps)
    with torch.no_grad():
        _, residual = energy(False)
        pose = pose_of()
    return FitResult(
        expression=psi.detach().numpy().astype(np.float32),
        pose=pose.reshape(T, 15).numpy().astype(np.float32),
        translation=translation.detach().numpy(),
        shape=beta.detach().numpy().astype(np.float32),
        error_px=residual.numpy(),
        mediapipe=index,
    )
