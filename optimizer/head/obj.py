"""Wavefront OBJ with per-corner UVs: reading FLAME's ``head_template.obj``, writing meshes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_write

__all__ = ["read_obj", "write_obj"]


class ObjError(ValueError):
    """An OBJ file could not be read; the message names the file and line."""


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(v (V, 3), f (F, 3), vt (T, 2), ft (F, 3))`` from a triangle OBJ with ``f v/vt`` faces
    (indices 0-based; ``vt``/``ft`` empty when the file has no UVs)."""
    v, vt, f, ft = [], [], [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    if (
                        len(parts) < 4
                    ):  # else one short line makes the list ragged: numpy's error, unnamed
                        raise ValueError("a vertex needs x, y and z")
                    v.append([float(x) for x in parts[1:4]])
                elif parts[0] == "vt":
                    vt.append([float(parts[1]), float(parts[2])])
                elif parts[0] == "f":
                    corners = [c.split("/") for c in parts[1:]]
                    if len(corners) != 3:
                        raise ObjError(
                            f"{path}:{lineno}: only triangles are supported, got {line.strip()!r}"
                        )
                    f.append([int(c[0]) - 1 for c in corners])
                    if all(len(c) > 1 and c[1] for c in corners):
                        ft.append([int(c[1]) - 1 for c in corners])
            except (ValueError, IndexError) as exc:
                if isinstance(exc, ObjError):
                    raise
                raise ObjError(f"{path}:{lineno}: cannot parse {line.strip()!r}") from None
    if ft and len(ft) != len(f):
        raise ObjError(f"{path}: {len(f) - len(ft)} faces have no UV indices")
    return (
        np.asarray(v, np.float64).reshape(-1, 3),
        np.asarray(f, np.int64).reshape(-1, 3),
        np.asarray(vt, np.float64).reshape(-1, 2),
        np.asarray(ft, np.int64).reshape(-1, 3),
    )


def write_obj(
    path: str | os.PathLike,
    vertices: np.ndarray,
    faces: np.ndarray,
    uv_coords: np.ndarray | None = None,
    uv_faces: np.ndarray | None = None,
) -> Path:
    """Write a triangle OBJ (atomically), with ``f v/vt`` faces when UVs are given."""
    path = Path(path)
    lines = ["# written by diffhead"]
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in vertices]
    if uv_coords is not None:
        lines += [f"vt {u:.7g} {w:.7g}" for u, w in uv_coords]
        lines += [
            f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
            for (a, b, c), (ta, tb, tc) in zip(faces, uv_faces)
        ]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    with atomic_write(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path
