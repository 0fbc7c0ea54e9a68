"""The one GLB reader (diffhead_formats/glb.py): a whole file's JSON document, and a refusal
naming the file for anything else."""

import json
import struct

import pytest

from diffhead_formats.glb import GlbError, read_glb_json


def _glb(document, binary=b"", version=2, cut=0, kind=0x4E4F534A) -> bytes:
    text = json.dumps(document).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), kind) + text
    if binary:
        body += struct.pack("<II", len(binary), 0x004E4942) + binary
    data = b"glTF" + struct.pack("<II", version, 12 + len(body)) + body
    return data[: len(data) - cut]


def test_a_whole_glb_gives_its_json(tmp_path):
    path = tmp_path / "a.glb"
    path.write_bytes(_glb({"asset": {"version": "2.0"}}, binary=b"\x01\x02\x03\x04"))
    assert read_glb_json(path) == {"asset": {"version": "2.0"}}
    path.write_bytes(_glb({"asset": {"version": "2.0"}}))
    assert read_glb_json(path) == {"asset": {"version": "2.0"}}


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "not a GLB"),
        (b"PK\x03\x04" + b"\0" * 40, "not a GLB"),
        (_glb({"a": 1}, cut=4), "the header says"),
        (_glb({"a": 1}, version=1), "version 1"),
        (_glb({"a": 1}, kind=0x004E4942), "not a whole JSON chunk"),
        (_glb([1, 2]), "not an object"),
    ],
)
def test_anything_else_is_refused_naming_the_file(tmp_path, data, message):
    path = tmp_path / "bad.glb"
    path.write_bytes(data)
    with pytest.raises(GlbError, match=f"shown.glb: .*{message}"):
        read_glb_json(path, shown="shown.glb")


def test_a_json_chunk_over_the_limit_is_not_read(tmp_path):
    path = tmp_path / "big.glb"
    path.write_bytes(_glb({"pad": "x" * 1000}))
    with pytest.raises(GlbError, match="more than 100"):
        read_glb_json(path, limit=100)
    broken = _glb({"a": 1}).replace(b'{"a": 1}', b'{"a": !}')
    path.write_bytes(broken)
    with pytest.raises(GlbError, match="does not parse"):
        read_glb_json(path)
