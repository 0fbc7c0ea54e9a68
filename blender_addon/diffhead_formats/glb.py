"""Reading a GLB's document (glTF 2.0's binary container: its header and JSON chunk), with the
standard library only. One reader for the exporter's checks (``file_checks``) and the viewer's
reuse of an exported GLB (``optimizer/view/server.py``)."""

from __future__ import annotations

import json
import os
import struct

__all__ = ["GlbError", "read_glb_json"]

_MAGIC, _JSON = b"glTF", 0x4E4F534A


class GlbError(ValueError):
    """A file that is not a whole GLB, with the reason and the file's name."""


def _json_length(head: bytes, size: int, where: str) -> int:
    """The JSON chunk's length, once the 20-byte ``head`` is a GLB's and its length ``size``."""
    if len(head) < 20 or head[:4] != _MAGIC:
        raise GlbError(f"{where}: not a GLB (no glTF header)")
    version, length, json_length, kind = struct.unpack_from("<IIII", head, 4)
    if version != 2:
        raise GlbError(f"{where}: glTF container version {version}, not 2")
    if length != size:
        raise GlbError(
            f"{where}: the header says {length:,} bytes, the file has {size:,} (a short write?)"
        )
    if kind != _JSON or 20 + json_length > size:
        raise GlbError(f"{where}: its first chunk is not a whole JSON chunk")
    return json_length


def _document(text: bytes, where: str) -> dict:
    try:
        document = json.loads(text)
    except ValueError as exc:
        raise GlbError(f"{where}: the glTF JSON does not parse ({exc})") from None
    if not isinstance(document, dict):
        raise GlbError(f"{where}: the glTF JSON is a {type(document).__name__}, not an object")
    return document


def read_glb_json(
    path: str | os.PathLike, shown: str | os.PathLike | None = None, limit: int | None = None
) -> dict:
    """The JSON document of the GLB at ``path``, reading only its header and JSON chunk (at most
    ``limit`` bytes of JSON); :class:`GlbError` naming ``shown`` (or ``path``) otherwise."""
    where = str(shown or path)
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        json_length = _json_length(fh.read(20), size, where)
        if limit is not None and json_length > limit:
            raise GlbError(f"{where}: a JSON chunk of {json_length:,} bytes, more than {limit:,}")
        return _document(fh.read(json_length), where)
