"""The avatar bundle: a versioned folder that needs neither torch nor bpy to read.

This module is numpy + json + the standard library only: the add-on reads bundles with it,
and the optimiser reads back every bundle it writes (``optimizer/bundle/writer.py``) with it:
one reader, not two. The format is documented in ``docs/bundle.md``; ``read_bundle`` checks
the format name, version, keys, shapes and finiteness and raises :class:`BundleError` naming
the file and field; ``validate_rig`` is the same check of the arrays alone.

Layout::

    avatar.json          format, version, prompt, resolved config, counts, joint names, files
    avatar.npz           the rig in FLAME's key names (allow_pickle=False)
    texture.png          baked RGB texture (optional: Blender can use the latent instead)
    texture_latent.npy   (4, h, w) float32 latent texture, SD's scaled latent space
    previews/            PNG previews (final grid, loss plot)
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .constants import FORMAT, SD1_LATENT_TO_RGB, VERSION
from .layout import ARRAYS_FILE, META_FILE
from .npz import NpyHeader, read_npy, read_npz

__all__ = [
    "BundleError",
    "Bundle",
    "read_bundle",
    "RIG_KEYS",
    "validate_rig",
    "check_png",
    "MAX_TEXTURE_SIZE",
    "MAX_VERTICES",
    "MAX_FACES",
    "MAX_JOINTS",
    "MAX_EXPRESSION",
    "RIG_ELEMENTS",
    "latent_to_rgb",
    "articulate",
    "axis_angle_to_matrix",
    "load_avatar",
]

RIG_KEYS = (
    "v_template",
    "f",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "vt",
    "ft",
)

#: the largest rig a bundle may hold. The optimiser's template has 16,227 vertices (FLAME's
#: 5,023 with the face subdivided; four-way subdivision of every face at most quadruples them),
#: 5 joints and FLAME's 100 expression components: these leave room for 6x the template, 3x the
#: expressions, and, at the limits, keep the largest array (``shapedirs``) under 100 M elements
MAX_VERTICES = 100_000
MAX_FACES = (
    2 * MAX_VERTICES + 1_000
)  # a closed mesh has 2 V - 4 faces; a few hundred more close holes
MAX_JOINTS = 16
MAX_EXPRESSION = 300
MAX_UVS = 3 * MAX_FACES  # at most one per face corner
#: the most elements each ``avatar.npz`` array may declare, checked from its header before it is read
RIG_ELEMENTS = {
    "v_template": MAX_VERTICES * 3,
    "f": MAX_FACES * 3,
    "shapedirs": MAX_VERTICES * 3 * MAX_EXPRESSION,
    "posedirs": MAX_VERTICES * 3 * 9 * (MAX_JOINTS - 1),
    "J_regressor": MAX_JOINTS * MAX_VERTICES,
    "weights": MAX_VERTICES * MAX_JOINTS,
    "kintree_table": 2 * MAX_JOINTS,
    "vt": MAX_UVS * 2,
    "ft": MAX_FACES * 3,
}


class BundleError(ValueError):
    """A bundle is missing, incompatible or inconsistent; the message names the file and field."""


@dataclasses.dataclass
class Bundle:
    folder: Path
    meta: dict[str, Any]
    rig: dict[str, np.ndarray]
    texture_png: Path | None  # None when the bundle has only the latent texture
    texture_latent: np.ndarray | None  # (4, h, w)

    @property
    def prompt(self) -> str:
        return str(self.meta.get("prompt", ""))

    @property
    def num_expression(self) -> int:
        return int(self.rig["shapedirs"].shape[2])

    @property
    def expression_names(self) -> list[str] | None:
        """What each expression component does, where the head model named them (the
        stand-in's "jaw_open", "smile", ...): checked when read; None for FLAME's."""
        return self.meta.get("expression_names")

    @property
    def parents(self) -> np.ndarray:
        parents = self.rig["kintree_table"][0].astype(np.int64)
        parents[0] = -1
        return parents

    def vertices(
        self, expression: np.ndarray | None = None, pose: np.ndarray | None = None
    ) -> np.ndarray:
        """Posed vertices ``(V, 3)`` (or ``(B, V, 3)`` for batched inputs), numpy only."""
        return articulate(self.rig, expression, pose)


def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise BundleError(f"{where}: {msg}")


#: the largest texture a bundle may carry (a PNG's header is checked before any reader decodes it)
MAX_TEXTURE_SIZE = 16384
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_INTEGER_KEYS = ("f", "ft", "kintree_table")


def check_png(path: Path, where: str | None = None) -> tuple[int, int]:
    """``(width, height)`` of a complete PNG file, read from its header and its last chunk
    without decoding it: :class:`BundleError` for text, an empty or truncated file, or a size
    over :data:`MAX_TEXTURE_SIZE`."""
    where = where or str(path)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(33)
        fh.seek(max(size - 12, 0))
        tail = fh.read(12)
    _check(
        size >= 45 and head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR",
        where,
        f"not a PNG image ({size} bytes)",
    )
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    _check(
        1 <= width <= MAX_TEXTURE_SIZE and 1 <= height <= MAX_TEXTURE_SIZE,
        where,
        f"a {width} x {height} image; a texture must be 1 to {MAX_TEXTURE_SIZE} pixels a side",
    )
    _check(tail[4:8] == b"IEND", where, "truncated PNG (no IEND chunk at its end)")
    return width, height


def validate_rig(rig: dict[str, np.ndarray], where: str) -> None:
    for key in RIG_KEYS:
        _check(key in rig, where, f"missing array '{key}'")
    for key in RIG_KEYS:
        kinds = "iu" if key in _INTEGER_KEYS else "f"
        _check(
            rig[key].dtype.kind in kinds,
            where,
            f"'{key}' holds {rig[key].dtype} values, expected {'integers' if kinds == 'iu' else 'floats'}",
        )
    V = rig["v_template"].shape[0]
    J = rig["kintree_table"].shape[1] if rig["kintree_table"].ndim == 2 else -1
    shapes = {
        "v_template": (V, 3),
        "f": (None, 3),
        "shapedirs": (V, 3, None),
        "posedirs": (V, 3, 9 * (J - 1)),
        "J_regressor": (J, V),
        "weights": (V, J),
        "kintree_table": (2, J),
        "vt": (None, 2),
        "ft": (rig["f"].shape[0], 3),
    }
    for key, shape in shapes.items():
        arr = rig[key]
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
        _check(
            ok,
            where,
            f"'{key}' has shape {arr.shape}, expected {tuple('*' if s is None else s for s in shape)}",
        )
        if arr.dtype.kind == "f":
            _check(bool(np.isfinite(arr).all()), where, f"'{key}' contains NaN or Inf")
    _check(
        V >= 3 and len(rig["f"]) >= 1 and J >= 1,
        where,
        f"{V} vertices, {len(rig['f'])} faces and {J} joints: a head needs at least 3, 1 and 1",
    )
    _check(
        V <= MAX_VERTICES and len(rig["f"]) <= MAX_FACES and J <= MAX_JOINTS,
        where,
        f"{V} vertices, {len(rig['f'])} faces and {J} joints: a bundle holds at most {MAX_VERTICES}, "
        f"{MAX_FACES} and {MAX_JOINTS}",
    )
    E = rig["shapedirs"].shape[2]
    # zero would pass every reader here and then fail in Blender (a rig with no expression to drive)
    _check(
        1 <= E <= MAX_EXPRESSION,
        where,
        f"'shapedirs' has {E} expression components; a rig has 1 to {MAX_EXPRESSION} (FLAME has 100)",
    )
    _check(
        int(rig["f"].min()) >= 0 and int(rig["f"].max()) < V,
        where,
        f"'f' holds vertex indices from {int(rig['f'].min())} to {int(rig['f'].max())}, outside 0..{V - 1}",
    )
    _check(
        len(rig["vt"]) >= 1 and int(rig["ft"].min()) >= 0 and int(rig["ft"].max()) < len(rig["vt"]),
        where,
        f"'ft' holds UV indices outside the {len(rig['vt'])} entries of 'vt'",
    )
    parents = rig["kintree_table"][0]
    _check(
        bool(((parents[1:] >= 0) & (parents[1:] < np.arange(1, J))).all()),
        where,
        f"'kintree_table' parents {parents.tolist()} must each name an earlier joint (the root's is ignored)",
    )


def _check_meta(meta: dict, where: str, num_joints: int) -> None:
    """The metadata a reader relies on besides the files: joint names, the latent-to-RGB matrix."""
    names = meta.get("joint_names")
    if names is not None:
        _check(
            isinstance(names, list)
            and all(isinstance(n, str) and n for n in names)
            and len(names) == num_joints,
            where,
            f"'joint_names' must be {num_joints} names (one per joint), found {names!r}",
        )
        # they become Blender bone names and driver paths (pose.bones["NAME"]): unique, at most
        # Blender's 63 bytes, and no quote or backslash, which would end or escape the path
        bad = [n for n in names if len(n.encode()) > 63 or any(c in n for c in "\"\\'")]
        _check(
            not bad,
            where,
            f"'joint_names' {bad!r}: a joint name is at most 63 bytes and holds no quote or "
            "backslash",
        )
        repeated = sorted({n for n in names if names.count(n) > 1})
        _check(not repeated, where, f"'joint_names' repeat {repeated!r}: each joint needs its own")
    matrix = meta.get("latent_to_rgb")
    if matrix is not None:
        ok = (
            isinstance(matrix, list)
            and len(matrix) == 4
            and all(
                isinstance(r, list)
                and len(r) == 3
                and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)
                    for x in r
                )
                for r in matrix
            )
        )
        _check(ok, where, f"'latent_to_rgb' must be 4 rows of 3 finite numbers, found {matrix!r}")


def _check_landmarks(landmarks: Any, where: str, num_vertices: int) -> None:
    """``landmarks`` (optional): the MediaPipe face landmarks on this mesh, ``mediapipe`` (L,)
    indices, ``vertices`` (L, 3) vertex triplets, ``barycentric`` (L, 3) weights."""
    ok = isinstance(landmarks, dict) and all(
        isinstance(landmarks.get(k), list) for k in ("mediapipe", "vertices", "barycentric")
    )
    _check(ok, where, "'landmarks' must hold the lists 'mediapipe', 'vertices' and 'barycentric'")
    try:
        index = np.asarray(landmarks["mediapipe"], dtype=np.int64)
        vertices = np.asarray(landmarks["vertices"], dtype=np.int64)
        bary = np.asarray(landmarks["barycentric"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise BundleError(f"{where}: 'landmarks' must hold numbers only") from None
    L = len(index)
    _check(
        index.ndim == 1 and vertices.shape == (L, 3) and bary.shape == (L, 3),
        where,
        f"'landmarks': {L} indices need (L, 3) vertices and barycentric, found {vertices.shape} and {bary.shape}",
    )
    _check(
        L == 0 or (vertices.min() >= 0 and vertices.max() < num_vertices),
        where,
        f"'landmarks.vertices' must index the mesh's {num_vertices} vertices",
    )
    _check(
        bool(np.isfinite(bary).all()) and (L == 0 or np.abs(bary.sum(1) - 1).max() < 1e-4),
        where,
        "'landmarks.barycentric' must be finite rows summing to 1",
    )


def _check_files(files: Any, where: str) -> None:
    """The bundle's file list: names of files inside the bundle folder only."""
    _check(
        isinstance(files, dict), where, f"'files' must be a mapping of file names, found {files!r}"
    )
    for key, name in files.items():
        names = name if key == "previews" else [name]
        _check(
            isinstance(names, list) and all(isinstance(n, str) for n in names),
            where,
            f"'files.{key}' must name files inside the bundle, found {name!r}",
        )
        for n in names:
            parts = Path(n).parts
            _check(
                bool(parts) and not Path(n).is_absolute() and ".." not in parts,
                where,
                f"'files.{key}' names {n!r}, outside the bundle folder",
            )


def _latent_shape(name: str, header: NpyHeader) -> str | None:
    """A latent texture is ``(4, h, w)``, each side 1 to :data:`MAX_TEXTURE_SIZE` (as a PNG's)."""
    shape = header.shape
    if len(shape) != 3 or shape[0] != 4 or not all(1 <= n <= MAX_TEXTURE_SIZE for n in shape[1:]):
        return f"'{name}' declares shape {shape}, expected (4, h, w) with 1 <= h, w <= {MAX_TEXTURE_SIZE}"
    return None


def read_bundle(folder: str | os.PathLike) -> Bundle:
    """Read and validate a bundle; nothing is returned half-checked.

    Args:
        folder: the bundle folder (holding ``avatar.json`` and ``avatar.npz``).

    Returns:
        The :class:`Bundle`: ``meta`` (``avatar.json``), ``rig`` (FLAME's arrays), the texture
        paths, and ``vertices(expression, pose)`` for its articulation.

    Raises:
        BundleError: one line naming the file, the member and what is wrong (not a bundle, a
            newer version, an array over its limit, a bad dtype or shape).
    """
    folder = Path(folder)
    meta_path = folder / META_FILE
    _check(folder.is_dir(), str(folder), "no such bundle folder")
    _check(meta_path.is_file(), str(folder), "not an avatar bundle (no avatar.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except RecursionError:  # '[' * 100000: json recurses once per level
        raise BundleError(f"{meta_path}: not valid JSON (nested too deeply)") from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of too many digits
        raise BundleError(f"{meta_path}: not valid JSON ({str(exc)[:200]})") from None
    _check(
        isinstance(meta, dict) and meta.get("format") == FORMAT,
        str(meta_path),
        f"'format' is {meta.get('format') if isinstance(meta, dict) else None!r}, expected {FORMAT!r}",
    )
    version = meta.get("version")
    _check(
        type(version) is int and 1 <= version <= VERSION,
        str(meta_path),
        f"format version {version!r} is not supported (this reader knows 1..{VERSION}); update diffhead",
    )
    files = meta.get("files", {})
    _check_files(files, str(meta_path))
    rig_path = folder / files.get("rig", ARRAYS_FILE)
    _check(rig_path.is_file(), str(folder), f"missing {rig_path.name}")
    rig = read_npz(rig_path, RIG_ELEMENTS, what="rig (.npz)", error=BundleError)
    validate_rig(rig, str(rig_path))
    _check_meta(meta, str(meta_path), rig["kintree_table"].shape[1])
    if meta.get("landmarks") is not None:
        _check_landmarks(meta["landmarks"], str(meta_path), len(rig["v_template"]))
    if "expression_names" in meta:
        names = meta["expression_names"]
        _check(
            isinstance(names, list)
            and len(names) == rig["shapedirs"].shape[2]
            and all(isinstance(n, str) and 0 < len(n) <= 64 for n in names),
            str(meta_path),
            f"'expression_names' must hold one name of 1 to 64 characters per expression "
            f"component ({rig['shapedirs'].shape[2]})",
        )
    texture_png = folder / files["texture"] if files.get("texture") else None
    if texture_png is not None:
        _check(texture_png.is_file(), str(folder), f"missing {texture_png.name}")
        check_png(texture_png)
    latent = None
    if files.get("texture_latent"):
        latent_path = folder / files["texture_latent"]
        _check(latent_path.is_file(), str(folder), f"missing {latent_path.name}")
        latent = read_npy(
            latent_path,
            4 * MAX_TEXTURE_SIZE**2,
            name="texture_latent",
            error=BundleError,
            check=_latent_shape,
        )
        _check(
            latent.ndim == 3
            and latent.shape[0] == 4
            and min(latent.shape[1:]) >= 1
            and latent.dtype.kind == "f"
            and np.isfinite(latent).all(),
            str(latent_path),
            f"expected a finite (4, h, w) float array with h, w >= 1, got {latent.dtype} of shape {latent.shape}",
        )
    _check(
        texture_png is not None or latent is not None,
        str(folder),
        "has neither texture.png nor texture_latent.npy",
    )
    return Bundle(folder, meta, rig, texture_png, latent)


# -- numpy articulation (FLAME's LBS), for readers without torch ------------------------------


def axis_angle_to_matrix(r: np.ndarray) -> np.ndarray:
    """``(..., 3)`` axis-angle -> ``(..., 3, 3)``."""
    t2 = (r * r).sum(-1)
    small = t2 < 1e-8
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1 - t2 / 6, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24, (1 - np.cos(t)) / np.where(small, 1.0, t2))
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*r.shape[:-1], 3, 3)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def articulate(
    rig: dict[str, np.ndarray],
    expression: np.ndarray | None = None,
    pose: np.ndarray | None = None,
    fixed_joints: bool = False,
    vertices: np.ndarray | None = None,
) -> np.ndarray:
    """FLAME LBS on a bundle's rig in float64: ``expression (E',)`` or ``(B, E')``, ``pose (15,)``,
    ``(5, 3)`` or ``(B, 5, 3)`` -> vertices ``(V, 3)`` or ``(B, V, 3)``.

    ``fixed_joints``: regress the joints from the neutral mesh instead of the expression-shaped
    one, as rigs whose joints cannot move with the expression (GLB, FBX exports) articulate.
    ``vertices``: indices of the only vertices to pose (the joints still come from the whole
    mesh), ``(B, len(vertices), 3)`` out: a few landmarks' positions for many poses.
    """
    v_template = rig["v_template"].astype(np.float64)
    dirs = rig["shapedirs"].astype(np.float64)
    J_reg = rig["J_regressor"].astype(np.float64)
    weights = rig["weights"].astype(np.float64)
    posedirs = rig["posedirs"].astype(np.float64)
    parents = rig["kintree_table"][0].astype(np.int64)
    parents[0] = -1
    J = len(parents)
    batched = (expression is not None and np.ndim(expression) == 2) or (
        pose is not None and np.ndim(pose) == 3
    )
    expr = (
        np.zeros((1, dirs.shape[2]))
        if expression is None
        else np.atleast_2d(np.asarray(expression, np.float64))
    )
    if expr.shape[1] > dirs.shape[2]:
        raise BundleError(
            f"{expr.shape[1]} expression coefficients given, the rig has {dirs.shape[2]}"
        )
    expr = np.concatenate([expr, np.zeros((len(expr), dirs.shape[2] - expr.shape[1]))], 1)
    p = np.zeros((1, J, 3)) if pose is None else np.asarray(pose, np.float64).reshape(-1, J, 3)
    B = max(len(expr), len(p))
    expr, p = np.broadcast_to(expr, (B, expr.shape[1])), np.broadcast_to(p, (B, J, 3))
    if vertices is None:
        v_shaped = v_template + np.einsum("bk,vck->bvc", expr, dirs)  # 1. expression blend shapes
        joints = np.einsum(
            "jv,bvc->bjc", J_reg, v_template[None] if fixed_joints else v_shaped
        )  # 2. joints
    else:  # the same, the blend shapes evaluated at the kept vertices only
        keep = np.asarray(vertices, np.int64)
        v_shaped = v_template[keep] + np.einsum("bk,vck->bvc", expr, dirs[keep])
        joints = (J_reg @ v_template)[None] + (
            0.0
            if fixed_joints
            else np.einsum("bk,jck->bjc", expr, np.einsum("jv,vck->jck", J_reg, dirs))
        )
        posedirs, weights = posedirs[keep], weights[keep]
    joints = np.broadcast_to(joints, (B, J, 3))
    R = axis_angle_to_matrix(p)  # 3. pose correctives
    feature = (R[:, 1:] - np.eye(3)).reshape(B, -1)
    v_posed = v_shaped + np.einsum("bp,vcp->bvc", feature, posedirs)
    world = np.zeros((B, J, 4, 4))  # 4. kinematic chain
    for j in range(J):
        local = np.zeros((B, 4, 4))
        local[:, :3, :3] = R[:, j]
        local[:, :3, 3] = joints[:, j] - (joints[:, parents[j]] if j else 0)
        local[:, 3, 3] = 1
        world[:, j] = local if j == 0 else world[:, parents[j]] @ local
    A = world.copy()
    A[:, :, :3, 3] -= np.einsum("bjrc,bjc->bjr", world[:, :, :3, :3], joints)
    T = np.einsum("vj,bjrc->bvrc", weights, A)  # 5. skinning
    out = np.einsum("bvrc,bvc->bvr", T[..., :3, :3], v_posed) + T[..., :3, 3]
    return out if batched else out[0]


def latent_to_rgb(latent: np.ndarray, matrix: np.ndarray | list | None = None) -> np.ndarray:
    """``(4, h, w)`` scaled latent -> ``(h, w, 3)`` uint8 via the linear approximation (the
    bundle's ``latent_to_rgb`` matrix, SD 1.x's by default)."""
    A = np.asarray(matrix if matrix is not None else SD1_LATENT_TO_RGB, dtype=np.float64)
    rgb = np.einsum("chw,cd->hwd", latent.astype(np.float64), A)
    return (np.clip((rgb + 1) / 2, 0, 1) * 255 + 0.5).astype(np.uint8)


def load_avatar(folder: str | os.PathLike) -> Bundle:
    """Read a bundle to articulate it with numpy (:func:`read_bundle`).

    Args:
        folder: the bundle folder.

    Returns:
        The :class:`Bundle`; ``bundle.vertices(expression (E',), pose (5, 3))`` gives the posed
        vertices ``(V, 3)`` in metres, FLAME's frame (as ``smplx.lbs`` on its arrays).
    """
    return read_bundle(folder)
