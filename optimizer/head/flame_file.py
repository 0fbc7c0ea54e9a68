"""Reading FLAME-layout head model files into plain numpy arrays.

Supported files (the FLAME releases at flame.is.tue.mpg.de, FLAME by Li et al., SIGGRAPH Asia
2017; licences and downloads in the README's FLAME table):

- FLAME 2020 ``generic_model.pkl``: arrays wrapped in chumpy objects, ``J_regressor`` a
  scipy sparse matrix; read without chumpy through :mod:`optimizer.head.safe_pickle`.
- FLAME 2023 / 2023 Open ``.pkl``: plain numpy arrays and a scipy sparse ``J_regressor``.
- ``.npz`` with the same key names (``faces`` is accepted for ``f``), read with
  ``allow_pickle=False``; ``J_regressor`` dense. Only the keys named here are read; other
  members are ignored, never opened.

Sizes are bounded before anything large is allocated (:data:`HEAD_ELEMENTS`, from the ``.npy``
headers of an ``.npz``, from the declared shapes of a pickle's arrays), and the model's counts
(:data:`MAX_VERTICES`, :data:`MAX_SHAPE_COMPONENTS`, :data:`MAX_EXPRESSION_COMPONENTS`,
:data:`MAX_JOINTS`) before the template is built from it.

Identity and expression components share FLAME's ``shapedirs``: with 400 columns the first
300 are identity and the last 100 expression (FLAME 2020/2023; the split Neural Head Avatars'
loader uses too, ``FLAME_N_SHAPE = 300``). Other files say where the
expression components start with an integer key ``num_shape`` (a diffhead extension, used
by the stand-in head), or the caller passes ``num_shape``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from diffhead_formats import bundle
from diffhead_formats.constants import JOINT_NAMES as FLAME_JOINT_NAMES
from diffhead_formats.npz import read_npz

from .safe_pickle import UnsafePickleError, dense_array, safe_load

__all__ = [
    "HeadArrays",
    "HeadFileError",
    "read_head_file",
    "FLAME_JOINT_NAMES",
    "HEAD_ELEMENTS",
    "MAX_VERTICES",
    "MAX_FACES",
    "MAX_JOINTS",
    "MAX_SHAPE_COMPONENTS",
    "MAX_EXPRESSION_COMPONENTS",
    "MIN_BUNDLE_EXPRESSION",
    "check_makes_bundle",
    "check_head_file_makes_bundle",
]


#: identity components in FLAME files whose shapedirs hold 400 columns
FLAME_NUM_SHAPE = 300

#: the largest head model read. FLAME has 5,023 vertices, 9,976 faces, 5 joints, 300 identity and
#: 100 expression components. The template subdivides at most every face (4x the faces, at
#: most 4x the vertices) and keeps every expression component, so a model within these bounds
#: gives a bundle within the bundle's (``diffhead_formats.bundle``): about 5x FLAME's vertices, 3x its
#: expressions, 2x its identity components (which the joint refit solves with: a (3K+4)^2 system)
MAX_VERTICES = bundle.MAX_VERTICES // 4
MAX_FACES = bundle.MAX_FACES // 4
MAX_JOINTS = bundle.MAX_JOINTS
MAX_SHAPE_COMPONENTS = 600
MAX_EXPRESSION_COMPONENTS = bundle.MAX_EXPRESSION
#: the fewest expression components of a model an avatar is made of: a bundle's rig drives at least
#: one (``diffhead_formats.bundle.validate_rig``). The reader itself accepts none (``diffhead
#: template`` of an identity-only model); the commands that make a bundle check this first.
MIN_BUNDLE_EXPRESSION = 1
#: the most elements each array a head model file names may hold (an ``.npz`` member's checked from
#: its header before it is read, a pickle's before it is converted)
HEAD_ELEMENTS = {
    "v_template": MAX_VERTICES * 3,
    "f": MAX_FACES * 3,
    "faces": MAX_FACES * 3,
    "shapedirs": MAX_VERTICES * 3 * (MAX_SHAPE_COMPONENTS + MAX_EXPRESSION_COMPONENTS),
    "posedirs": MAX_VERTICES * 3 * 9 * (MAX_JOINTS - 1),
    "J_regressor": MAX_JOINTS * MAX_VERTICES,
    "weights": MAX_VERTICES * MAX_JOINTS,
    "kintree_table": 2 * MAX_JOINTS,
    "num_shape": 1,
    "vt": 3 * MAX_FACES * 2,
    "ft": MAX_FACES * 3,
    "supr_expression_metadata": 1_000_000,
}


class HeadFileError(ValueError):
    """A head model file is missing, unreadable or inconsistent; the message names it."""


@dataclasses.dataclass
class HeadArrays:
    """A FLAME-layout head model as numpy arrays (float64, int64).

    Shapes: ``V`` vertices, ``F`` faces, ``J`` joints, ``S`` identity and ``E`` expression
    components, ``P = 9 (J - 1)`` pose-corrective components, ``T`` UV coordinates.
    """

    v_template: np.ndarray  # (V, 3) rest vertices, metres, Y up, face towards +Z
    faces: np.ndarray  # (F, 3) vertex indices
    shapedirs: np.ndarray  # (V, 3, S) identity blend shapes
    exprdirs: np.ndarray  # (V, 3, E) expression blend shapes
    posedirs: np.ndarray  # (V, 3, P) pose correctives, weights = (R - I) of joints 1..J-1
    J_regressor: np.ndarray  # (J, V) joints = J_regressor @ shaped vertices
    weights: np.ndarray  # (V, J) skinning weights
    parents: np.ndarray  # (J,) parent joint, -1 for the root
    joint_names: tuple[str, ...] = FLAME_JOINT_NAMES
    uv_coords: np.ndarray | None = None  # (T, 2) in [0, 1], v up (OBJ convention)
    uv_faces: np.ndarray | None = None  # (F, 3) indices into uv_coords, per face corner
    regions: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # name -> (V,) bool
    source: str = ""
    #: what each expression component does, where the head model says (the stand-in's
    #: "jaw_open", "smile", ...); FLAME's PCA components have no names: None
    expression_names: tuple[str, ...] | None = None

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    def replace(self, **changes: Any) -> HeadArrays:
        return dataclasses.replace(self, **changes)

    def validate(self) -> HeadArrays:
        """Check shapes, index ranges and finiteness; raise :class:`HeadFileError` naming the key."""
        src = self.source or "head model"
        V = self.v_template.shape[0] if self.v_template.ndim == 2 else -1

        def fail(key: str, msg: str) -> None:
            raise HeadFileError(f"{src}: '{key}' {msg}")

        if self.v_template.ndim != 2 or self.v_template.shape[1] != 3 or V < 4:
            fail("v_template", f"has shape {self.v_template.shape}, expected (V, 3)")
        J = self.parents.shape[0]
        expected = {
            "shapedirs": (V, 3, None),
            "exprdirs": (V, 3, None),
            "posedirs": (V, 3, 9 * (J - 1)),
            "J_regressor": (J, V),
            "weights": (V, J),
        }
        for key, shape in expected.items():
            arr = getattr(self, key)
            if arr.ndim != len(shape) or any(
                s is not None and s != a for s, a in zip(shape, arr.shape)
            ):
                want = tuple("K" if s is None else s for s in shape)
                fail(
                    "shapedirs" if key == "exprdirs" else key,
                    f"has shape {arr.shape}, expected {want}".replace("'", ""),
                )
        for key in ("v_template", "shapedirs", "exprdirs", "posedirs", "J_regressor", "weights"):
            arr = getattr(self, key)
            if not np.isfinite(arr).all():
                fail(key, f"contains {int((~np.isfinite(arr)).sum())} NaN/Inf values")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            fail("f", f"has shape {self.faces.shape}, expected (F, 3)")
        if self.faces.min() < 0 or self.faces.max() >= V:
            fail(
                "f",
                f"holds vertex indices from {int(self.faces.min())} to {int(self.faces.max())}, "
                f"outside 0..{V - 1} ({V} vertices)",
            )
        if self.parents[0] != -1 or any(
            not (0 <= p < j) for j, p in enumerate(self.parents[1:], 1)
        ):
            fail(
                "kintree_table", f"parents {self.parents.tolist()} are not a tree rooted at joint 0"
            )
        if len(self.joint_names) != J:
            fail("joint_names", f"has {len(self.joint_names)} names for {J} joints")
        sums = self.weights.sum(1)
        if np.abs(sums - 1.0).max() > 1e-3:
            bad = int(np.abs(sums - 1.0).argmax())
            fail("weights", f"rows must sum to 1 (vertex {bad} sums to {sums[bad]:.4f})")
        if (self.uv_coords is None) != (self.uv_faces is None):
            fail("vt/ft", "must be given together")
        if self.uv_faces is not None:
            if self.uv_faces.shape != self.faces.shape:
                fail("ft", f"has shape {self.uv_faces.shape}, expected {self.faces.shape}")
            if self.uv_faces.min() < 0 or self.uv_faces.max() >= len(self.uv_coords):
                fail("ft", f"indexes UV {int(self.uv_faces.max())} of {len(self.uv_coords)}")
            if (
                self.uv_coords.ndim != 2
                or self.uv_coords.shape[1] != 2
                or not np.isfinite(self.uv_coords).all()
            ):
                fail("vt", f"must be a finite (T, 2) array, got shape {self.uv_coords.shape}")
        for name, mask in self.regions.items():
            if mask.shape != (V,) or mask.dtype != bool:
                fail(f"regions[{name}]", f"must be a ({V},) boolean mask")
        return self


def _parents_from_kintree(kintree: np.ndarray, src: str) -> np.ndarray:
    kintree = np.asarray(kintree)
    if kintree.ndim != 2 or kintree.shape[0] != 2:
        raise HeadFileError(f"{src}: 'kintree_table' has shape {kintree.shape}, expected (2, J)")
    parents = kintree[0].astype(np.int64)
    # FLAME stores the root's parent as uint32 max (4294967295)
    parents[0] = -1
    parents[parents >= 2**31] = -1
    return parents


def _array(d: Mapping[str, Any], key: str, src: str, dtype=None) -> np.ndarray:
    """``d[key]`` as an array (captured chumpy / sparse objects converted, within their bounds),
    its size checked against :data:`HEAD_ELEMENTS` before it is converted to ``dtype``."""
    try:
        value = dense_array(d[key])
        limit = HEAD_ELEMENTS.get(key)
        if limit is not None and value.size > limit:
            raise HeadFileError(
                f"{src}: '{key}' has shape {value.shape} ({value.size} elements), more than the "
                f"{limit} it may have"
            )
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError, MemoryError) as exc:
        if isinstance(exc, HeadFileError):
            raise
        raise HeadFileError(
            f"{src}: '{key}' is not a numeric array ({type(exc).__name__}: {str(exc)[:200]})"
        ) from None


def _names(d: Mapping[str, Any], limit: int = 20) -> str:
    """The keys of ``d`` for a message, whatever their types (a pickle's dict may mix them)."""
    names = sorted(repr(k)[:60] for k in d)
    return ", ".join(names[:limit]) + (f", ... ({len(names)} keys)" if len(names) > limit else "")


def _num_shape(d: Mapping[str, Any], src: str) -> int:
    value = _array(d, "num_shape", src)
    if value.size != 1 or value.dtype.kind not in "iu":
        raise HeadFileError(
            f"{src}: 'num_shape' must be one integer, found {value.dtype} of shape {value.shape}"
        )
    return int(value.reshape(()))


def _check_counts(src: str, V: int, F: int, J: int, num_shape: int, num_expression: int) -> None:
    """The model's counts within this reader's bounds (module docstring), before anything is built from it."""
    for what, n, limit in (
        ("vertices", V, MAX_VERTICES),
        ("faces", F, MAX_FACES),
        ("joints", J, MAX_JOINTS),
        ("identity components", num_shape, MAX_SHAPE_COMPONENTS),
        ("expression components", num_expression, MAX_EXPRESSION_COMPONENTS),
    ):
        if n > limit:
            raise HeadFileError(
                f"{src}: {n} {what}, more than the {limit} a head model may have "
                "(FLAME: 5023 vertices, 300 identity and 100 expression components)"
            )


def _float_array(d: Mapping[str, Any], key: str, src: str) -> np.ndarray:
    return _array(d, key, src, np.float64)


def arrays_from_mapping(d: Mapping[str, Any], src: str, num_shape: int | None = None) -> HeadArrays:
    """Build and validate :class:`HeadArrays` from a FLAME-layout key -> array mapping."""
    faces_key = "faces" if "f" not in d and "faces" in d else "f"
    for key in (
        "v_template",
        faces_key,
        "shapedirs",
        "posedirs",
        "J_regressor",
        "weights",
        "kintree_table",
    ):
        if key not in d:
            raise HeadFileError(f"{src}: missing key '{key}' (found: {_names(d)})")
    v_template = _float_array(d, "v_template", src)
    if v_template.ndim != 2 or v_template.shape[1:] != (3,):
        raise HeadFileError(f"{src}: 'v_template' has shape {v_template.shape}, expected (V, 3)")
    faces = _array(d, faces_key, src)
    if faces.ndim != 2 or faces.shape[1:] != (3,):
        raise HeadFileError(f"{src}: '{faces_key}' has shape {faces.shape}, expected (F, 3)")
    if not np.issubdtype(faces.dtype, np.integer):
        raise HeadFileError(f"{src}: '{faces_key}' has dtype {faces.dtype}, expected integers")
    if np.iinfo(faces.dtype).max < len(v_template) - 1:
        raise HeadFileError(
            f"{src}: '{faces_key}' has dtype {faces.dtype}, too small to index {len(v_template)} "
            "vertices (its indices have wrapped around)"
        )
    dirs = _float_array(d, "shapedirs", src)
    if dirs.ndim != 3:
        raise HeadFileError(f"{src}: 'shapedirs' has shape {dirs.shape}, expected (V, 3, K)")
    K = dirs.shape[2]
    if num_shape is None and "num_shape" in d:
        num_shape = _num_shape(d, src)
    if num_shape is None:
        if K == 400 or "supr_expression_metadata" in d:
            num_shape = K - 100
        else:
            raise HeadFileError(
                f"{src}: 'shapedirs' has {K} components; cannot tell identity from expression "
                "(FLAME files have 400 = 300 + 100). Pass num_shape or add a 'num_shape' key."
            )
    if not 0 <= num_shape <= K:
        raise HeadFileError(f"{src}: num_shape={num_shape} outside 0..{K}")
    parents = _parents_from_kintree(_array(d, "kintree_table", src), src)
    _check_counts(src, len(v_template), len(faces), len(parents), num_shape, K - num_shape)
    arrays = HeadArrays(
        v_template=v_template,
        faces=faces.astype(np.int64),
        shapedirs=dirs[:, :, :num_shape],
        exprdirs=dirs[:, :, num_shape:],
        posedirs=_float_array(d, "posedirs", src),
        J_regressor=_float_array(d, "J_regressor", src),
        weights=_float_array(d, "weights", src),
        parents=parents,
        source=src,
    )
    if "vt" in d and "ft" in d:
        arrays.uv_coords = _float_array(d, "vt", src)
        arrays.uv_faces = _array(d, "ft", src).astype(np.int64)
    if "expression_names" in d:
        arrays.expression_names = _expression_names(d["expression_names"], K - num_shape, src)
    return arrays.validate()


#: the longest expression component name a head file may give
MAX_EXPRESSION_NAME = 64


def _expression_names(value: Any, count: int, src: str) -> tuple[str, ...]:
    """A head file's ``expression_names``: one short name per expression component."""
    names = [str(n) for n in np.asarray(value).reshape(-1)] if np.ndim(value) <= 1 else None
    if (
        names is None
        or len(names) != count
        or any(not 0 < len(n) <= MAX_EXPRESSION_NAME for n in names)
    ):
        raise HeadFileError(
            f"{src}: 'expression_names' must hold one name of 1 to {MAX_EXPRESSION_NAME} "
            f"characters for each of the {count} expression components"
        )
    return tuple(names)


def read_head_file(path: str | os.PathLike, num_shape: int | None = None) -> HeadArrays:
    """Read a FLAME ``.pkl`` (2020, 2023, 2023 Open) or FLAME-layout ``.npz``."""
    path = Path(path)
    src = str(path)
    if path.is_dir():
        raise HeadFileError(
            f"{src}: is a folder; pass the FLAME model file in it (e.g. flame2023.pkl, "
            "generic_model.pkl or a FLAME-layout .npz)"
        )
    if not path.is_file():
        raise HeadFileError(
            f"{src}: no such file. Download FLAME from https://flame.is.tue.mpg.de "
            "(FLAME 2023 Open is CC BY 4.0) or run `diffhead make-offline-assets DIR` for the stand-in head."
        )
    if path.suffix == ".npz":
        d = read_npz(path, HEAD_ELEMENTS, what=".npz file", error=HeadFileError)
    else:
        try:
            d = safe_load(path, what="FLAME model")
        except ValueError as exc:  # UnsafePickleError is not a ValueError: it propagates as is
            raise HeadFileError(str(exc)) from None
        if not isinstance(d, dict):
            raise HeadFileError(f"{src}: expected a dict of arrays, found {type(d).__name__}")
    return arrays_from_mapping(d, src, num_shape=num_shape)


def check_makes_bundle(arrays: HeadArrays) -> HeadArrays:
    """``arrays`` as they are when an avatar bundle can be made of them (at least
    :data:`MIN_BUNDLE_EXPRESSION` expression components), else :class:`HeadFileError`."""
    E = arrays.exprdirs.shape[2]
    if E < MIN_BUNDLE_EXPRESSION:
        raise HeadFileError(
            f"{arrays.source or 'head model'}: {E} expression components (all {arrays.shapedirs.shape[2]} of "
            f"'shapedirs' are identity): an avatar's rig needs {MIN_BUNDLE_EXPRESSION} to {bundle.MAX_EXPRESSION} "
            "(FLAME has 100); `diffhead template` accepts this model, but no avatar can be made of it"
        )
    return arrays


@functools.lru_cache(maxsize=8)
def _file_makes_bundle(path: str, where: str, stamp: tuple[int, int]) -> None:
    # ``where`` (the absolute path) and ``stamp`` (mtime, size) key the cache: a batch checks every
    # row, most with the same model; ``path`` as given names it in the message
    try:
        check_makes_bundle(read_head_file(path))
    except (
        UnsafePickleError
    ) as exc:  # a ValueError here: a batch fails the row, not the whole batch
        raise HeadFileError(str(exc)) from None


def check_head_file_makes_bundle(path: str | os.PathLike) -> None:
    """Before anything loads, for the commands that make a bundle (``generate``, each ``batch``
    row): the head model file at ``path`` is readable (:func:`read_head_file`'s errors) and an
    avatar can be made of it (:func:`check_makes_bundle`). Read once per file version."""
    try:
        st = os.stat(path)
        stamp = (st.st_mtime_ns, st.st_size)
    except OSError:
        stamp = (0, -1)  # read_head_file names what is wrong
    _file_makes_bundle(str(path), os.path.abspath(path), stamp)
