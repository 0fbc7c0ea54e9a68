"""Expression presets fitted to each avatar's own expression basis (numpy only).

A preset is a *landmark target*, not a vector of coefficients: "smile" is "the mouth corners
6 mm up and 4 mm out, the lips kept closed". FLAME's expression components differ from head to
head (and the stand-in's from FLAME's), so a fixed coefficient vector means nothing on another
basis, and FLAME's basis may not be shipped. A target in millimetres on MediaPipe's face-mesh
landmarks means the same thing on every head that has a landmark embedding (``avatar.json``
``landmarks``: the FLAME site's embedding given to the run, or ``diffhead landmarks embed``).

:func:`fit_preset` solves for the expression coefficients ``c`` (and, where the preset opens the
jaw, the jaw's angle) that meet the targets in the least-squares sense. For a fixed pose the
landmarks are affine in ``c``: the blend shapes are linear in it, the joints are regressed
linearly from the shaped mesh, and linear blend skinning with fixed rotations is affine in both.
So each jaw angle is one linear solve; the jaw's angle is chosen on a grid of
:data:`JAW_COARSE_DEGREES`, then of :data:`JAW_STEP_DEGREES` around the best. The features a preset does not touch are held: the landmarks of the
lips, each eye and the brows (:data:`FEATURES`) that no target's feature includes stay where the
neutral face has them, with :data:`HOLD_WEIGHT` of the targets' total weight (a smile keeps the
eyes open; the chin and cheeks, which the jaw moves, are free). A small ridge
(:data:`RIDGE`) keeps the solve defined on a basis that cannot move a landmark at all, and
coefficients are bounded by the sliders' range (:data:`COEFFICIENT_LIMIT`). A basis that cannot
reach a target leaves a residual, which the fit reports per target, in millimetres.

Directions are in the head's frame (metres, +Y up, +Z the face's front): ``up``, ``forward``,
and ``out``, away from the face's mid-plane (+X for a landmark on the head's left, -X on its
right), so one target moves both mouth corners outwards.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .bundle import articulate
from .face_mesh import part_points

__all__ = [
    "Move",
    "Gap",
    "Preset",
    "PRESETS",
    "FittedPreset",
    "LandmarkModel",
    "fit_preset",
    "fit_presets",
    "MOUTH_CORNERS",
    "LIPS_INNER",
    "LIPS_OUTER",
    "EYE_LIDS",
    "BROWS",
]

#: MediaPipe face-mesh indices (all of them in the FLAME site's 105-point embedding)
MOUTH_CORNERS = (61, 291)
#: the inner lip line's middle, upper and lower; the outer lip line's
LIPS_INNER = (13, 14)
LIPS_OUTER = (0, 17)
#: each eye's upper and lower lid at the middle: the head's right eye, then its left
EYE_LIDS = {"right": (159, 145), "left": (386, 374)}
#: each brow from outer to inner: the head's right, then its left
BROWS = {"right": (70, 63, 105, 66, 107), "left": (300, 293, 334, 296, 336)}

#: the features a preset touches or holds, by MediaPipe's contour tables
FEATURES: dict[str, tuple[int, ...]] = {
    "lips": part_points("lips"),
    "right_eye": part_points("right_eye"),
    "left_eye": part_points("left_eye"),
    "brows": part_points("right_eyebrow", "left_eyebrow"),
}
#: the held features' rows together weigh this share of the targets' rows
HOLD_WEIGHT = 0.5
#: the ridge on the coefficients, in mm^2 per unit^2 (small: the targets' rows dominate)
RIDGE = 0.05
#: the coefficients' bound: the expression sliders' range
COEFFICIENT_LIMIT = 3.0
#: the jaw's grids, degrees: a coarse one over the preset's range, then a fine one around its best
JAW_COARSE_DEGREES = 2.5
JAW_STEP_DEGREES = 0.5
#: the rig's jaw joint (FLAME's order: global, neck, jaw, left eye, right eye)
JAW = 2


@dataclasses.dataclass(frozen=True)
class Move:
    """Each of ``landmarks`` displaced from its neutral position by (``out``, ``up``,
    ``forward``) millimetres (the module docstring's directions)."""

    landmarks: tuple[int, ...]
    out: float = 0.0
    up: float = 0.0
    forward: float = 0.0
    weight: float = 1.0

    def describe(self) -> str:
        parts = [
            f"{v:+g} mm {k}"
            for k, v in (("out", self.out), ("up", self.up), ("forward", self.forward))
            if v
        ]
        return f"{'/'.join(map(str, self.landmarks))} " + (", ".join(parts) if parts else "held")


@dataclasses.dataclass(frozen=True)
class Gap:
    """The height of landmark ``upper`` above landmark ``lower``, ``mm`` millimetres (an eye's
    aperture, the lips' gap: 0 closes them)."""

    upper: int
    lower: int
    mm: float
    weight: float = 1.0

    def describe(self) -> str:
        return f"gap {self.upper}-{self.lower} {self.mm:g} mm"


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    label: str
    targets: tuple = ()
    #: the jaw's opening searched over [low, high] degrees (about the jaw joint's X axis); (0, 0)
    #: leaves the jaw closed
    jaw_degrees: tuple[float, float] = (0.0, 0.0)


_CORNERS = MOUTH_CORNERS
_R_LIDS, _L_LIDS = EYE_LIDS["right"], EYE_LIDS["left"]
_ALL_BROWS = BROWS["right"] + BROWS["left"]
_LIPS_CLOSED = Move(LIPS_INNER + LIPS_OUTER)  # the lips stay as the neutral face has them

#: the shipped presets. The visemes are the standard mouth shapes of lip sync (the Preston Blair
#: set's AA, EE, OO, F/V and M/B/P)
PRESETS: tuple[Preset, ...] = (
    Preset("neutral", "Neutral"),
    Preset(
        "jaw_open",
        "Jaw Open",
        (Gap(*LIPS_INNER, 20.0), Move(_CORNERS, out=0.0, weight=0.3)),
        jaw_degrees=(0.0, 25.0),
    ),
    Preset("smile", "Smile", (Move(_CORNERS, out=4.0, up=6.0), _LIPS_CLOSED)),
    Preset(
        "frown",
        "Frown",
        (
            Move(_CORNERS, up=-4.0),
            Move((BROWS["right"][-1], BROWS["left"][-1]), out=-2.0, up=-3.0),
            _LIPS_CLOSED,
        ),
    ),
    Preset("blink_left", "Blink Left", (Gap(*_L_LIDS, 0.0), Move(_R_LIDS))),
    Preset("blink_right", "Blink Right", (Gap(*_R_LIDS, 0.0), Move(_L_LIDS))),
    Preset("brows_up", "Brows Up", (Move(_ALL_BROWS, up=6.0),)),
    Preset(
        "viseme_aa",
        "AA",
        (Gap(*LIPS_INNER, 18.0), Move(_CORNERS, out=0.0, weight=0.3)),
        jaw_degrees=(0.0, 25.0),
    ),
    Preset(
        "viseme_ee",
        "EE",
        (Gap(*LIPS_INNER, 5.0), Move(_CORNERS, out=5.0, up=1.0)),
        jaw_degrees=(0.0, 10.0),
    ),
    Preset(
        "viseme_oo",
        "OO",
        (Gap(*LIPS_INNER, 6.0), Move(_CORNERS, out=-8.0), Move(LIPS_OUTER, forward=5.0)),
        jaw_degrees=(0.0, 10.0),
    ),
    Preset(
        "viseme_fv",
        "F/V",
        (
            Move((LIPS_INNER[1], LIPS_OUTER[1]), up=3.0, forward=-3.0),
            Move((LIPS_INNER[0], LIPS_OUTER[0])),
        ),
        jaw_degrees=(0.0, 8.0),
    ),
    Preset(
        "viseme_mbp",
        "M/B/P",
        (Gap(*LIPS_INNER, 0.0), Move(LIPS_OUTER, forward=-1.0), Move(_CORNERS)),
    ),
)


@dataclasses.dataclass
class FittedPreset:
    """A preset on one head: ``expression (E,)`` and the jaw's axis-angle ``jaw (3,)``, with
    each target's residual (what it asked against what the fit reaches, mm)."""

    preset: Preset
    expression: np.ndarray
    jaw: np.ndarray
    #: per target: ``(description, asked mm, reached mm)``; for a Move the displacement's
    #: length, its asked and reached vectors' difference as ``residual_mm``
    targets: list[dict]

    @property
    def pose(self) -> np.ndarray:
        """``(5, 3)`` the rig's pose: the jaw's, the rest zero."""
        pose = np.zeros((5, 3))
        pose[JAW] = self.jaw
        return pose

    @property
    def worst_residual_mm(self) -> float:
        return max((t["residual_mm"] for t in self.targets), default=0.0)


def _landmark_vertices(landmarks: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mediapipe = np.asarray(landmarks["mediapipe"], np.int64)
    vertices = np.asarray(landmarks["vertices"], np.int64)
    bary = np.asarray(landmarks["barycentric"], np.float64)
    return mediapipe, vertices, bary


class LandmarkModel:
    """The embedded landmarks of one rig as an affine function of the expression, per jaw angle:
    ``points(c) = base + basis @ c``, ``(L, 3)`` each, in millimetres."""

    def __init__(self, rig: dict, landmarks: dict) -> None:
        self.rig = rig
        self.mediapipe, self.vertices, self.bary = _landmark_vertices(landmarks)
        self.unique, self.inverse = np.unique(self.vertices.ravel(), return_inverse=True)
        self.E = int(rig["shapedirs"].shape[2])
        self.row = {int(m): i for i, m in enumerate(self.mediapipe)}
        self._at: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self.neutral = self.at_jaw(0.0)[0]

    def at_jaw(self, degrees: float) -> tuple[np.ndarray, np.ndarray]:
        """``(base (L, 3), basis (L, 3, E))`` in mm with the jaw open ``degrees`` (kept: the
        presets search the same angles)."""
        key = round(float(degrees), 6)
        if key not in self._at:
            self._at[key] = self._articulated(key)
        return self._at[key]

    def _articulated(self, degrees: float) -> tuple[np.ndarray, np.ndarray]:
        E = self.E
        expression = np.concatenate([np.zeros((1, E)), np.eye(E)])
        pose = np.zeros((1, 5, 3))
        pose[0, JAW, 0] = np.radians(degrees)
        posed = articulate(self.rig, expression, pose, vertices=self.unique)  # (E+1, U, 3)
        corners = posed[:, self.inverse.reshape(self.vertices.shape)]  # (E+1, L, 3, 3)
        points = np.einsum("blkc,lk->blc", corners, self.bary) * 1000.0
        return points[0], np.moveaxis(points[1:] - points[:1], 0, -1)

    def index(self, mediapipe: int) -> int | None:
        return self.row.get(int(mediapipe))


def _rows(model: LandmarkModel, preset: Preset, base, basis):
    """The weighted least-squares rows ``(M, E)`` and right-hand sides ``(M,)`` of ``preset``
    at one jaw angle."""
    A, b = [], []
    named: set[int] = set()
    for target in preset.targets:
        if isinstance(target, Move):
            for m in target.landmarks:
                i = model.index(m)
                if i is None:
                    continue
                named.add(i)
                side = 1.0 if model.neutral[i, 0] >= 0 else -1.0
                want = model.neutral[i] + np.array([side * target.out, target.up, target.forward])
                w = np.sqrt(target.weight)
                A.append(w * basis[i])
                b.append(w * (want - base[i]))
        else:
            i, j = model.index(target.upper), model.index(target.lower)
            if i is None or j is None:
                continue
            named.update((i, j))
            w = np.sqrt(target.weight)
            A.append(w * (basis[i, 1] - basis[j, 1])[None])
            b.append(w * np.array([target.mm - (base[i, 1] - base[j, 1])]))
    touched = {
        feature
        for feature, points in FEATURES.items()
        if any(int(model.mediapipe[i]) in points for i in named)
    }
    held_points = {m for f, points in FEATURES.items() if f not in touched for m in points}
    hold = [i for i, m in enumerate(model.mediapipe) if int(m) in held_points and i not in named]
    target_rows = sum(len(rows) for rows in b)
    if not target_rows:  # none of the preset's landmarks is embedded: nothing to fit
        return np.zeros((0, model.E)), np.zeros(0)
    if hold:
        w = np.sqrt(HOLD_WEIGHT * target_rows / (3 * len(hold)))
        A.append(w * basis[hold].reshape(-1, model.E))
        b.append(w * (model.neutral[hold] - base[hold]).ravel())
    return np.concatenate(A), np.concatenate(b)


def _bounded_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Ridge least squares with ``|c| <= COEFFICIENT_LIMIT``: components that leave the bound
    are fixed at it and the rest solved again (an active set, a few rounds)."""
    E = A.shape[1]
    fixed = np.zeros(E, bool)
    c = np.zeros(E)
    for _ in range(E + 1):
        free = ~fixed
        rhs = b - A[:, fixed] @ c[fixed]
        Af = A[:, free]
        c_free = np.linalg.solve(Af.T @ Af + RIDGE * np.eye(free.sum()), Af.T @ rhs)
        c[free] = c_free
        out = free & (np.abs(c) > COEFFICIENT_LIMIT)
        if not out.any():
            break
        c[out] = np.clip(c[out], -COEFFICIENT_LIMIT, COEFFICIENT_LIMIT)
        fixed |= out
    return c


def _report(model: LandmarkModel, preset: Preset, points: np.ndarray) -> list[dict]:
    out = []
    for target in preset.targets:
        if isinstance(target, Move):
            rows = [model.index(m) for m in target.landmarks if model.index(m) is not None]
            asked, reached, residual = [], [], []
            for i in rows:
                side = 1.0 if model.neutral[i, 0] >= 0 else -1.0
                want = np.array([side * target.out, target.up, target.forward])
                got = points[i] - model.neutral[i]
                asked.append(np.linalg.norm(want))
                reached.append(float(got @ want / np.linalg.norm(want)) if np.any(want) else 0.0)
                residual.append(np.linalg.norm(got - want))
            out.append(
                {
                    "target": target.describe(),
                    "asked_mm": float(np.mean(asked)) if asked else 0.0,
                    "reached_mm": float(np.mean(reached)) if reached else 0.0,
                    "residual_mm": float(np.mean(residual)) if residual else 0.0,
                    "landmarks": len(rows),
                }
            )
        else:
            i, j = model.index(target.upper), model.index(target.lower)
            reached = (
                float(points[i, 1] - points[j, 1])
                if i is not None and j is not None
                else float("nan")
            )
            out.append(
                {
                    "target": target.describe(),
                    "asked_mm": target.mm,
                    "reached_mm": reached,
                    "residual_mm": abs(reached - target.mm),
                    "landmarks": 2 if i is not None and j is not None else 0,
                }
            )
    return out


def fit_preset(
    rig: dict, landmarks: dict, preset: Preset, model: LandmarkModel | None = None
) -> FittedPreset:
    """``preset`` fitted on ``rig`` (a bundle's ``avatar.npz`` arrays) through ``landmarks``
    (``avatar.json``'s ``landmarks``: ``mediapipe``, ``vertices``, ``barycentric``)."""
    model = model or LandmarkModel(rig, landmarks)
    lo, hi = preset.jaw_degrees

    def solve(angle: float):
        base, basis = model.at_jaw(angle)
        A, b = _rows(model, preset, base, basis)
        if not len(b):  # neutral, or nothing embedded to fit
            return 0.0, angle, np.zeros(model.E), base
        c = _bounded_solve(A, b)
        return float(np.sum((A @ c - b) ** 2) + RIDGE * c @ c), angle, c, base + basis @ c

    # the jaw's angle: a coarse grid, then the fine one around its best
    coarse = JAW_COARSE_DEGREES
    grid = np.unique(np.append(np.arange(lo, hi, coarse), hi)) if hi > lo else np.array([lo])
    best = min((solve(float(a)) for a in grid), key=lambda r: r[0])
    fine = np.arange(best[1] - coarse, best[1] + coarse + 1e-9, JAW_STEP_DEGREES)
    fine = [float(a) for a in fine if lo - 1e-9 <= a <= hi + 1e-9 and hi > lo]
    best = min([best, *(solve(a) for a in fine)], key=lambda r: r[0])
    _, angle, c, points = best
    jaw = np.array([np.radians(angle), 0.0, 0.0])
    return FittedPreset(preset, c, jaw, _report(model, preset, points))


def fit_presets(rig: dict, landmarks: dict, presets=PRESETS) -> list[FittedPreset]:
    """Every preset fitted on one head (the landmark model built once)."""
    model = LandmarkModel(rig, landmarks)
    return [fit_preset(rig, landmarks, p, model) for p in presets]
