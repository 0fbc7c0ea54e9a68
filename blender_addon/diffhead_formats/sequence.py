"""FLAME parameter sequence files (``.npz``), read with numpy only (the optimiser samples
expressions from them; the Blender add-on keyframes them).

``expression`` ``(T, E)`` and ``pose`` ``(T, 15)``, the axis-angle of FLAME's joints root,
neck, jaw, left eye, right eye; optional ``fps``. Tracker layouts are accepted where cheap:
``exp`` / ``expr`` for ``expression``, and instead of ``pose`` the parts ``global_pose`` /
``root_pose`` / ``rotation`` ``(T, 3)``, ``neck_pose`` ``(T, 3)``, ``jaw_pose`` ``(T, 3)``,
``eyes_pose`` ``(T, 6)`` (or ``left_eye_pose`` / ``right_eye_pose``); missing parts are zero.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

__all__ = ["FlameSequence", "load_sequence"]


class FlameSequence:
    """A loaded sequence: ``expression (T, E)`` and ``pose (T, 15)`` float32 arrays."""

    def __init__(self, expression: np.ndarray, pose: np.ndarray, source: str = "", fps: float | None = None) -> None:
        self.expression = expression
        self.pose = pose
        self.source = source
        self.fps = fps

    def __len__(self) -> int:
        return len(self.pose)


def _first(d: dict, *names: str):
    for n in names:
        if n in d:
            return n
    return None


def load_sequence(path: str | os.PathLike) -> FlameSequence:
    """Read a FLAME parameter sequence (module docstring); errors name the file and key."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such sequence file") from None
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz sequence ({exc})") from None
    key = _first(d, "expression", "exp", "expr")
    if key is None:
        raise ValueError(f"{path}: no 'expression' array (found: {sorted(d)})")
    expression = np.asarray(d[key], dtype=np.float32)
    if expression.ndim != 2:
        raise ValueError(f"{path}: '{key}' has shape {expression.shape}, expected (T, E)")
    T = len(expression)
    if "pose" in d:
        pose = np.asarray(d["pose"], dtype=np.float32).reshape(T, -1) if d["pose"].size == T * 15 else None
        if pose is None:
            raise ValueError(f"{path}: 'pose' has shape {d['pose'].shape}, expected ({T}, 15)")
    else:
        pose = np.zeros((T, 15), np.float32)
        parts = {0: ("global_pose", "root_pose", "rotation"), 1: ("neck_pose",), 2: ("jaw_pose",)}
        for joint, names in parts.items():
            k = _first(d, *names)
            if k is not None:
                pose[:, 3 * joint:3 * joint + 3] = np.asarray(d[k], np.float32).reshape(T, 3)
        k = _first(d, "eyes_pose")
        if k is not None:
            pose[:, 9:15] = np.asarray(d[k], np.float32).reshape(T, 6)
        for joint, name in ((3, "left_eye_pose"), (4, "right_eye_pose")):
            if name in d:
                pose[:, 3 * joint:3 * joint + 3] = np.asarray(d[name], np.float32).reshape(T, 3)
    if not (np.isfinite(expression).all() and np.isfinite(pose).all()):
        raise ValueError(f"{path}: contains NaN or Inf values")
    fps = float(np.asarray(d["fps"])) if "fps" in d else None
    return FlameSequence(expression, pose, str(path), fps)
