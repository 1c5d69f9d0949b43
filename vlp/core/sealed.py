"""Checkpoints that carry their own sha256: `torch.save` bytes, sealed in the zip comment.

A `torch.save` file is a zip archive; its end-of-central-directory record may hold a comment,
which `torch.load` (and any zip reader) ignores. `seal(data)` puts `vlp-sha256:<hex>` there,
the sha256 of every byte before the comment's length field, so a sealed file is still a plain
`torch.load`-able checkpoint, and `unseal(path)` finds any flipped, missing or appended byte
before a single tensor is unpickled.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

from vlp.core.errors import VLPError

_EOCD = b"PK\x05\x06"  # zip end-of-central-directory signature; the record is 22 bytes + comment
_TAG = b"vlp-sha256:"
_SEALED_TAIL = 2 + len(_TAG) + 64  # comment length field + comment


def seal(data: bytes) -> bytes:
    """`torch.save` bytes (no zip comment yet) -> the same archive with the sha256 comment."""
    if len(data) < 22 or data[-22:-18] != _EOCD or data[-2:] != b"\x00\x00":
        raise ValueError("not a torch.save zip archive without a comment")
    body = data[:-2]
    comment = _TAG + hashlib.sha256(body).hexdigest().encode()
    return body + len(comment).to_bytes(2, "little") + comment


def unseal(path: Path, repair: str) -> bytes:
    """The bytes of the sealed file `path`, checked; `VLPError` naming the file and `repair` otherwise."""
    path = Path(path)
    data = path.read_bytes()
    tail = data[-_SEALED_TAIL:]
    if len(data) < 22 + _SEALED_TAIL or tail[:2] != (len(_TAG) + 64).to_bytes(2, "little") \
            or tail[2:2 + len(_TAG)] != _TAG:
        raise VLPError(f"{path}: no checksum (truncated, damaged at its end, or written before checkpoints carried "
                       f"one); {repair}")
    if hashlib.sha256(data[:-_SEALED_TAIL]).hexdigest().encode() != tail[2 + len(_TAG):]:
        raise VLPError(f"{path}: sha256 does not match the checksum it carries (corrupt checkpoint); {repair}")
    return data
