"""A procedural stand-in head in FLAME's layout, so everything runs without the licensed model.

It is not FLAME, but it has everything FLAME has, at FLAME's scale and in FLAME's frame
(metres, Y up, face towards +Z, eyes about 23 mm above the origin):

- a closed-top head with an open neck (a latitude-longitude surface with a nose, brows,
  eye sockets, lips, chin and ears) plus two separate eyeball spheres: 4,353 vertices, 8,620 faces;
- 5 joints in FLAME's tree (root -> neck -> jaw, left eye, right eye), a ``J_regressor`` that
  averages vertex sets (rings of the neck, the jaw hinges, the eyeballs), smooth skinning
  weights;
- 50 identity components (global scales and smooth random fields) and 24 expression
  components (jaw open, smile, brow raise, blinks, pucker, ... see ``EXPRESSION_NAMES``);
- 36 pose correctives (smooth fields around the neck, jaw and eyes);
- per-corner UVs (``vt``/``ft``) with a seam at the back of the head.

``write_standin_head(path)`` writes it as a FLAME-style pickle (plain numpy arrays, scipy
sparse ``J_regressor``, plus ``num_shape``) that plain ``pickle`` and ``smplx.lbs`` can use.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..atomic import atomic_write
from .flame_file import HeadArrays, arrays_from_mapping

__all__ = [
    "EXPRESSION_NAMES",
    "NUM_SHAPE",
    "build_standin_head",
    "standin_head_arrays",
    "write_standin_head",
]

NUM_SHAPE = 50
ROWS, COLS = 52, 76  # latitude rings below the top pole, vertices per ring
#: the rings' spacing exponent (``_head_surface``): 0.45 gives a crown margin of 2.97 cm, FLAME's is 3.0 cm
CROWN_POWER = 0.45
EYE_ROWS, EYE_COLS = 12, 18
EYE_RADIUS = 0.0125
EYE_CENTRES = np.array([[0.031, 0.023, 0.030], [-0.031, 0.023, 0.030]])  # left (+x), right

# (name, centre x, centre y, sigma x, sigma y, displacement per unit (dx, dy, dz) in metres, mirror)
# mirror=True adds the same bump at -x with dx negated (a symmetric expression)
_BUMPS = [
    ("smile", 0.024, -0.043, 0.010, 0.008, (0.003, 0.004, -0.002), True),
    ("brow_raise", 0.022, 0.045, 0.022, 0.010, (0.0, 0.004, 0.0), True),
    ("blink_left", 0.031, 0.032, 0.012, 0.006, (0.0, -0.004, 0.001), False),
    ("blink_right", -0.031, 0.032, 0.012, 0.006, (0.0, -0.004, 0.001), False),
    ("frown", 0.014, 0.040, 0.010, 0.008, (-0.002, -0.003, 0.001), True),
    ("pucker", 0.0, -0.043, 0.014, 0.010, (0.0, 0.0, 0.005), False),
    ("mouth_left", 0.0, -0.043, 0.022, 0.010, (0.004, 0.0, 0.0), False),
    ("mouth_right", 0.0, -0.043, 0.022, 0.010, (-0.004, 0.0, 0.0), False),
    ("cheek_puff", 0.040, -0.015, 0.014, 0.016, (0.004, 0.0, 0.003), True),
    ("nose_wrinkle", 0.0, 0.005, 0.010, 0.010, (0.0, 0.003, 0.001), False),
    ("upper_lip_raise", 0.0, -0.035, 0.016, 0.005, (0.0, 0.003, 0.001), False),
    ("lower_lip_drop", 0.0, -0.052, 0.016, 0.005, (0.0, -0.003, 0.001), False),
    ("mouth_stretch", 0.026, -0.043, 0.010, 0.010, (0.004, -0.001, -0.001), True),
    ("squint_left", 0.031, 0.012, 0.012, 0.006, (0.0, 0.003, 0.001), False),
    ("squint_right", -0.031, 0.012, 0.012, 0.006, (0.0, 0.003, 0.001), False),
    ("brow_raise_left", 0.030, 0.045, 0.014, 0.010, (0.0, 0.004, 0.0), False),
    ("brow_raise_right", -0.030, 0.045, 0.014, 0.010, (0.0, 0.004, 0.0), False),
    ("cheek_suck", 0.038, -0.020, 0.012, 0.014, (-0.003, 0.0, -0.002), True),
    ("chin_raise", 0.0, -0.070, 0.018, 0.010, (0.0, 0.003, 0.002), False),
    ("nostril_flare", 0.010, -0.008, 0.005, 0.005, (0.002, 0.0, 0.0), True),
    ("lip_funnel", 0.0, -0.043, 0.020, 0.012, (0.0, 0.0, 0.003), False),
    ("lips_press", 0.0, -0.043, 0.018, 0.004, (0.0, 0.0, -0.002), False),
    ("jaw_forward", 0.0, -0.065, 0.040, 0.020, (0.0, 0.0, 0.004), False),
]
EXPRESSION_NAMES = ("jaw_open",) + tuple(b[0] for b in _BUMPS)


def _smoothstep(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    t = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _gauss(a: np.ndarray, centre: float, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((a - centre) / sigma) ** 2)


def _head_surface() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rest vertices of the head, the latitude parameter s and the azimuth phi per vertex."""
    # 0 at the crown, 1 at the neck cut. The rings are spaced as s = (k / ROWS) ** CROWN_POWER:
    # sparse over the crown (as FLAME's scalp is coarse) and dense down the neck, the face's
    # spacing about uniform's. Why: the template's enlargement (negative-strength smoothing,
    # template.py) grows a surface by an amount set by its edge lengths; with uniform rings the
    # enlarged crown stood 0.60 cm above the stand-in's own, against 3.0 cm on FLAME's real
    # topology, too little for the toy world's hat to show at 128 px
    s = (np.arange(1, ROWS + 1) / ROWS) ** CROWN_POWER
    phi = -np.pi + 2 * np.pi * np.arange(COLS) / COLS  # 0 = front (+Z)
    S, P = np.meshgrid(s, phi, indexing="ij")
    s_head = 0.72
    theta = np.minimum(S / s_head, 1.0) * 2.25
    centre_y, centre_z = 0.012, -0.03
    rx, ry, rz = 0.077, 0.115, 0.098
    x = rx * np.sin(theta) * np.sin(P)
    y = centre_y + ry * np.cos(theta)
    z = centre_z + rz * np.sin(theta) * np.cos(P)
    # below the head ring the surface runs down to the neck cut, narrowing to the neck
    t = np.clip((S - s_head) / (1 - s_head), 0, 1)
    ring_x, ring_z, ring_y = rx * np.sin(2.25), rz * np.sin(2.25), centre_y + ry * np.cos(2.25)
    blend = _smoothstep(t, 0.0, 0.6)
    neck_rx = (1 - blend) * ring_x + blend * 0.056
    neck_rz = (1 - blend) * ring_z + blend * 0.058
    neck = t > 0
    x = np.where(neck, neck_rx * np.sin(P), x)
    z = np.where(neck, -0.032 + (1 - blend) * 0.002 + neck_rz * np.cos(P), z)
    y = np.where(neck, ring_y + t * (-0.19 - ring_y), y)
    verts = np.stack([x, y, z], -1).reshape(-1, 3)
    S, P = S.ravel(), P.ravel()

    # facial features as displacements along the horizontal outward direction
    radial = np.stack([np.sin(P), np.zeros_like(P), np.cos(P)], -1)
    X, Y = verts[:, 0], verts[:, 1]
    front = _smoothstep(np.cos(P), 0.3, 0.8)
    h = np.zeros(len(verts))
    h += 0.021 * _gauss(X, 0, 0.009) * _gauss(Y, -0.004, 0.016)  # nose
    h += 0.008 * _gauss(X, 0, 0.006) * _gauss(Y, 0.022, 0.012)  # nose bridge
    h -= (
        0.019 * (_gauss(X, 0.031, 0.011) + _gauss(X, -0.031, 0.011)) * _gauss(Y, 0.023, 0.009)
    )  # sockets
    h += 0.005 * _gauss(Y, 0.042, 0.006) * _gauss(X, 0, 0.03)  # brow ridge
    h += (
        0.006 * (_gauss(X, 0.04, 0.012) + _gauss(X, -0.04, 0.012)) * _gauss(Y, -0.012, 0.012)
    )  # cheeks
    h += 0.004 * _gauss(X, 0, 0.014) * (_gauss(Y, -0.036, 0.004) + _gauss(Y, -0.051, 0.005))  # lips
    h -= 0.003 * _gauss(X, 0, 0.02) * _gauss(Y, -0.0435, 0.0018)  # mouth line
    h += 0.014 * _gauss(X, 0, 0.016) * _gauss(Y, -0.078, 0.012)  # chin
    h -= 0.010 * _gauss(X, 0, 0.03) * _gauss(Y, -0.105, 0.012)  # under the chin
    side = np.abs(np.sin(P)) ** 8 * _gauss(Y, 0.004, 0.022) * _gauss(np.cos(P), 0.0, 0.25)
    verts = verts + (h * front + 0.016 * side)[:, None] * radial
    return np.concatenate([[[0.0, centre_y + ry, centre_z]], verts]), S, P


def _lat_long_faces(rows: int, cols: int, first: int, top: int, bottom: int | None) -> np.ndarray:
    """Triangles of a latitude-longitude grid ``rows x cols`` starting at vertex ``first``, a
    fan to the ``top`` pole and (when given) to a ``bottom`` pole; counter-clockwise from outside."""
    idx = first + np.arange(rows * cols).reshape(rows, cols)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.full(cols, top), nxt[0], idx[0]], 1)]
    a, b, c, d = idx[:-1], nxt[:-1], idx[1:], nxt[1:]
    faces += [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)]
    if bottom is not None:
        faces.append(np.stack([np.full(cols, bottom), idx[-1], nxt[-1]], 1))
    return np.concatenate(faces)


def _eyeball_unit_sphere() -> np.ndarray:
    """``(N, 3)``: a latitude-longitude unit sphere with a pole at the front (+Z), poles first and last."""
    lat = np.arange(1, EYE_ROWS) / EYE_ROWS * np.pi
    lon = 2 * np.pi * np.arange(EYE_COLS) / EYE_COLS
    T, L = np.meshgrid(lat, lon, indexing="ij")
    unit = np.stack([np.sin(T) * np.cos(L), np.sin(T) * np.sin(L), np.cos(T)], -1).reshape(-1, 3)
    return np.concatenate([[[0, 0, 1.0]], unit, [[0, 0, -1.0]]])


def _standin_faces(n_head: int, n_eye: int) -> np.ndarray:
    """The head's and the two eyeballs' triangles, outward normals."""
    faces = [_lat_long_faces(ROWS, COLS, 1, 0, None)[:, ::-1]]
    for k in range(2):
        first = n_head + k * n_eye
        f = _lat_long_faces(EYE_ROWS - 1, EYE_COLS, first + 1, first, first + n_eye - 1)
        faces.append(f[:, ::-1])
    return np.concatenate(faces)


def _grid_uv(
    rows: int, cols: int, box, first_uv: int, with_bottom: bool
) -> tuple[np.ndarray, np.ndarray]:
    """UVs of a latitude-longitude grid in ``box`` (u0, v0, u1, v1): a seam column, a row of
    pole corners at the top (and the bottom); ``(vt, ft)``, ``ft`` from ``first_uv``."""
    u0, v0, u1, v1 = box
    n_lat = rows + (2 if with_bottom else 1)
    us = u0 + (u1 - u0) * np.arange(cols + 1) / cols
    vs = v1 - (v1 - v0) * np.arange(1, rows + 1) / (n_lat - 1)
    grid = np.stack(np.meshgrid(us, vs, indexing="xy"), -1).reshape(-1, 2)
    top = np.stack([u0 + (u1 - u0) * (np.arange(cols) + 0.5) / cols, np.full(cols, v1)], 1)
    parts, ft = [grid, top], []
    gidx = first_uv + np.arange(rows * (cols + 1)).reshape(rows, cols + 1)
    tidx = first_uv + len(grid) + np.arange(cols)
    a, b = gidx[:, :-1], gidx[:, 1:]
    ft.append(np.stack([tidx, b[0], a[0]], 1))
    ft.append(np.stack([a[:-1], b[:-1], a[1:]], -1).reshape(-1, 3))
    ft.append(np.stack([b[:-1], b[1:], a[1:]], -1).reshape(-1, 3))
    if with_bottom:
        bot = np.stack([u0 + (u1 - u0) * (np.arange(cols) + 0.5) / cols, np.full(cols, v0)], 1)
        bidx = first_uv + len(grid) + cols + np.arange(cols)
        parts.append(bot)
        ft.append(np.stack([bidx, a[-1], b[-1]], 1))
    return np.concatenate(parts), np.concatenate(ft)


def _standin_uvs() -> tuple[np.ndarray, np.ndarray]:
    """``(vt, ft)``: the head in [0, 1] x [0.12, 1], seam at the back; the eyeballs in two small boxes."""
    vt_parts, ft_parts, n_uv = [], [], 0
    boxes = [
        ((0.0, 0.12, 1.0, 1.0), False),
        ((0.0, 0.0, 0.1, 0.1), True),
        ((0.12, 0.0, 0.22, 0.1), True),
    ]
    for (box, bottom), rows, cols in zip(
        boxes, (ROWS, EYE_ROWS - 1, EYE_ROWS - 1), (COLS, EYE_COLS, EYE_COLS)
    ):
        vt, ft = _grid_uv(rows, cols, box, n_uv, bottom)
        vt_parts.append(vt)
        ft_parts.append(ft)
        n_uv += len(vt)
    return np.concatenate(vt_parts), np.concatenate([part[:, ::-1] for part in ft_parts])


def _joint_regressor(
    head: np.ndarray, V: int, n_head: int, n_eye: int, is_head, P_all, y
) -> np.ndarray:
    """``(5, V)``: root = the neck cut (two bottom rings), neck = the ring at y ~ -0.07, jaw =
    a hinge line below the ears, each eye its eyeball's mean."""
    ring_y = np.array([head[1 + r * COLS : 1 + (r + 1) * COLS, 1].mean() for r in range(ROWS)])
    J_regressor = np.zeros((5, V))
    bottom_rings = np.arange(1 + (ROWS - 2) * COLS, 1 + ROWS * COLS)
    J_regressor[0, bottom_rings] = 1.0 / len(bottom_rings)
    neck_ring = int(np.argmin(np.abs(ring_y + 0.07)))
    neck_idx = np.arange(1 + neck_ring * COLS, 1 + (neck_ring + 1) * COLS)
    J_regressor[1, neck_idx] = 1.0 / len(neck_idx)
    hinge = is_head & (np.abs(np.abs(np.sin(P_all)) - 1) < 0.02) & (np.abs(y + 0.02) < 0.012)
    J_regressor[2, hinge] = 1.0 / hinge.sum()
    for k in range(2):
        sel = np.arange(n_head + k * n_eye, n_head + (k + 1) * n_eye)
        J_regressor[3 + k, sel] = 1.0 / n_eye
    return J_regressor


def _skinning_weights(
    V: int, n_head: int, n_eye: int, is_head, y, cosp
) -> tuple[np.ndarray, np.ndarray]:
    """``(weights (V, 5), w_jaw (V,))``: eyes rigid; the jaw on the lower face; the root at the
    neck base; the neck elsewhere."""
    weights = np.zeros((V, 5))
    w_root = is_head * _smoothstep(-y, 0.12, 0.175)
    w_jaw = (
        is_head
        * _smoothstep(-y, 0.046, 0.062)
        * _smoothstep(cosp, 0.05, 0.5)
        * (1 - _smoothstep(-y, 0.095, 0.12))
    )
    w_jaw = np.minimum(w_jaw, 1 - w_root)
    weights[:, 0] = w_root
    weights[:, 2] = w_jaw
    weights[:, 1] = is_head * (1 - w_root - w_jaw)
    weights[n_head : n_head + n_eye, 3] = 1.0
    weights[n_head + n_eye :, 4] = 1.0
    return weights, w_jaw


def _expression_dirs(v_template: np.ndarray, is_head, cosp, S_all, w_jaw) -> np.ndarray:
    """``(V, 3, E)``: jaw open, then Gaussian bumps on the face front (:data:`_BUMPS`)."""
    V = len(v_template)
    X, Y = v_template[:, 0], v_template[:, 1]
    front = is_head * _smoothstep(cosp, 0.2, 0.7) * (S_all < 0.9)
    exprdirs = np.zeros((V, 3, len(EXPRESSION_NAMES)))
    exprdirs[:, :, 0] = (w_jaw * front)[:, None] * np.array([0.0, -0.009, -0.003])
    for k, (_, cx, cy, sx, sy, d, mirror) in enumerate(_BUMPS, start=1):
        d = np.array(d)
        field = (_gauss(X, cx, sx) * _gauss(Y, cy, sy) * front)[:, None] * d
        if mirror:
            field = field + (_gauss(X, -cx, sx) * _gauss(Y, cy, sy) * front)[:, None] * (
                d * [-1, 1, 1]
            )
        exprdirs[:, :, k] = field
    return exprdirs


def _identity_dirs(
    v_template: np.ndarray, n_head: int, n_eye: int, rng: np.random.Generator
) -> np.ndarray:
    """``(V, 3, NUM_SHAPE)``: three global scales, then smooth random fields along the radial
    direction; the eyeballs move rigidly with the field around them."""
    V = len(v_template)
    centre = np.array([0.0, 0.0, -0.03])
    radial = v_template - centre
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    shapedirs = np.zeros((V, 3, NUM_SHAPE))
    for axis in range(3):
        shapedirs[:, axis, axis] = 0.03 * (v_template[:, axis] - centre[axis])
    for k in range(3, NUM_SHAPE):
        freq = rng.normal(size=(3, 3)) * 18.0
        phase = rng.uniform(0, 2 * np.pi, size=3)
        amp = rng.normal(size=3)
        field = (amp * np.sin(v_template @ freq.T + phase)).sum(1) * 0.0012
        shapedirs[:, :, k] = field[:, None] * radial
    for k in range(2):
        sel = slice(n_head + k * n_eye, n_head + (k + 1) * n_eye)
        shapedirs[sel] = shapedirs[sel].mean(0, keepdims=True)
    return shapedirs


def _pose_dirs(
    v_template: np.ndarray, joints: np.ndarray, is_head, w_jaw, rng: np.random.Generator
) -> np.ndarray:
    """``(V, 3, 36)``: smooth random pose correctives localised around each joint's region."""
    posedirs = np.zeros((len(v_template), 3, 36))
    local = [
        is_head * np.exp(-0.5 * (np.linalg.norm(v_template - joints[1], axis=1) / 0.05) ** 2),
        w_jaw * (1 - w_jaw) * 4 + 0.3 * w_jaw,
        is_head * np.exp(-0.5 * (np.linalg.norm(v_template - joints[3], axis=1) / 0.012) ** 2),
        is_head * np.exp(-0.5 * (np.linalg.norm(v_template - joints[4], axis=1) / 0.012) ** 2),
    ]
    amplitude = [0.006, 0.004, 0.002, 0.002]
    for j in range(4):
        for e in range(9):
            freq = rng.normal(size=3) * 15.0
            smooth = np.sin(v_template @ freq + rng.uniform(0, 2 * np.pi))
            direction = rng.normal(size=3)
            posedirs[:, :, 9 * j + e] = (
                (amplitude[j] * local[j] * smooth)[:, None] * direction / np.linalg.norm(direction)
            )
    return posedirs


def build_standin_head(seed: int = 0) -> dict[str, np.ndarray]:
    """The stand-in head as a FLAME-layout dict of numpy arrays (see module docstring): each
    part by its own function above, the random ones from one generator in a fixed order."""
    rng = np.random.default_rng(seed)
    head, S, P = _head_surface()
    n_head = len(head)
    unit = _eyeball_unit_sphere()
    v_template = np.concatenate([head, *(c + EYE_RADIUS * unit for c in EYE_CENTRES)])
    V, n_eye = len(v_template), len(unit)
    faces = _standin_faces(n_head, n_eye)
    vt, ft = _standin_uvs()

    # the head's own coordinates over every vertex (the eyeballs' filled in), for the rig
    y = v_template[:, 1]
    is_head = np.arange(V) < n_head
    S_all = np.concatenate([[0.0], S, np.ones(V - n_head)])
    P_all = np.concatenate([[0.0], P, np.zeros(V - n_head)])
    cosp = np.cos(P_all)
    J_regressor = _joint_regressor(head, V, n_head, n_eye, is_head, P_all, y)
    weights, w_jaw = _skinning_weights(V, n_head, n_eye, is_head, y, cosp)
    exprdirs = _expression_dirs(v_template, is_head, cosp, S_all, w_jaw)
    shapedirs = _identity_dirs(v_template, n_head, n_eye, rng)
    joints = J_regressor @ v_template
    posedirs = _pose_dirs(v_template, joints, is_head, w_jaw, rng)
    return {
        "v_template": v_template,
        "f": faces.astype(np.uint32),
        "shapedirs": np.concatenate([shapedirs, exprdirs], axis=2),
        "num_shape": np.int64(NUM_SHAPE),
        "posedirs": posedirs,
        "J_regressor": sp.csc_matrix(J_regressor),
        "weights": weights,
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.uint32),
        "J": joints,
        "vt": vt,
        "ft": ft.astype(np.uint32),
        "expression_names": np.array(EXPRESSION_NAMES),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def standin_head_arrays(seed: int = 0) -> HeadArrays:
    """The stand-in head's arrays, made in memory (what :func:`write_standin_head` writes)."""
    data = {k: v.toarray() if sp.issparse(v) else v for k, v in build_standin_head(seed).items()}
    return arrays_from_mapping(data, "the built-in stand-in head")


def write_standin_head(path: str | os.PathLike, seed: int = 0) -> Path:
    """Write the stand-in head as a FLAME-style pickle (atomically); returns the path."""
    path = Path(path)
    data = build_standin_head(seed)
    with atomic_write(path) as fh:
        pickle.dump(data, fh, protocol=4)
    return path
