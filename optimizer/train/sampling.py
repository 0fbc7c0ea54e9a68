"""Expressions, poses and view azimuths for each iteration.

**Azimuths** (``run.azimuth_mode``, :func:`sample_azimuths`): ``"range"`` is the paper's,
uniform in ``run.azimuth_range`` ([-30, 30] degrees); ``"full"`` covers the whole circle with
the front weighted: with probability ``run.front_share`` (0.5) uniform in ``run.azimuth_range``,
else uniform in [-180, 180), so that half the views are the frontal views the paper trains
on and the sides and back get the rest (the back, |azimuth| > 135, an eighth of all views).
Elevations are ``run.elevation`` (the paper's 0), or with ``run.elevation_range`` uniform in
it (:func:`sample_elevations`), drawn after the azimuths. The mask views (:func:`mask_azimuths`,
at elevation 0) span the same azimuths: ``mask_views`` evenly over
``azimuth_range`` or over the circle. The prompts each view is guided by (``run.view_prompts``,
``guidance.perp_neg``) are :mod:`optimizer.guidance.prompts`'.

Expression and pose come from a FLAME parameter sequence file (``--sequence``, the faithful
path; ``blender_addon/diffhead_formats/sequence.py`` documents the layout), or from the built-in sampler.

**The paper's data.** Training drew from 1,496 frames of FLAME expression and pose tracked
on the first sample video of Neural Head Avatars (a person talking); that tracking is not
public. To train or evaluate as the paper, track a video of a talking person with a public
FLAME tracker and pass its per-frame parameters as ``--sequence`` (``.npz``, the layout in
``blender_addon/diffhead_formats/sequence.py``). What two trackers write (read from their code):

- VHAP (Qian, FLAME 2023): ``tracked_flame_params_<epoch>.npz`` with ``expr`` ``(T, 100)``,
  ``rotation``, ``neck_pose``, ``jaw_pose`` ``(T, 3)`` and ``eyes_pose`` ``(T, 6)``, all
  axis-angle: the loader reads it as it is (``rotation`` becomes the root joint: the head's
  turn relative to the tracking camera);
- metrical-tracker (Zielonka et al., the MICA project, FLAME 2020): one ``.frame`` file per
  frame (``torch.save``) whose ``flame`` dict holds ``exp`` ``(1, 100)``, ``jaw`` ``(1, 6)``
  and ``eyes`` ``(1, 12)`` as 6D rotations (pytorch3d's ``matrix_to_rotation_6d``), the head
  rotation in the camera; convert the rotations to axis-angle and stack the frames into
  ``expression`` / ``jaw_pose`` / ``eyes_pose``.

Other trackers (DECA / EMOCA, SPECTRE) regress FLAME parameters per frame too: convert them to
these keys. Use a tracker of the same FLAME version as the head: the expression bases of
FLAME 2020 and 2023 differ, so coefficients do not carry over.

**Built-in sampler: a talking-like prior** (:class:`ExpressionPrior`, angles in degrees).
It imitates the statistics of speech rather than covering FLAME's range: the jaw is mostly
near closed and opens now and then, expression energy sits in the leading components, the
neck and eyes move a little. Per draw:

- with probability ``neutral`` (0.1) the neutral face and zero pose;
- expression coefficient ``k`` ~ ``N(0, sigma_k^2)``, ``sigma_k = 1.0 exp(-k / 8.7)``
  (FLAME's components are PCA modes ordered by variance, so the falloff follows them:
  sigma_0 = 1.0, sigma_9 = 0.36, sigma_20 = 0.10; 90 % of the expected energy lies in the
  first 10 components for E = 50 or 100);
- jaw opening (rotation about +x, which opens the mouth) from a mixture: with probability
  ``jaw_closed`` (0.65) a half-normal of 1.5 deg (lips together or nearly), otherwise a
  half-normal of 10 deg truncated at 20 deg (syllables, open vowels); jaw side motion
  ``N(0, 1 deg)`` about y and z;
- neck ``N(0, 3 deg)`` per axis; both eyes looking the same way, ``N(0, 4 deg)`` about x and y;
- no root rotation (the camera orbits instead).

Measured on 20,000 draws (``torch.Generator().manual_seed(0)``, E = 100, neutral draws
included; ``tests/train/test_config_sampling.py`` checks these as statistics): jaw opening
below 5 deg in 80.8 % of draws, p50 / p95 / p99 / max = 1.3 / 13.0 / 17.9 / 20.0 deg;
90.0 % of the expression energy in the first 10 components; std over all draws: neck 2.86 deg
per axis, gaze 3.80 deg, jaw side 0.95 deg (the neutral tenth lowers each from its prior std).
The previous sampler (same seed and size) opened the jaw uniformly in [0, 20] deg (below 5 deg
in 39.8 % of draws, neutral ones included; p95 18.8 deg), had 44.3 % of the expression energy
in the first 10 components (std 0.3 on every later one) and std 6.2 deg neck, 7.7 deg gaze.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor

from diffhead_formats.sequence import FlameSequence, load_sequence

__all__ = [
    "FlameSequence",
    "load_sequence",
    "ExpressionPrior",
    "ExpressionSampler",
    "expression_std",
    "sample_azimuths",
    "sample_elevations",
    "mask_azimuths",
]


def sample_azimuths(
    batch: int,
    mode: str,
    azimuth_range: tuple[float, float],
    front_share: float,
    generator: torch.Generator,
) -> Tensor:
    """``(B,)`` azimuths in degrees (module docstring). ``"range"`` draws exactly as the paper's
    loop always did (one uniform per view), so its runs are unchanged."""
    lo, hi = azimuth_range
    u = torch.rand(batch, generator=generator)
    if mode == "range":
        return lo + (hi - lo) * u
    front = torch.rand(batch, generator=generator) < front_share
    return torch.where(front, lo + (hi - lo) * u, -180.0 + 360.0 * u)


def sample_elevations(
    batch: int,
    elevation: float,
    elevation_range: tuple[float, float] | None,
    generator: torch.Generator,
) -> float | Tensor:
    """``elevation`` for every view (no draw: the paper's runs are unchanged), or ``(B,)``
    degrees uniform in ``elevation_range``."""
    if elevation_range is None:
        return elevation
    lo, hi = elevation_range
    return lo + (hi - lo) * torch.rand(batch, generator=generator)


def mask_azimuths(mode: str, azimuth_range: tuple[float, float], views: int) -> list[float]:
    """The reference mask views: ``views`` azimuths evenly over ``azimuth_range`` (ends
    included: 61 = every degree of [-30, 30]) or, ``"full"``, over the circle (-180 included,
    180 not: the same view)."""
    if mode == "range":
        return torch.linspace(azimuth_range[0], azimuth_range[1], views).tolist()
    return [-180.0 + 360.0 * k / views for k in range(views)]


@dataclasses.dataclass(frozen=True)
class ExpressionPrior:
    """The built-in sampler's numbers (module docstring); angles in degrees."""

    #: share of draws that are the neutral face with zero pose
    neutral: float = 0.1
    #: std of expression component 0
    expression_scale: float = 1.0
    #: e-folding length of the std over the component index
    expression_decay: float = 8.7
    #: share of (non-neutral) draws in the near-closed jaw component
    jaw_closed: float = 0.65
    #: half-normal std of the near-closed jaw opening
    jaw_closed_std: float = 1.5
    #: half-normal std of the open jaw component
    jaw_open_std: float = 10.0
    #: largest jaw opening (the half-normals are truncated here)
    jaw_max: float = 20.0
    #: std of the jaw's side rotations (about y and z)
    jaw_side_std: float = 1.0
    #: std of the neck rotation per axis
    neck_std: float = 3.0
    #: std of the shared gaze about x and y
    gaze_std: float = 4.0


def expression_std(num_expression: int, prior: ExpressionPrior = ExpressionPrior()) -> Tensor:
    """``(E,)`` per-component std ``scale * exp(-k / decay)``."""
    k = torch.arange(num_expression, dtype=torch.float32)
    return prior.expression_scale * torch.exp(-k / prior.expression_decay)


def truncated_half_normal(std: Tensor, maximum: float, u: Tensor) -> Tensor:
    """``|N(0, std^2)|`` conditioned on ``<= maximum``, by inverting its CDF at uniforms ``u``
    (same shape as ``std``): ``std sqrt(2) erfinv(u erf(maximum / (std sqrt(2))))``."""
    s = std * math.sqrt(2.0)
    return s * torch.erfinv(u * torch.erf(maximum / s))


class ExpressionSampler:
    """Draws ``(expression (B, E), pose (B, 5, 3))`` from a sequence or the built-in prior."""

    def __init__(
        self,
        num_expression: int,
        sequence: FlameSequence | None = None,
        prior: ExpressionPrior = ExpressionPrior(),
    ) -> None:
        self.num_expression = num_expression
        self.sequence = sequence
        self.prior = prior

    def sample(self, batch: int, generator: torch.Generator, device=None) -> tuple[Tensor, Tensor]:
        E = self.num_expression
        if self.sequence is not None:
            idx = torch.randint(len(self.sequence), (batch,), generator=generator)
            expr = torch.as_tensor(self.sequence.expression)[idx]
            expr = (
                expr[:, :E]
                if expr.shape[1] >= E
                else torch.cat([expr, expr.new_zeros(batch, E - expr.shape[1])], 1)
            )
            pose = torch.as_tensor(self.sequence.pose)[idx].reshape(batch, 5, 3)
            return expr.to(device), pose.to(device)
        expr, pose = sample_prior(self.prior, E, batch, generator)
        return expr.to(device), pose.to(device)


def sample_prior(
    prior: ExpressionPrior, num_expression: int, batch: int, generator: torch.Generator
) -> tuple[Tensor, Tensor]:
    """``(B, E)`` expressions and ``(B, 5, 3)`` axis-angle poses from ``prior`` (on the CPU)."""

    def randn(*shape):
        return torch.randn(*shape, generator=generator)

    def rand(*shape):
        return torch.rand(*shape, generator=generator)

    deg = math.pi / 180
    expr = randn(batch, num_expression) * expression_std(num_expression, prior)
    pose = torch.zeros(batch, 5, 3)
    pose[:, 1] = randn(batch, 3) * (prior.neck_std * deg)
    closed = rand(batch) < prior.jaw_closed
    std = torch.where(closed, prior.jaw_closed_std, prior.jaw_open_std)
    pose[:, 2, 0] = (
        truncated_half_normal(std, prior.jaw_max, rand(batch)) * deg
    )  # +x opens the mouth
    pose[:, 2, 1:] = randn(batch, 2) * (prior.jaw_side_std * deg)
    gaze = randn(batch, 2) * (prior.gaze_std * deg)
    pose[:, 3, :2] = gaze
    pose[:, 4, :2] = gaze
    neutral = rand(batch) < prior.neutral
    expr = torch.where(neutral[:, None], 0.0, expr)
    pose = torch.where(neutral[:, None, None], 0.0, pose)
    return expr, pose
