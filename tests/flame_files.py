"""Generated FLAME-format model files for the tests (FLAME's key names and layouts).

``random_flame`` builds a random but valid FLAME-layout model; the ``write_*`` functions save
it the way each FLAME release stores it (2020: chumpy-wrapped arrays in a protocol-2 pickle;
2023: numpy arrays and a scipy sparse ``J_regressor``; ``.npz``: dense arrays).
"""

from __future__ import annotations

import pickle
import sys
import types
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import trimesh

FLAME_KINTREE = np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.uint32)


def random_flame(seed: int = 0, num_components: int = 400) -> dict:
    """A small random FLAME-layout model: a sphere head and two eyeball spheres."""
    rng = np.random.default_rng(seed)
    head = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    eye = trimesh.creation.icosphere(subdivisions=1, radius=0.012)
    parts = [
        head.vertices,
        eye.vertices + [0.031, 0.023, 0.08],
        eye.vertices + [-0.031, 0.023, 0.08],
    ]
    faces = [
        head.faces,
        eye.faces + len(head.vertices),
        eye.faces + len(head.vertices) + len(eye.vertices),
    ]
    v = np.concatenate(parts)
    V = len(v)
    J_regressor = np.zeros((5, V))
    for j in range(5):
        idx = rng.choice(V, size=12, replace=False)
        w = rng.uniform(0.1, 1.0, size=12)
        J_regressor[j, idx] = w / w.sum()
    weights = rng.dirichlet(np.full(5, 0.5), size=V)
    return {
        "v_template": v,
        "f": np.concatenate(faces).astype(np.uint32),
        "shapedirs": rng.normal(scale=2e-3, size=(V, 3, num_components)),
        "posedirs": rng.normal(scale=1e-2, size=(V, 3, 36)),
        "J_regressor": J_regressor,
        "weights": weights,
        "kintree_table": FLAME_KINTREE.copy(),
    }


def random_bundle_rig(num_components: int = 12) -> dict:
    """:func:`random_flame` in a bundle's layout (``RIG_KEYS``: integer faces and kintree, UVs)."""
    m = random_flame(num_components=num_components)
    rng = np.random.default_rng(1)
    return {
        "v_template": m["v_template"],
        "f": m["f"].astype(np.int64),
        "shapedirs": m["shapedirs"],
        "posedirs": m["posedirs"],
        "J_regressor": m["J_regressor"],
        "weights": m["weights"],
        "kintree_table": m["kintree_table"].astype(np.int64),
        "vt": rng.random((10, 2)),
        "ft": rng.integers(0, 10, size=m["f"].shape),
    }


class _FakeChumpyArray:
    """Pickles like ``chumpy.ch.Ch``: module/class path and a ``__dict__`` with ``x``."""

    def __init__(self, x):
        self.x = np.asarray(x, dtype=np.float64)
        self._dirty_vars = set()
        self._itr = None
        self._make_dense = False
        self._make_sparse = False


def fake_module_pickle(data, classes: dict[str, type], protocol: int = 2) -> bytes:
    """``pickle.dumps(data)`` with ``classes`` (``"module.Name" -> class``) pickled under those
    module paths, as if chumpy or scipy were the writers (neither need be installed: the modules
    exist only while pickling)."""
    saved = dict(sys.modules)
    try:
        for path, cls in classes.items():
            module_name, name = path.rsplit(".", 1)
            if module_name in saved:
                raise ValueError(f"{module_name} is a real, imported module: not patched")
            parts = module_name.split(".")
            for i in range(1, len(parts) + 1):
                sys.modules.setdefault(".".join(parts[:i]), types.ModuleType(".".join(parts[:i])))
            module = sys.modules[module_name]
            cls.__module__, cls.__qualname__, cls.__name__ = module_name, name, name
            setattr(module, name, cls)
        return pickle.dumps(data, protocol=protocol)
    finally:
        for k in set(sys.modules) - set(saved):
            sys.modules.pop(k, None)
        sys.modules.update(saved)


def write_flame2020(path: Path, model: dict) -> Path:
    """chumpy-wrapped arrays, as FLAME 2020 ``generic_model.pkl`` (chumpy need not be installed
    to write or read it)."""
    data = {
        "v_template": _FakeChumpyArray(model["v_template"]),
        "f": model["f"],
        "shapedirs": _FakeChumpyArray(model["shapedirs"]),
        "posedirs": _FakeChumpyArray(model["posedirs"]),
        "J_regressor": sp.csc_matrix(model["J_regressor"]),
        "weights": _FakeChumpyArray(model["weights"]),
        "kintree_table": model["kintree_table"],
        "J": _FakeChumpyArray(model["J_regressor"] @ model["v_template"]),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
    path.write_bytes(fake_module_pickle(data, {"chumpy.ch.Ch": _FakeChumpyArray}))
    return path


def write_flame2023(path: Path, model: dict) -> Path:
    data = dict(model)
    if "J_regressor" in model:
        data["J_regressor"] = sp.csc_matrix(model["J_regressor"])
        data["J"] = model["J_regressor"] @ model["v_template"]
    path.write_bytes(pickle.dumps(data, protocol=4))
    return path


def write_npz(path: Path, model: dict) -> Path:
    np.savez(path, **model)
    return path
