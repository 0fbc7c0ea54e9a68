"""FLAME parameter sequence files (``.npz``), read with numpy only (the optimiser samples
expressions from them; the Blender add-on keyframes them).

``expression`` ``(T, E)`` and ``pose`` ``(T, 15)``, the axis-angle of FLAME's joints root,
neck, jaw, left eye, right eye; optional ``fps``. Tracker layouts are accepted where cheap:
``exp`` / ``expr`` for ``expression``, and instead of ``pose`` the parts ``global_pose`` /
``root_pose`` / ``rotation`` ``(T, 3)``, ``neck_pose`` ``(T, 3)``, ``jaw_pose`` ``(T, 3)``,
``eyes_pose`` ``(T, 6)`` (or ``left_eye_pose`` / ``right_eye_pose``); missing parts are zero.
Two names for one part (``expression`` and ``exp``, ``pose`` and ``jaw_pose``, ``eyes_pose``
and ``left_eye_pose``...) are refused, never one silently chosen; so are values beyond
:data:`MAX_VALUE`.
"""

from __future__ import annotations

import os
from pathlib import Path, PurePath

import numpy as np

from .npz import NpyHeader, read_npz

__all__ = ["FlameSequence", "SequenceTooLarge", "load_sequence", "write_sequence"]


class SequenceTooLarge(ValueError):
    """A sequence holds more numbers than its reader takes (``load_sequence(max_values=)``)."""


class FlameSequence:
    """A loaded sequence: ``expression (T, E)`` and ``pose (T, 15)`` float32 arrays; ``name`` is
    what an animation of it is called (default: its file's name without the extension)."""

    def __init__(
        self,
        expression: np.ndarray,
        pose: np.ndarray,
        source: str = "",
        fps: float | None = None,
        name: str = "",
    ) -> None:
        self.expression = expression
        self.pose = pose
        self.source = source
        self.fps = fps
        self.name = name or (PurePath(str(source)).stem if source else "")

    def __len__(self) -> int:
        return len(self.pose)


#: bounds checked before anything is loaded: about an hour at 25 fps; FLAME has 100 expression
#: components (a tracker may write a few hundred), and frame rates outside [1, 1000] are not video
MAX_FRAMES = 100_000
MAX_EXPRESSION = 1_000
FPS_RANGE = (1.0, 1000.0)
#: the largest magnitude of a coefficient or an axis-angle component: FLAME's expression
#: coefficients lie within about +-10 and axis-angles within +-2 pi, so a larger value is a
#: wrong file (raw integers read as coefficients), not an animation
MAX_VALUE = 1_000.0
#: each part's names; a file gives at most one name of each group
_POSE_GROUPS = (
    ("pose", "global_pose", "root_pose", "rotation"),
    ("pose", "neck_pose"),
    ("pose", "jaw_pose"),
    ("pose", "eyes_pose", "left_eye_pose"),
    ("pose", "eyes_pose", "right_eye_pose"),
)

_EXPRESSION_NAMES = ("expression", "exp", "expr")
#: the members this format names, with the most elements each may declare (checked from its
#: header before it is read); a file's other members are never opened (trackers add their own)
MEMBER_ELEMENTS = {
    **{name: MAX_FRAMES * MAX_EXPRESSION for name in _EXPRESSION_NAMES},
    "pose": MAX_FRAMES * 15,
    **{
        name: MAX_FRAMES * 3
        for name in (
            "global_pose",
            "root_pose",
            "rotation",
            "neck_pose",
            "jaw_pose",
            "left_eye_pose",
            "right_eye_pose",
        )
    },
    "eyes_pose": MAX_FRAMES * 6,
    "fps": MAX_FRAMES,  # one number; a longer array is refused with its shape once read
}


def _first(d: dict, *names: str):
    for n in names:
        if n in d:
            return n
    return None


def _float_array(path: Path, key: str, value: np.ndarray) -> np.ndarray:
    if value.dtype.kind not in "biuf":
        raise ValueError(f"{path}: '{key}' holds {value.dtype} values, expected numbers")
    return np.asarray(value, dtype=np.float32)


def _fps(path: Path, value: np.ndarray) -> float:
    if value.shape not in ((), (1,)) or value.dtype.kind not in "iuf":
        raise ValueError(
            f"{path}: 'fps' must be one number, found shape {value.shape} of {value.dtype}"
        )
    fps = float(value.reshape(()))
    lo, hi = FPS_RANGE
    if not (np.isfinite(fps) and lo <= fps <= hi):
        raise ValueError(f"{path}: 'fps' is {fps!r}, expected a frame rate in [{lo:g}, {hi:g}]")
    return fps


def _frames(name: str, header: NpyHeader) -> str | None:
    if name != "fps" and header.shape and header.shape[0] > MAX_FRAMES:
        return f"'{name}' has {header.shape[0]} frames, more than the {MAX_FRAMES} a sequence may have; split it"
    return None


def load_sequence(path: str | os.PathLike, max_values: int | None = None) -> FlameSequence:
    """Read a FLAME parameter sequence (module docstring); errors name the file and key.
    Only the members the format names are read, each one's size checked from its header first
    (:data:`MEMBER_ELEMENTS`, :data:`MAX_FRAMES`); other members are ignored. ``max_values``:
    the most numbers the caller takes in one member (a viewer's bound, well below the
    format's), checked from the headers too (:class:`SequenceTooLarge`)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a folder, expected a sequence .npz file")
    too_large: list[str] = []

    def check(name: str, header: NpyHeader) -> str | None:
        if max_values is not None and header.size > max_values:
            too_large.append(name)
            return (
                f"'{name}' holds {header.size:,} numbers ({' x '.join(map(str, header.shape))}), "
                f"more than the {max_values:,} this reader takes"
            )
        return _frames(name, header)

    try:
        d = read_npz(path, MEMBER_ELEMENTS, what=".npz sequence", check=check)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such sequence file") from None
    except ValueError as exc:
        raise (SequenceTooLarge(str(exc)) if too_large else exc) from None
    for group in (_EXPRESSION_NAMES, *_POSE_GROUPS):
        given = [name for name in group if name in d]
        if len(given) > 1:
            raise ValueError(
                f"{path}: gives both {given[0]!r} and {given[1]!r}, two names for the same "
                "part; keep one"
            )
    key = _first(d, *_EXPRESSION_NAMES)
    if key is None:
        raise ValueError(f"{path}: no 'expression' array (nor 'exp' or 'expr')")
    expression = _float_array(path, key, d[key])
    if (
        expression.ndim != 2
        or expression.shape[0] < 1
        or not 1 <= expression.shape[1] <= MAX_EXPRESSION
    ):
        raise ValueError(
            f"{path}: '{key}' has shape {expression.shape}, expected (T, E) with T >= 1 frames and "
            f"1 <= E <= {MAX_EXPRESSION} components"
        )
    T = len(expression)
    if "pose" in d:
        pose = _float_array(path, "pose", d["pose"])
        if pose.shape not in ((T, 15), (T, 5, 3)):
            raise ValueError(
                f"{path}: 'pose' has shape {pose.shape}, expected ({T}, 15) or ({T}, 5, 3): one row of "
                "root, neck, jaw, left eye, right eye axis-angles per frame"
            )
        pose = pose.reshape(T, 15)
    else:
        pose = np.zeros((T, 15), np.float32)
        parts = {0: ("global_pose", "root_pose", "rotation"), 1: ("neck_pose",), 2: ("jaw_pose",)}
        slots = [(joint, _first(d, *names), 3) for joint, names in parts.items()]
        slots += [
            (3, _first(d, "eyes_pose"), 6),
            (3, _first(d, "left_eye_pose"), 3),
            (4, _first(d, "right_eye_pose"), 3),
        ]
        for joint, k, width in slots:
            if k is None:
                continue
            value = _float_array(path, k, d[k])
            if value.shape not in ((T, width), (T, 1, width)):
                raise ValueError(f"{path}: '{k}' has shape {value.shape}, expected ({T}, {width})")
            pose[:, 3 * joint : 3 * joint + width] = value.reshape(T, width)
    if not (np.isfinite(expression).all() and np.isfinite(pose).all()):
        raise ValueError(f"{path}: contains NaN or Inf values")
    for name, values in ((key, expression), ("pose", pose)):
        largest = float(np.abs(values).max())
        if largest > MAX_VALUE:
            raise ValueError(
                f"{path}: '{name}' holds a value of magnitude {largest:.3g}; FLAME coefficients "
                f"and axis-angles lie within +-{MAX_VALUE:g} (is it raw integers?)"
            )
    fps = _fps(path, d["fps"]) if "fps" in d else None
    return FlameSequence(expression, pose, str(path), fps)


def write_sequence(
    path: str | os.PathLike, sequence: FlameSequence, extra: dict[str, np.ndarray] | None = None
) -> Path:
    """Write ``sequence`` as the ``.npz`` that :func:`load_sequence` reads (``expression``
    float32 ``(T, E)``, ``pose`` float32 ``(T, 15)``, ``fps`` when known), with a writer's own
    ``extra`` members beside them (a tracker's; readers never open them). The file is written to
    a hidden temporary beside ``path`` and renamed: ``path`` is the old file or the whole new one."""
    path = Path(path)
    expression = np.asarray(sequence.expression, np.float32)
    pose = np.asarray(sequence.pose, np.float32).reshape(len(sequence.pose), -1)
    T = len(expression)
    if expression.ndim != 2 or not 1 <= T <= MAX_FRAMES or pose.shape != (T, 15):
        raise ValueError(
            f"{path}: a sequence needs expression (T, E) and pose (T, 15) with 1 <= T <= {MAX_FRAMES}; "
            f"got {expression.shape} and {pose.shape}"
        )
    if not (np.isfinite(expression).all() and np.isfinite(pose).all()):
        raise ValueError(f"{path}: the sequence has NaN or Inf values; not written")
    arrays = {"expression": expression, "pose": pose}
    if sequence.fps is not None:
        if not FPS_RANGE[0] <= float(sequence.fps) <= FPS_RANGE[1]:
            raise ValueError(f"{path}: fps {sequence.fps} is outside {FPS_RANGE}")
        arrays["fps"] = np.float64(sequence.fps)
    for name, value in (extra or {}).items():
        if name in arrays or name in MEMBER_ELEMENTS:
            raise ValueError(
                f"{path}: an extra member may not be named {name!r} (the format's own)"
            )
        arrays[name] = np.asarray(value)
    tmp = path.with_name(f".{path.name}.partial")
    try:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
