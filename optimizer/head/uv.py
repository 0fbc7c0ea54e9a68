"""UV coordinates for the head: the user's FLAME UV file, the head layout, or an xatlas atlas.

UVs are per face corner (``uv_faces`` index ``uv_coords``), so seams keep two UVs for one
vertex. Convention: OBJ's, ``u`` right and ``v`` up in ``[0, 1]``.

Sources, in order of preference:

1. ``head_template.obj`` (``vt`` lines and ``f v/vt ...`` faces) or ``FLAME_texture.npz``
   (``vt``, ``ft``), from the FLAME download page;
2. ``vt`` / ``ft`` stored in the model file (the stand-in head has them);
3. for the FLAME topology (FLAME 2023 Open ships no UVs), the head layout of
   :mod:`optimizer.head.uv_layout`, built from the mesh: one face chart without seams, a seam
   up the back of the head, the eyeballs apart;
4. for any other mesh, an atlas built by xatlas (on FLAME it cuts 132 charts, with seams
   across the face, which is why FLAME gets its own layout).

Built UVs (3 and 4, one to three seconds) are cached as ``diffhead_uv_<kind>_<hash>.npz``
beside the model (or in ``~/.cache/diffhead`` when that folder is read-only), keyed by a
hash of the mesh, so every later run, and the Blender import of a bundle made from it, sees
the same UVs. :func:`default_uvs` says which it used.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from diffhead_formats.npz import read_npz

from ..atomic import atomic_write
from .flame_file import MAX_FACES, HeadFileError
from .obj import ObjError, read_obj

__all__ = ["read_uv_file", "uv_atlas", "build_uv_atlas", "head_layout", "default_uvs"]


def _uv_error(msg: str) -> Exception:
    return HeadFileError(msg)


#: the most elements ``vt`` and ``ft`` of a UV ``.npz`` may declare (checked from their headers):
#: one UV per face corner of the largest head model read (``flame_file.MAX_FACES``), with 3 values
#: each for ``vt`` files that carry a third coordinate
UV_ELEMENTS = {"vt": 3 * MAX_FACES * 3, "ft": MAX_FACES * 3}


def _numeric(name: str, header) -> str | None:
    """Refuse a member whose header declares other than numbers (text, bytes, records)."""
    if header.dtype.kind not in "biuf":
        return f"'{name}' holds {header.dtype}, expected numbers"
    return None


def read_uv_file(path: str | os.PathLike, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner UVs ``(vt, ft)`` from ``head_template.obj`` or ``FLAME_texture.npz``,
    checked against the model's ``faces`` ``(F, 3)``."""
    path = Path(path)
    if not path.is_file():
        raise _uv_error(
            f"{path}: no such UV file (expected head_template.obj or FLAME_texture.npz)"
        )
    if path.suffix.lower() == ".obj":
        try:
            _, obj_faces, vt, ft = read_obj(path)
        except ObjError as exc:
            raise _uv_error(str(exc)) from None
        if len(vt) == 0:
            raise _uv_error(f"{path}: no 'vt' coordinates or no 'f v/vt' faces")
        if obj_faces.shape != faces.shape or not np.array_equal(obj_faces, faces):
            raise _uv_error(
                f"{path}: its faces differ from the model's ({len(obj_faces)} vs {len(faces)} faces): "
                "the UV file must come with the same FLAME topology"
            )
    else:
        # only vt and ft are read, each bounded from its header; other members are not opened
        z = read_npz(path, UV_ELEMENTS, what="UV .npz file", error=HeadFileError, check=_numeric)
        if "vt" not in z or "ft" not in z:
            raise _uv_error(
                f"{path}: missing 'vt'/'ft' (found: {', '.join(sorted(z)) or 'neither'})"
            )
        if z["ft"].dtype.kind not in "iu":
            raise _uv_error(
                f"{path}: 'ft' holds {z['ft'].dtype}, expected integer indices into 'vt'"
            )
        vt, ft = z["vt"].astype(np.float64), z["ft"].astype(np.int64)
        if ft.shape != faces.shape:
            raise _uv_error(
                f"{path}: 'ft' has shape {ft.shape}, the model has {faces.shape[0]} faces"
            )
    if vt.ndim != 2 or vt.shape[1] < 2:
        raise _uv_error(f"{path}: 'vt' has shape {vt.shape}, expected (T, 2)")
    vt = vt[:, :2]
    if ft.min() < 0 or ft.max() >= len(vt) or not np.isfinite(vt).all():
        raise _uv_error(
            f"{path}: UV faces index outside the {len(vt)} UV coordinates, or UVs not finite"
        )
    return vt, ft


def build_uv_atlas(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An xatlas atlas: ``(vt (T, 2), ft (F, 3))`` in the order of ``faces``."""
    import xatlas

    vmapping, indices, uvs = xatlas.parametrize(
        np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(faces, np.uint32)
    )
    if not np.array_equal(vmapping[indices], faces):
        raise RuntimeError("xatlas changed the face order; cannot map its UVs back")
    return uvs.astype(np.float64), indices.astype(np.int64)


def _mesh_key(vertices: np.ndarray, faces: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    h.update(np.round(np.asarray(vertices, np.float64), 6).tobytes())
    return h.hexdigest()[:16]


def _cached(
    kind: str, vertices: np.ndarray, faces: np.ndarray, cache_dir: str | os.PathLike, build
) -> tuple[np.ndarray, np.ndarray]:
    """``build(vertices, faces)``'s ``(vt, ft)``, cached as ``diffhead_uv_<kind>_<hash>.npz``."""
    name = f"diffhead_uv_{kind}_{_mesh_key(vertices, faces)}.npz"
    candidates = [
        Path(cache_dir),
        Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "diffhead",
    ]
    for folder in candidates:
        cached = folder / name
        if cached.is_file():
            try:  # bounded like a user's UV file: the cache sits in the model's folder
                z = read_npz(cached, UV_ELEMENTS, what="UV cache", check=_numeric)
                vt, ft = z["vt"], z["ft"]
                if (
                    vt.ndim == 2
                    and vt.shape[1] == 2
                    and ft.shape == faces.shape
                    and ft.dtype.kind in "iu"
                    and 0 <= ft.min()
                    and ft.max() < len(vt)
                ):
                    return vt, ft
            except (ValueError, OSError, KeyError):
                pass  # a damaged cache entry is rebuilt below
    vt, ft = build(vertices, faces)
    for folder in candidates:
        try:
            with atomic_write(folder / name) as fh:
                np.savez(fh, vt=vt, ft=ft)
            break
        except OSError:
            continue
    return vt, ft


def uv_atlas(
    vertices: np.ndarray, faces: np.ndarray, cache_dir: str | os.PathLike
) -> tuple[np.ndarray, np.ndarray]:
    """The cached xatlas atlas of this mesh; built and cached on first use."""
    return _cached("atlas", vertices, faces, cache_dir, build_uv_atlas)


def head_layout(
    vertices: np.ndarray, faces: np.ndarray, cache_dir: str | os.PathLike
) -> tuple[np.ndarray, np.ndarray]:
    """The cached head layout (:func:`optimizer.head.uv_layout.flame_head_layout`)."""
    from .uv_layout import flame_head_layout

    return _cached("head", vertices, faces, cache_dir, flame_head_layout)


def default_uvs(
    vertices: np.ndarray, faces: np.ndarray, cache_dir: str | os.PathLike
) -> tuple[np.ndarray, np.ndarray, str]:
    """UVs for a model without any: ``(vt, ft, what)``, the head layout for the FLAME
    topology, else the xatlas atlas; ``what`` says which, for the run's log."""
    from .uv_layout import is_flame_topology
    from .uv_measures import chart_count

    if is_flame_topology(faces, len(vertices)):
        vt, ft = head_layout(vertices, faces, cache_dir)
        return vt, ft, "head layout (FLAME topology, built from the mesh)"
    vt, ft = uv_atlas(vertices, faces, cache_dir)
    return vt, ft, f"xatlas atlas ({chart_count(ft, len(vt))} charts)"
