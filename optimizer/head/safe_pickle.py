"""Allow-listed unpickling of FLAME files.

A pickle is a program: ``pickle.load`` will call any importable function the file names
(``os.system`` included). FLAME model files, region masks and landmark embeddings are
pickles, so we read them with an :class:`pickle.Unpickler` whose ``find_class`` only hands
out a short list of harmless constructors:

- numpy array and dtype reconstruction (both the ``numpy.core`` and the numpy-2
  ``numpy._core`` module paths, so files written with numpy 2 load under numpy 1.26);
- ``scipy.sparse`` matrices, which are *not* rebuilt through scipy but captured as their
  state dict and converted with :func:`sparse_to_dense` (old and new scipy store different
  attribute names, and this way no scipy constructor runs on untrusted state);
- ``chumpy`` objects (FLAME 2020 wraps its arrays in ``chumpy.ch.Ch``), captured the same
  way without chumpy being installed: their array is ``state["x"]``;
- a few builtins that plain data needs (``set``, ``frozenset``, ``OrderedDict``,
  ``_codecs.encode`` which Python 3 uses for ``bytes`` in protocol-2 pickles, and ``bytes``
  itself, which it uses for an empty one: only from nothing, bytes or a string, never from a
  count, which would allocate).

Anything else raises :class:`UnsafePickleError` before it is called. Sizes are bounded: a
captured sparse matrix is made dense only up to :data:`MAX_DENSE_ELEMENTS`, nesting of captured
objects (a chumpy array whose array is itself, say) up to :data:`MAX_NESTING`, and a pickle
that recurses or asks for more memory than there is is an error naming the file.
"""

from __future__ import annotations

import collections
import importlib
import io
import os
import pickle
from typing import Any

import numpy as np

__all__ = [
    "UnsafePickleError",
    "CapturedObject",
    "safe_load",
    "to_array",
    "sparse_to_dense",
]


#: the most elements a captured sparse matrix may have once dense (FLAME's largest, the 5 x 5023
#: joint regressor of FLAME 2020 or a 16k x 5k upsampling matrix, are far below)
MAX_DENSE_ELEMENTS = 200_000_000
#: captured objects inside captured objects (chumpy wraps an array once)
MAX_NESTING = 8


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle asked for a class or function that is not on the allow-list."""


class CapturedObject:
    """Stand-in for a chumpy or scipy.sparse object: keeps the pickled state, runs nothing.

    ``kind`` is the ``module.name`` the pickle asked for.
    """

    kind = "?"
    state: Any = None  # protocol-2 NEWOBJ creates instances without calling __init__

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def __repr__(self) -> str:
        return f"<captured {self.kind}>"


def _captured_class(kind: str) -> type:
    return type("Captured", (CapturedObject,), {"kind": kind})


def _reconstructor(cls: type, base: type, state: Any) -> Any:
    """Safe version of ``copyreg._reconstructor`` (protocol 0/1 object creation).

    Only ever creates our own capture objects (or plain ``object`` subclasses we allowed).
    """
    if not (isinstance(cls, type) and issubclass(cls, CapturedObject)) or base is not object:
        raise UnsafePickleError(f"refusing copyreg._reconstructor({cls!r}, {base!r})")
    return cls.__new__(cls)


def _numpy_attr(module: str, name: str) -> Any:
    # numpy 2 writes numpy._core.*, numpy 1.26 reads numpy.core.*: map both to this numpy
    if module == "numpy":
        return getattr(np, name)
    package = "numpy._core" if int(np.__version__.split(".")[0]) >= 2 else "numpy.core"
    return getattr(importlib.import_module(f"{package}.{module.rsplit('.', 1)[-1]}"), name)


_NUMPY_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
}

_SPARSE_NAMES = {
    "csc_matrix", "csr_matrix", "coo_matrix",
    "csc_array", "csr_array", "coo_array",
}

def _bytes(*args: Any) -> bytes:
    """``bytes`` as protocol-2 pickles use it (``bytes()`` for b"", or from bytes / a string and
    its encoding); ``bytes(n)`` of a count is refused: it would allocate ``n`` bytes."""
    if not args:
        return b""
    if isinstance(args[0], (bytes, bytearray)) and len(args) == 1:
        return bytes(args[0])
    if isinstance(args[0], str) and len(args) == 2 and isinstance(args[1], str):
        return args[0].encode(args[1])
    raise UnsafePickleError(f"refusing bytes() of {type(args[0]).__name__}")


_BUILTINS = {
    ("builtins", "bytes"): _bytes,
    ("__builtin__", "bytes"): _bytes,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "object"): object,
    ("__builtin__", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("__builtin__", "object"): object,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
}


class _AllowListUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_ALLOWED:
            return _numpy_attr(module, name)
        if (module, name) in _BUILTINS:
            return _BUILTINS[(module, name)]
        if module == "_codecs" and name == "encode":
            import codecs

            return codecs.encode
        if module.startswith("scipy.sparse") and name in _SPARSE_NAMES:
            return _captured_class(f"scipy.sparse.{name}")
        if module == "chumpy" or module.startswith("chumpy."):
            return _captured_class(f"{module}.{name}")
        raise UnsafePickleError(
            f"refusing to load '{module}.{name}': it is not on the allow-list of "
            "classes a FLAME file may contain (numpy arrays, scipy.sparse matrices, "
            "chumpy arrays)"
        )


def safe_load(path: str | os.PathLike, *, what: str = "file") -> Any:
    """Unpickle ``path`` with the allow-list; latin-1 for Python-2 era FLAME files.

    Raises :class:`UnsafePickleError` for a disallowed class (nothing is called) and
    ``ValueError`` naming the file for a truncated or corrupt pickle.
    """
    with open(path, "rb") as f:
        data = f.read()
    try:
        return _AllowListUnpickler(io.BytesIO(data), encoding="latin1").load()
    except UnsafePickleError as exc:
        raise UnsafePickleError(f"{path}: {exc}") from None
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, IndexError,
            AttributeError, KeyError, RecursionError, MemoryError, OverflowError) as exc:
        raise ValueError(f"{path}: not a readable {what} pickle ({type(exc).__name__}: "
                         f"{str(exc)[:200]})") from None


def _state_dict(obj: CapturedObject) -> dict:
    state = obj.state
    # Protocol-2 BUILD may pass (state, slotstate)
    if isinstance(state, tuple) and len(state) == 2 and isinstance(state[0], dict):
        state = state[0]
    if not isinstance(state, dict):
        raise ValueError(f"{obj.kind} object without a state dict")
    return state


def sparse_to_dense(obj: CapturedObject) -> np.ndarray:
    """Dense array from a captured scipy.sparse matrix (csc, csr or coo; old or new scipy)."""
    import scipy.sparse as sp

    state = _state_dict(obj)
    shape = state.get("_shape", state.get("shape"))
    if shape is None:
        raise ValueError(f"{obj.kind} without a shape")
    shape = tuple(int(s) for s in shape)
    if len(shape) != 2 or min(shape) < 0 or shape[0] * shape[1] > MAX_DENSE_ELEMENTS:
        raise ValueError(f"{obj.kind} of shape {shape}: a FLAME matrix has two dimensions and at most "
                         f"{MAX_DENSE_ELEMENTS} elements")
    fmt = obj.kind.rsplit(".", 1)[-1][:3]
    if fmt in ("csc", "csr"):
        cls = sp.csc_matrix if fmt == "csc" else sp.csr_matrix
        m = cls((np.asarray(state["data"]), np.asarray(state["indices"]),
                 np.asarray(state["indptr"])), shape=shape)
    else:
        if "coords" in state:
            row, col = state["coords"]
        else:
            row, col = state["row"], state["col"]
        m = sp.coo_matrix((np.asarray(state["data"]), (np.asarray(row), np.asarray(col))),
                          shape=shape)
    return np.asarray(m.toarray())


def to_array(value: Any, _depth: int = 0) -> Any:
    """Turn captured chumpy / sparse objects into numpy arrays; other values unchanged."""
    if isinstance(value, CapturedObject):
        if _depth >= MAX_NESTING:
            raise ValueError(f"{value.kind} objects nested more than {MAX_NESTING} deep (one that holds itself?)")
        if value.kind.startswith("scipy.sparse"):
            return sparse_to_dense(value)
        state = _state_dict(value)
        if "x" not in state:
            raise ValueError(
                f"a chumpy expression ({value.kind}) cannot be evaluated without chumpy; "
                "only plain chumpy arrays (chumpy.ch.Ch) are supported"
            )
        return np.asarray(to_array(state["x"], _depth + 1))
    return value
