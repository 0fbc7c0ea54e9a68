"""Reading ``.npy`` and ``.npz`` files from untrusted sources, bounded before anything is
allocated (numpy and the standard library only).

``np.load`` of an ``.npz`` reads any member it is asked for and trusts the shape its ``.npy``
header declares (a 1 kB file may declare 10^12 elements); a member saved without the ``.npy``
suffix comes back as raw bytes. These readers open only the members a format names, check each
one's declared shape and dtype from its header against the caller's bound, and only then read
its data. Members the format does not name are never opened: tracking tools and other writers
add their own arrays, and those are neither loaded nor refused. A named member that is not an
``.npy`` array, an object array (which would need pickle) and a value type wider than
:data:`MAX_ITEMSIZE` bytes are refused. Errors are the caller's error class (a ``ValueError``),
the message starting with the file's path and naming the member and the bound.
"""

from __future__ import annotations

import dataclasses
import math
import os
import zipfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

__all__ = ["MAX_ITEMSIZE", "NpyHeader", "read_npy", "read_npz"]

#: the widest value a numeric array holds: complex128 (a string dtype wider than this is text, not numbers)
MAX_ITEMSIZE = 16
#: what reading a damaged file may raise (a truncated member, a bad CRC, a corrupt deflate stream)
_READ_ERRORS = (
    ValueError,
    OSError,
    EOFError,
    zipfile.BadZipFile,
    zlib.error,
    NotImplementedError,
    RuntimeError,
)  # RuntimeError: an encrypted member


@dataclasses.dataclass(frozen=True)
class NpyHeader:
    """What an ``.npy`` header declares, before any data is read."""

    shape: tuple[int, ...]
    dtype: np.dtype
    fortran_order: bool

    @property
    def size(self) -> int:
        """Declared element count (``math.prod``: exact, never overflows)."""
        return math.prod(self.shape)


#: an extra rule for one member: ``(name, header) -> reason to refuse`` or None
HeaderCheck = Callable[[str, NpyHeader], "str | None"]


def _read_header(fh) -> NpyHeader:
    version = np.lib.format.read_magic(fh)
    # version 3 only changed the header's text encoding (utf-8 for field names): the 2.0 reader parses it
    read = (
        np.lib.format.read_array_header_1_0
        if version == (1, 0)
        else np.lib.format.read_array_header_2_0
    )
    shape, fortran_order, dtype = read(fh)
    return NpyHeader(tuple(int(n) for n in shape), dtype, bool(fortran_order))


def _refusal(
    name: str, header: NpyHeader, max_elements: int, check: HeaderCheck | None
) -> str | None:
    """Why ``header`` may not be read (None: it may), from its declared dtype and shape only."""
    if header.dtype.hasobject:
        return f"'{name}' holds Python objects ({header.dtype}); only numeric arrays are read, never pickles"
    if header.dtype.itemsize > MAX_ITEMSIZE:
        return f"'{name}' holds {header.dtype} values of {header.dtype.itemsize} bytes each, expected numbers"
    if header.size > max_elements:
        return (
            f"'{name}' declares shape {header.shape} ({header.size} elements), more than the {max_elements} "
            "it may have"
        )
    return check(name, header) if check is not None else None


class _Refused(Exception):
    """A refusal on its way to the caller's error class (kept apart from numpy's own ValueErrors)."""


def _read_member(
    open_member: Callable, name: str, max_elements: int, check: HeaderCheck | None
) -> np.ndarray:
    """Header first, then (from the start again: ``read_array`` reads its own header) the data."""
    with open_member() as fh:
        header = _read_header(fh)
    reason = _refusal(name, header, max_elements, check)
    if reason is not None:
        raise _Refused(reason)
    with open_member() as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def read_npy(
    path: str | os.PathLike,
    max_elements: int,
    *,
    name: str | None = None,
    error: type[ValueError] = ValueError,
    check: HeaderCheck | None = None,
) -> np.ndarray:
    """The array in the ``.npy`` file ``path``, its header checked first (module docstring):
    at most ``max_elements`` elements, and ``check`` (if given) satisfied. ``name`` is what the
    messages call it (the file name by default). Raises ``error`` (``FileNotFoundError`` as is)."""
    path = Path(path)
    try:
        return _read_member(lambda: open(path, "rb"), name or path.name, max_elements, check)
    except _Refused as exc:
        raise error(f"{path}: {exc}") from None
    except FileNotFoundError:
        raise
    except _READ_ERRORS as exc:
        raise error(f"{path}: unreadable ({type(exc).__name__}: {str(exc)[:200]})") from None


def read_npz(
    path: str | os.PathLike,
    max_elements: Mapping[str, int],
    *,
    what: str = ".npz file",
    error: type[ValueError] = ValueError,
    check: HeaderCheck | None = None,
) -> dict[str, np.ndarray]:
    """The members of the ``.npz`` at ``path`` that ``max_elements`` names and the file has
    (``name -> array``; a named member the file lacks is absent), each checked from its header
    before it is read: at most ``max_elements[name]`` elements, and ``check`` (if given)
    satisfied. Other members are not opened. ``what`` names the file in the message for one
    that is not a readable zip (``"not a readable {what}"``). Raises ``error``
    (``FileNotFoundError`` as is)."""
    path = Path(path)
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise
    except _READ_ERRORS as exc:
        raise error(
            f"{path}: not a readable {what} ({type(exc).__name__}: {str(exc)[:200]})"
        ) from None
    arrays: dict[str, np.ndarray] = {}
    with zf:
        members = set(zf.namelist())
        for name, limit in max_elements.items():
            member = f"{name}.npy"
            if member not in members:
                if name in members:  # np.savez always adds .npy: this one was written as raw bytes
                    raise error(f"{path}: '{name}' is not a .npy array (a raw zip member)")
                continue
            try:
                arrays[name] = _read_member(
                    lambda member=member: zf.open(member), name, limit, check
                )
            except _Refused as exc:
                raise error(f"{path}: {exc}") from None
            except _READ_ERRORS as exc:
                raise error(
                    f"{path}: '{name}' is unreadable ({type(exc).__name__}: {str(exc)[:200]})"
                ) from None
    return arrays
