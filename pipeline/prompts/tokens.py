"""The exact CLIP BPE id count of prompts written by these templates, without a tokenizer."""
from __future__ import annotations

import numpy as np


_LUT = None


def _byte_classes() -> np.ndarray:
    """byte -> class: 0 space/ignored, 1 letter, 2 digit, 3 punctuation, 4 single-token char."""
    global _LUT
    if _LUT is None:
        lut = np.full(256, 3, dtype=np.int8)
        lut[[9, 10, 11, 12, 13, 32]] = 0
        lut[ord("a") : ord("z") + 1] = 1
        lut[ord("A") : ord("Z") + 1] = 1
        lut[ord("0") : ord("9") + 1] = 2
        lut[0xC2] = 4  # '°' = C2 B0: one token
        lut[0xB0] = 0
        _LUT = lut
    return _LUT


def content_tokens(texts) -> np.ndarray:
    """CLIP BPE ids of each text, without start/end (see `estimate_clip_tokens`)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = texts.combine_chunks() if isinstance(texts, pa.ChunkedArray) else texts
    if not pa.types.is_large_string(arr.type):
        arr = arr.cast(pa.large_string())
    n = len(arr)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    offsets = np.frombuffer(arr.buffers()[1], dtype=np.int64)[arr.offset : arr.offset + n + 1]
    data = np.frombuffer(arr.buffers()[2], dtype=np.uint8)[offsets[0] : offsets[-1]] if arr.buffers()[2] else \
        np.zeros(0, dtype=np.uint8)
    offsets = offsets - offsets[0]
    cls = _byte_classes()[data]
    # a token per digit and per '°'; a letter or punctuation run starts a token where the class changes
    new = np.empty(len(cls), dtype=bool)
    if len(cls):
        new[0] = True
        np.not_equal(cls[1:], cls[:-1], out=new[1:])
        new[offsets[:-1][np.diff(offsets) > 0]] = True  # each text starts a new run
    tok = (cls == 2) | (cls == 4) | (new & ((cls == 1) | (cls == 3)))
    lens = np.diff(offsets)
    counts = np.zeros(n, dtype=np.int64)
    nonempty = lens > 0
    if nonempty.any():  # reduceat over each text's bytes (uint8 view, int32 sums: the fast path)
        counts[nonempty] = np.add.reduceat(tok.view(np.uint8), offsets[:-1][nonempty], dtype=np.int32)
    if pc.any(pc.match_substring(arr, "divider")).as_py():
        counts += pc.count_substring(arr, "divider").to_numpy(zero_copy_only=False).astype(np.int64)
    return counts


def estimate_clip_tokens(texts) -> np.ndarray:
    """Exact CLIP BPE id count (incl. start/end) of prompts written by these templates.

    CLIP pre-tokenises into letter runs, single digits and punctuation runs; every template
    word is one BPE token except 'divider' (2), and '°' is one token that does not merge with
    following punctuation. Counted with numpy over the Arrow string buffer (no Python loop);
    the tests check it against the real CLIP tokenizer. Additive over the pieces of a prompt
    (every piece boundary is a class change), so pieces are counted once per kind.
    """
    return content_tokens(texts) + 2
