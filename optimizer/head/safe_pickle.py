"""Allow-listed unpickling of FLAME files.

A pickle is a program: ``pickle.load`` will call any importable function the file names
(``os.system`` included). FLAME model files, region masks and landmark embeddings are
pickles, so we read them with an :class:`pickle.Unpickler` whose ``find_class`` only hands
out a short list of harmless constructors:

- numpy array and dtype reconstruction (both the ``numpy.core`` and the numpy-2
  ``numpy._core`` module paths, so files written with numpy 2 load under numpy 1.26), the
  array's declared shape bounded before it is allocated; ``numpy.ndarray`` itself only as the
  type ``_reconstruct`` is given (called directly it could lay any shape over any buffer);
- ``scipy.sparse`` matrices, which are *not* rebuilt through scipy but captured as their
  state dict and converted with :func:`sparse_to_dense` (old and new scipy store different
  attribute names, and this way no scipy constructor runs on untrusted state);
- ``chumpy`` objects (FLAME 2020 wraps its arrays in ``chumpy.ch.Ch``), captured the same
  way without chumpy being installed: their array is ``state["x"]``;
- a few builtins that plain data needs (``set``, ``frozenset``, ``OrderedDict``,
  ``_codecs.encode`` which Python 3 uses for ``bytes`` in protocol-2 pickles: only of a string
  with a text encoding, and ``bytes`` itself, which it uses for an empty one: only from
  nothing, bytes or a string, never from a count, which would allocate).

Anything else raises :class:`UnsafePickleError` before it is called. Sizes are bounded: an
array (as its pickle declares it) and a captured sparse matrix made dense have at most
:data:`MAX_DENSE_ELEMENTS`, nested lists made an array at most :data:`MAX_LIST_ELEMENTS`
(a pickle may repeat one list by reference, so a small file can nest to any size), nesting of
captured objects (a chumpy array whose array is itself, say) up to :data:`MAX_NESTING`, and a
pickle that recurses or asks for more memory than there is is an error naming the file.
"""

from __future__ import annotations

import collections
import importlib
import io
import math
import os
import pickle
from typing import Any

import numpy as np

__all__ = [
    "UnsafePickleError",
    "CapturedObject",
    "safe_load",
    "to_array",
    "dense_array",
    "sparse_to_dense",
]


#: the most elements an array in a pickle may declare, and a captured sparse matrix may have once
#: dense (FLAME's largest, the 5023 x 3 x 400 shapedirs, a 16k x 5k upsampling matrix, are far
#: below); in bytes at most as many float64s (1.6 GB)
MAX_DENSE_ELEMENTS = 200_000_000
#: the most numbers nested lists may hold to be made an array (each is counted, one at a time)
MAX_LIST_ELEMENTS = 10_000_000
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


def _check_declared(shape: tuple[int, ...], dtype: np.dtype, what: str) -> None:
    """Refuse (``ValueError``) an array of ``shape`` and ``dtype`` larger than the bound, before
    anything is allocated."""
    size = math.prod(shape)
    if (
        min(shape, default=0) < 0
        or size > MAX_DENSE_ELEMENTS
        or size * dtype.itemsize > 8 * MAX_DENSE_ELEMENTS
    ):
        raise ValueError(
            f"{what} of shape {shape} ({dtype}): an array in a FLAME file has at most "
            f"{MAX_DENSE_ELEMENTS} elements and {8 * MAX_DENSE_ELEMENTS / 1e9:g} GB"
        )


def _ndarray(*args: Any, **kwargs: Any) -> Any:
    """``numpy.ndarray`` as a pickle names it: the type handed to ``_reconstruct``, never called
    (``ndarray(shape, dtype, buffer, offset, strides)`` may lay any shape over a few bytes)."""
    raise UnsafePickleError(
        "refusing to call numpy.ndarray directly (arrays are rebuilt with _reconstruct)"
    )


def _reconstruct_array(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """numpy's ``_reconstruct`` (how a pickle creates an array before its state fills it in) for
    plain arrays only, its declared size bounded first; zero-filled, not uninitialised memory,
    should the state never come."""
    if subtype is not _ndarray and subtype is not np.ndarray:
        raise UnsafePickleError(f"refusing to reconstruct an array of type {subtype!r}")
    shape = tuple(int(n) for n in shape) if isinstance(shape, (tuple, list)) else (int(shape),)
    dtype = np.dtype(dtype)
    _check_declared(shape, dtype, "an array")
    return np.zeros(shape, dtype)


_NUMPY_RECONSTRUCT = {
    ("numpy", "ndarray"): _ndarray,
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct_array,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct_array,
}

_NUMPY_ALLOWED = {
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
}

_SPARSE_NAMES = {
    "csc_matrix",
    "csr_matrix",
    "coo_matrix",
    "csc_array",
    "csr_array",
    "coo_array",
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


#: the encodings Python's pickler uses for ``bytes`` in protocols 0-2 (latin-1), and plain text ones
_TEXT_ENCODINGS = frozenset(
    {"latin1", "latin-1", "iso-8859-1", "iso8859-1", "utf-8", "utf8", "ascii"}
)


def _encode(text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
    """``_codecs.encode`` as pickles use it: a string in a text encoding. Other codecs are
    refused, not looked up (a lookup by name imports ``encodings.<name>``; bytes codecs such as
    zlib or base64 turn data into other data)."""
    if not (
        isinstance(text, str)
        and isinstance(encoding, str)
        and encoding.lower() in _TEXT_ENCODINGS
        and errors == "strict"
    ):
        raise UnsafePickleError(
            f"refusing _codecs.encode({type(text).__name__}, {str(encoding)[:40]!r}): a FLAME "
            f"pickle only encodes text, with one of {', '.join(sorted(_TEXT_ENCODINGS))}"
        )
    return text.encode(encoding)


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
        if (module, name) in _NUMPY_RECONSTRUCT:
            return _NUMPY_RECONSTRUCT[(module, name)]
        if (module, name) in _NUMPY_ALLOWED:
            return _numpy_attr(module, name)
        if (module, name) in _BUILTINS:
            return _BUILTINS[(module, name)]
        if module == "_codecs" and name == "encode":
            return _encode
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
    except (
        EOFError,
        pickle.UnpicklingError,
        ValueError,
        TypeError,
        IndexError,
        AttributeError,
        KeyError,
        LookupError,
        RecursionError,
        MemoryError,
        OverflowError,
    ) as exc:
        raise ValueError(
            f"{path}: not a readable {what} pickle ({type(exc).__name__}: {str(exc)[:200]})"
        ) from None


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
        raise ValueError(
            f"{obj.kind} of shape {shape}: a FLAME matrix has two dimensions and at most "
            f"{MAX_DENSE_ELEMENTS} elements"
        )
    fmt = obj.kind.rsplit(".", 1)[-1][:3]
    if fmt in ("csc", "csr"):
        cls = sp.csc_matrix if fmt == "csc" else sp.csr_matrix
        m = cls(
            (np.asarray(state["data"]), np.asarray(state["indices"]), np.asarray(state["indptr"])),
            shape=shape,
        )
    else:
        if "coords" in state:
            row, col = state["coords"]
        else:
            row, col = state["row"], state["col"]
        m = sp.coo_matrix(
            (np.asarray(state["data"]), (np.asarray(row), np.asarray(col))), shape=shape
        )
    return np.asarray(m.toarray())


def to_array(value: Any, _depth: int = 0) -> Any:
    """Turn captured chumpy / sparse objects into numpy arrays; other values unchanged."""
    if isinstance(value, CapturedObject):
        if _depth >= MAX_NESTING:
            raise ValueError(
                f"{value.kind} objects nested more than {MAX_NESTING} deep (one that holds itself?)"
            )
        if value.kind.startswith("scipy.sparse"):
            return sparse_to_dense(value)
        state = _state_dict(value)
        if "x" not in state:
            raise ValueError(
                f"a chumpy expression ({value.kind}) cannot be evaluated without chumpy; "
                "only plain chumpy arrays (chumpy.ch.Ch) are supported"
            )
        return _as_array(to_array(state["x"], _depth + 1))
    return value


def _check_nested(value: list | tuple) -> None:
    """Refuse (``ValueError``) nested lists of more than :data:`MAX_LIST_ELEMENTS` items, counting
    them one by one (shared references included, as ``np.asarray`` would see them) and stopping
    at the bound."""
    count, stack = 0, [value]
    while stack:
        item = stack.pop()
        count += 1
        # every item on the stack is still to be counted: refuse before a long list is copied onto it
        if (
            count + len(stack) + (len(item) if isinstance(item, (list, tuple)) else 0)
            > MAX_LIST_ELEMENTS
        ):
            raise ValueError(
                f"nested lists of more than {MAX_LIST_ELEMENTS} items: too large for an array in a "
                "FLAME file"
            )
        if isinstance(item, (list, tuple)):
            stack.extend(item)


def _as_array(value: Any, dtype: Any = None) -> Any:
    if isinstance(value, (list, tuple)):
        _check_nested(value)
    return np.asarray(value, dtype=dtype)


def dense_array(value: Any, dtype: Any = None) -> np.ndarray:
    """``value`` (a loaded array, captured chumpy / sparse object or nested lists) as a numpy
    array, every step within the bounds (module docstring); ``ValueError`` or ``TypeError``
    for what is not one."""
    return _as_array(to_array(value), dtype)
