"""ALP / SLP prompts: templates, vectorised rendering, and the `prompts.parquet` build.

One row per prompt (docs/contracts.md): `key = <paradigm>/<kind>/<variant>/<token>`; columns
key, paradigm, kind, token, sample_token, city, split, variant, text, text_hash (sha256 hex of
the UTF-8 text), plus label (detection class / lane kind / 'ego'), template_version and
clip_tokens (CLIP BPE ids incl. start/end, exact).

- `alp/ego`  one per sample: the ego car, its box at the origin, its future trajectory.
- `alp/fg`   one per agents row with `in_range` and a detection `label`: label, position,
             l x w x h, heading, future trajectory (valid steps of the 6).
- `alp/lane` one per lanes row: its kind and where it runs (4 points of the polyline).
- `slp/ego`  one per sample: the high-level command, current speed, future trajectory.

Templates (TEMPLATE_VERSION 2; all geometry in the sample's ego frame, x forward, y left,
metres; numbers rounded half away from zero to 0.1 m and 1 degree)::

    a car at 12.3,-4.5 size 4.6x1.9x1.7 heading 12° moves 0.6,0.1 1.2,0.2 1.8,0.3 ...
    the ego car, 4.1x1.9x1.6 m at the origin, moves 2.1,0.0 4.3,0.1 ...
    a lane divider through 12.3,-4.5 5.0,-4.4 -2.0,-4.3 -10.0,-4.3
    the ego car will turn left, speed 5.2 m/s, moves 2.1,0.0 4.3,0.3 ...

Sizes are length x width x height in metres. A trajectory ("moves ...") lists the future positions at 0.5 s steps as offsets from the
agent's printed position (for the ego: from the origin): printed position + offset = the
rounded future position. Trailing invalid steps are left out, an invalid step before a valid
one is written `?`; no valid step gives "future unknown", all valid offsets 0.0,0.0 give
"static". A full-variant prompt must fit CLIP's context (TOKEN_BUDGET ids incl. start/end);
where the 6 steps do not fit, the trajectory is written at 1 s steps ("moves each 1 s ...",
steps 2, 4, 6) — rare, for fast agents far from the ego. The CLIP token count is computed
exactly by `estimate_clip_tokens` (checked against the real CLIP BPE in the tests).

Variants (the paper's prompt-field ablation) each drop one field group:

    group    alp/ego             alp/fg                          alp/lane      slp/ego
    label    "the ego car"       "a car"                         "a lane divider"  -
    bbox     size at the origin  position, l x w x h, heading    its points        -
    traj     future trajectory   future trajectory               -             speed + trajectory
    command  -                   -                               -             "will turn left"

A dropped label is replaced by a neutral subject ("an object", "a map element") so the text
stays a sentence. A kind without the dropped group is still emitted for that variant, with
text identical to `full` (so stage two can look up every variant for every kind).
Changing any template string must bump TEMPLATE_VERSION (the rebuild fingerprint).
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vlp.contracts import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M, PROMPT_KINDS, VARIANTS, gets_prompt, prompt_key
from vlp.errors import VLPError
from vlp.log import get_logger, progress as progress_bar

logger = get_logger(__name__)

TEMPLATE_VERSION = 2  # 2: compact foreground template (no commas, no unit on the size)
FORMAT_VERSION = 2  # prompts.parquet layout; bump with the columns (2: n_tokens -> clip_tokens)
DROPS = {"full": None, "no-label": "label", "no-bbox": "bbox", "no-traj": "traj", "no-command": "command"}
# field groups each prompt kind holds (a variant dropping any other group equals `full`)
GROUPS = {
    ("alp", "ego"): ("label", "bbox", "traj"),
    ("alp", "fg"): ("label", "bbox", "traj"),
    ("alp", "lane"): ("label", "bbox"),
    ("slp", "ego"): ("command", "traj"),
}
KINDS = PROMPT_KINDS  # build order: alp/ego, alp/fg, alp/lane, slp/ego (vlp/contracts.py)
assert tuple(GROUPS) == KINDS and tuple(DROPS) == VARIANTS  # one list each, in vlp/contracts.py

LABEL_PHRASES = {  # detection class -> noun phrase
    "barrier": "a barrier",
    "bicycle": "a bicycle",
    "bus": "a bus",
    "car": "a car",
    "construction_vehicle": "a construction vehicle",
    "motorcycle": "a motorcycle",
    "pedestrian": "a pedestrian",
    "traffic_cone": "a traffic cone",
    "trailer": "a trailer",
    "truck": "a truck",
}
LANE_PHRASES = {
    "lane_divider": "a lane divider",
    "road_divider": "a road divider",
    "ped_crossing": "a pedestrian crossing",
    "boundary": "a road boundary",
}
COMMAND_PHRASES = {"left": " will turn left", "right": " will turn right", "straight": " will go straight"}
NO_LABEL_AGENT = "an object"
NO_LABEL_LANE = "a map element"
EGO_LABEL = "the ego car"
SLP_SUBJECT = "the ego car"


@dataclass
class PromptConfig:
    variants: tuple = VARIANTS          # which variants to render (each listed once)
    split: str = "all"                  # split spec (data/splits.py): train, val, city:boston, a&b, all
    token_budget: int = 76              # max CLIP ids (incl. start/end) of a full-variant prompt; < 77
    lane_points: int = 4                # points written per map element (by arc length)
    ego_size: tuple = (EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M)  # ego box l, w, h in m (vlp/contracts.py)


def parse_variants(spec: str | list | tuple | None) -> tuple:
    """'full,no-traj' -> ('full', 'no-traj'). Unknown names are a VLPError."""
    if spec is None:
        return VARIANTS
    names = [v.strip() for v in (spec.split(",") if isinstance(spec, str) else spec) if v.strip()]
    if not names:
        raise VLPError(f"--variants {spec!r} names no variant; choose from {', '.join(VARIANTS)}")
    bad = [v for v in names if v not in DROPS]
    if bad:
        raise VLPError(f"unknown prompt variant {bad[0]!r}; variants: {', '.join(VARIANTS)}")
    return tuple(dict.fromkeys(names))


# ----------------------------------------------------------------------------- number formatting


def _tenths(v) -> np.ndarray:
    """Round to 0.1 half away from zero -> int64 tenths (NaN must be excluded by the caller)."""
    v = np.asarray(v, dtype=np.float64)
    return (np.sign(v) * np.floor(np.abs(v) * 10.0 + 0.5)).astype(np.int64)


def fmt_tenths(t: np.ndarray):
    """int64 tenths -> pyarrow strings '-12.3', '0.0' (never '-0.0')."""
    import pyarrow as pa
    import pyarrow.compute as pc

    t = np.asarray(t, dtype=np.int64)
    a = np.abs(t)
    sign = pc.if_else(pa.array(t < 0), "-", "")
    return pc.binary_join_element_wise(
        sign, pc.cast(pa.array(a // 10), pa.string()), ".", pc.cast(pa.array(a % 10), pa.string()), ""
    )


def fmt1(v) -> "pa.Array":
    """Floats -> strings rounded to 0.1 ('4.2', '-3.1')."""
    return fmt_tenths(_tenths(v))


def fmt_deg(yaw_rad) -> "pa.Array":
    """Heading in radians -> whole degrees in [-179, 180] as strings."""
    import pyarrow as pa
    import pyarrow.compute as pc

    d = np.degrees(np.asarray(yaw_rad, dtype=np.float64))
    d = (np.sign(d) * np.floor(np.abs(d) + 0.5)).astype(np.int64)
    d = (d + 179) % 360 - 179
    return pc.cast(pa.array(d), pa.string())


def _index_of(values, keys) -> np.ndarray:
    """Position of each string of `values` in `keys` (-1 when absent), with a Python dict.

    (Used instead of pc.is_in / pc.index_in, which crashed intermittently on large string
    arrays with pyarrow 26.0.1.)"""
    pos = {k: i for i, k in enumerate(keys.to_pylist() if hasattr(keys, "to_pylist") else keys)}
    vals = values.to_pylist() if hasattr(values, "to_pylist") else values
    return np.fromiter((pos.get(v, -1) for v in vals), dtype=np.int64, count=len(vals))


def _keep_rows(table, mask: np.ndarray):
    """Rows of `table` where `mask` is true, in order (by `take`: Table.filter crashed
    intermittently on the nested fixed-size-list columns with pyarrow 26.0.1)."""
    import pyarrow as pa

    return table.take(pa.array(np.flatnonzero(np.asarray(mask, dtype=bool)), pa.int64()))


def _join(*parts, sep=""):
    """Element-wise concatenation of string arrays / scalars (no nulls: an omitted part is '').

    (pyarrow's null_handling='skip' is avoided: it drops rows whose inputs are all null.)"""
    import pyarrow.compute as pc

    return pc.binary_join_element_wise(*parts, sep)


def _pair(xt: np.ndarray, yt: np.ndarray):
    """tenths -> 'x,y' strings."""
    return _join(fmt_tenths(xt), ",", fmt_tenths(yt))


# ----------------------------------------------------------------------------- column access


def _fixed(col, shape: tuple) -> np.ndarray:
    """A (nested) fixed_size_list column -> float64 array (N, *shape)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    n = len(arr)
    while pa.types.is_fixed_size_list(arr.type) or pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type):
        arr = pc.list_flatten(arr)
    out = arr.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape))
    if out.size != n * size:
        raise VLPError(f"column of type {col.type} holds {out.size} values for {n} rows, expected {size} each")
    return out.astype(np.float64 if out.dtype != bool else bool).reshape((n,) + shape)


def _str_col(table, name: str):
    import pyarrow as pa

    col = table.column(name)
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if pa.types.is_dictionary(col.type):
        col = col.dictionary_decode()
    return col.cast(pa.string())


def _require(table, name: str, columns: list[str]) -> None:
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise VLPError(f"table {name}: missing column(s) {', '.join(missing)} (rebuild it with `cli.py build-tables`)")


def _check_finite(table_name: str, tokens, field_name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.ndim > 1:  # (N, ...) -> (N,); also for N = 0 (a dataset without annotations)
        bad = bad.any(axis=tuple(range(1, bad.ndim)))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise VLPError(f"table {table_name}: {int(bad.sum())} row(s) with non-finite {field_name}, "
                       f"first token {tokens[i]}")


# ----------------------------------------------------------------------------- trajectories


def traj_phrase(off_x: np.ndarray, off_y: np.ndarray, mask: np.ndarray, steps=None, lead: str = ","):
    """Offsets in tenths (N, S) + validity (N, S) -> ', moves ...' / ', static' / ', future unknown'
    (`lead` before the phrase: ',' or '' for the compact foreground template).

    `steps` selects a subset of the S steps (e.g. (1, 3, 5) for 1 s steps)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if steps is not None:
        off_x, off_y, mask = off_x[:, steps], off_y[:, steps], mask[:, steps]
    n, s = mask.shape
    any_valid = mask.any(axis=1)
    # index of the last valid step (-1 when none); steps after it are left out
    last = np.where(any_valid, s - 1 - np.argmax(mask[:, ::-1], axis=1), -1)
    static = any_valid & ~(mask & ((off_x != 0) | (off_y != 0))).any(axis=1)
    pts = []
    for k in range(s):  # ' x,y' for a valid step, ' ?' for an invalid one before the last valid, else ''
        p = _join(_const(" ", n), _pair(off_x[:, k], off_y[:, k]), sep="")
        p = pc.if_else(pa.array(mask[:, k]), p, " ?")
        pts.append(pc.if_else(pa.array(k <= last), p, ""))
    head = f"{lead} moves each 1 s" if steps is not None else f"{lead} moves"
    out = _join(_const(head, n), *pts, sep="")
    out = pc.if_else(pa.array(static), f"{lead} static", out)
    return pc.if_else(pa.array(any_valid), out, f"{lead} future unknown")


# ----------------------------------------------------------------------------- CLIP token count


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


# ----------------------------------------------------------------------------- per-kind pieces


@dataclass
class Pieces:
    """Text pieces of one prompt kind, composed in `order`: [(group or None, piece, dropped)]
    where `dropped` replaces the piece in the variant that drops its group (None: removed)."""

    paradigm: str
    kind: str
    token: object  # pa string array
    sample_token: object
    label: object  # pa string array (class / lane kind / 'ego')
    order: list
    extra: dict = field(default_factory=dict)
    _ntok: dict = field(default_factory=dict)

    def _parts(self, variant: str) -> list:
        drop = DROPS[variant]
        return [dropped if g is not None and g == drop else piece for g, piece, dropped in self.order]

    def text(self, variant: str):
        return _join(*[p for p in self._parts(variant) if p is not None], sep="")

    def n_tokens(self, variant: str) -> np.ndarray:
        """CLIP ids incl. start/end of the variant's texts: the sum of its pieces' counts."""
        total = np.full(len(self.token), 2, dtype=np.int64)
        for p in self._parts(variant):
            if p is not None:
                if id(p) not in self._ntok:
                    self._ntok[id(p)] = (p, content_tokens(p))  # keep p alive so its id stays unique
                total += self._ntok[id(p)][1]
        return total


def _fit_traj(pieces: Pieces, group_index: int, slow_phrase_fn, budget: int):
    """Rewrite the trajectory piece at 1 s steps where the full text is over budget."""
    import pyarrow as pa
    import pyarrow.compute as pc

    n_tok = pieces.n_tokens("full")
    over = n_tok > budget
    if over.any():
        g, piece, dropped = pieces.order[group_index]
        idx = np.flatnonzero(over)
        coarse = slow_phrase_fn(idx)
        # scatter by `take` over [piece, coarse] (pc.replace_with_mask gave misplaced rows on
        # large string arrays in pyarrow 26)
        pick = np.arange(len(piece), dtype=np.int64)
        pick[idx] = len(piece) + np.arange(len(idx), dtype=np.int64)
        both = pa.concat_arrays([piece.cast(pa.string()), coarse.cast(pa.string())])
        pieces.order[group_index] = (g, both.take(pa.array(pick)), dropped)
        n_tok = pieces.n_tokens("full")
    pieces.extra["coarse"] = int(over.sum())
    pieces.extra["over_budget"] = int((n_tok > budget).sum())


def _const(s: str, n: int):
    import pyarrow as pa

    return pa.array([s], pa.string()).take(np.zeros(n, dtype=np.int64))


def ego_pieces(samples, cfg: PromptConfig) -> tuple[Pieces, Pieces]:
    """ALP ego and SLP ego pieces from the samples table."""
    import pyarrow as pa

    _require(samples, "samples", ["sample_token", "ego_fut_traj", "ego_fut_mask", "command", "ego_status"])
    tok = _str_col(samples, "sample_token")
    n = len(tok)
    fut = _fixed(samples.column("ego_fut_traj"), (6, 2))
    mask = _fixed(samples.column("ego_fut_mask"), (6,)).astype(bool)
    status = _fixed(samples.column("ego_status"), (6,))
    toks = tok.to_pylist() if n else []
    _check_finite("samples", toks, "ego_fut_traj", np.where(mask[..., None], fut, 0.0))
    _check_finite("samples", toks, "ego_status[5] (speed)", status[:, 5])
    ft = _tenths(np.where(mask[..., None], fut, 0.0))
    fx, fy = ft[..., 0], ft[..., 1]
    traj = traj_phrase(fx, fy, mask)
    l, w, h = cfg.ego_size
    size = _join(fmt1([l] * n), "x", fmt1([w] * n), "x", fmt1([h] * n), " m at the origin", sep="")
    bbox = _join(_const(",", n), _const(" ", n), size, sep="")
    alp = Pieces("alp", "ego", tok, tok, _const("ego", n), [
        ("label", _const(EGO_LABEL, n), _const(NO_LABEL_AGENT, n)),
        ("bbox", bbox, None),
        ("traj", traj, None),
    ])
    _fit_traj(alp, 2, lambda idx: traj_phrase(fx[idx], fy[idx], mask[idx], steps=[1, 3, 5]), cfg.token_budget)

    cmd = _str_col(samples, "command").to_pylist()
    bad = [i for i, c in enumerate(cmd) if c not in COMMAND_PHRASES]
    if bad:
        raise VLPError(f"table samples: command {cmd[bad[0]]!r} of sample {toks[bad[0]]} is not one of "
                       f"{', '.join(COMMAND_PHRASES)}")
    command = pa.array([COMMAND_PHRASES[c] for c in cmd], pa.string()) if n else pa.array([], pa.string())
    speed = _join(_const(", speed ", n), fmt1(status[:, 5]), _const(" m/s", n), sep="")

    def slp_traj(idx=None, steps=None):
        if idx is None:
            return _join(speed, traj_phrase(fx, fy, mask, steps=steps), sep="")
        return _join(speed.take(pa.array(idx)), traj_phrase(fx[idx], fy[idx], mask[idx], steps=steps), sep="")

    slp = Pieces("slp", "ego", tok, tok, _const("ego", n), [
        (None, _const(SLP_SUBJECT, n), None),
        ("command", command, None),
        ("traj", slp_traj(), None),
    ])
    _fit_traj(slp, 2, lambda idx: slp_traj(idx, steps=[1, 3, 5]), cfg.token_budget)
    return alp, slp


def fg_pieces(agents, cfg: PromptConfig) -> Pieces:
    """ALP foreground pieces for agents rows with in_range and a label (caller filters)."""
    import pyarrow as pa

    _require(agents, "agents", ["token", "sample_token", "label", "x", "y", "l", "w", "h", "yaw",
                                "fut_traj", "fut_mask"])
    tok = _str_col(agents, "token")
    n = len(tok)
    toks = tok.to_pylist() if n else []
    cols = {c: agents.column(c).to_numpy().astype(np.float64) for c in ("x", "y", "l", "w", "h", "yaw")}
    for c, v in cols.items():
        _check_finite("agents", toks, c, v)
    fut = _fixed(agents.column("fut_traj"), (6, 2))
    mask = _fixed(agents.column("fut_mask"), (6,)).astype(bool)
    _check_finite("agents", toks, "fut_traj", np.where(mask[..., None], fut, 0.0))
    labels = _str_col(agents, "label")
    lab = labels.to_pylist()
    bad = [i for i, v in enumerate(lab) if v not in LABEL_PHRASES]
    if bad:
        raise VLPError(f"table agents: label {lab[bad[0]]!r} of annotation {toks[bad[0]]} is not a detection "
                       f"class ({', '.join(LABEL_PHRASES)})")
    import pyarrow.compute as pc

    keys = pa.array(list(LABEL_PHRASES), pa.string())
    phrases = pa.array(list(LABEL_PHRASES.values()), pa.string())
    label_piece = phrases.take(pa.array(_index_of(lab, keys)))
    xt, yt = _tenths(cols["x"]), _tenths(cols["y"])
    # compact (no commas): 3 CLIP tokens fewer, so more trajectories fit at 0.5 s steps
    bbox = _join(_const(" at ", n), _pair(xt, yt), _const(" size ", n), fmt1(cols["l"]), _const("x", n),
                 fmt1(cols["w"]), _const("x", n), fmt1(cols["h"]), _const(" heading ", n),
                 fmt_deg(cols["yaw"]), _const("°", n), sep="")
    ft = _tenths(np.where(mask[..., None], fut, 0.0))
    ox = np.where(mask, ft[..., 0] - xt[:, None], 0)
    oy = np.where(mask, ft[..., 1] - yt[:, None], 0)
    p = Pieces("alp", "fg", tok, _str_col(agents, "sample_token"), labels, [
        ("label", label_piece, _const(NO_LABEL_AGENT, n)),
        ("bbox", bbox, None),
        ("traj", traj_phrase(ox, oy, mask, lead=""), None),
    ])
    _fit_traj(p, 2, lambda idx: traj_phrase(ox[idx], oy[idx], mask[idx], steps=[1, 3, 5], lead=""),
              cfg.token_budget)
    return p


def lane_points(points_col, kinds: list, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """list<FLOAT[2]> polylines -> (N, n_points) x and y tenths sampled by arc length.

    Open polylines: fractions 0, 1/(k-1), ..., 1 (both ends). Closed outlines (ped crossings):
    fractions 0, 1/k, ..., (k-1)/k around the outline."""
    import pyarrow as pa
    import pyarrow.compute as pc

    arr = points_col.combine_chunks() if isinstance(points_col, pa.ChunkedArray) else points_col
    n = len(arr)
    lens = pc.list_value_length(arr).fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
    flat = pc.list_flatten(arr)
    xy = _fixed(flat, (2,)) if len(flat) else np.zeros((0, 2))
    starts = np.concatenate([[0], np.cumsum(lens)])[:-1]
    seg = np.zeros(len(xy))
    if len(xy) > 1:
        seg[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    seg[starts[lens > 0]] = 0.0  # no segment across polylines
    cum = np.cumsum(seg)  # global, non-decreasing
    base = cum[np.minimum(starts, max(len(cum) - 1, 0))] if len(cum) else np.zeros(n)
    total = np.where(lens > 0, cum[np.minimum(starts + lens - 1, max(len(cum) - 1, 0))] - base, 0) if len(cum) else np.zeros(n)
    closed = np.array([k == "ped_crossing" for k in kinds], dtype=bool)
    k = np.arange(n_points, dtype=np.float64)
    frac = np.where(closed[:, None], k / n_points, k / max(n_points - 1, 1))  # (N, P)
    target = base[:, None] + frac * total[:, None]
    # first vertex with cum >= target inside each polyline, then interpolate from its predecessor
    j = np.searchsorted(cum, target, side="left")
    lo, hi = starts[:, None], (starts + lens - 1)[:, None]
    j = np.clip(j, lo, hi)
    i = np.maximum(j - 1, lo)
    span = cum[j] - cum[i]
    t = np.where(span > 0, (target - cum[i]) / np.where(span > 0, span, 1.0), 0.0)
    pts = xy[i] + t[..., None] * (xy[j] - xy[i])  # (N, P, 2)
    return _tenths(pts[..., 0]), _tenths(pts[..., 1])


def lane_pieces(lanes, cfg: PromptConfig) -> Pieces:
    import pyarrow as pa
    import pyarrow.compute as pc

    _require(lanes, "lanes", ["token", "sample_token", "kind", "points"])
    tok = _str_col(lanes, "token")
    n = len(tok)
    toks = tok.to_pylist() if n else []
    kinds = _str_col(lanes, "kind")
    kl = kinds.to_pylist()
    bad = [i for i, v in enumerate(kl) if v not in LANE_PHRASES]
    if bad:
        raise VLPError(f"table lanes: kind {kl[bad[0]]!r} of {toks[bad[0]]} is not one of {', '.join(LANE_PHRASES)}")
    lens = pc.list_value_length(lanes.column("points")).fill_null(0).to_numpy(zero_copy_only=False)
    if n and (lens == 0).any():
        raise VLPError(f"table lanes: {int((lens == 0).sum())} element(s) without points, "
                       f"first {toks[int(np.flatnonzero(lens == 0)[0])]}")
    xt, yt = lane_points(lanes.column("points"), kl, cfg.lane_points)
    if n and not np.isfinite(xt.astype(float)).all():
        raise VLPError("table lanes: non-finite points")
    pts = []
    for k in range(cfg.lane_points):  # ' x,y' per point; a repeated point (short element) is written once
        p = _join(_const(" ", n), _pair(xt[:, k], yt[:, k]), sep="")
        if k > 0:
            same = (xt[:, k] == xt[:, k - 1]) & (yt[:, k] == yt[:, k - 1])
            p = pc.if_else(pa.array(same), "", p)
        pts.append(p)
    keys = pa.array(list(LANE_PHRASES), pa.string())
    phrases = pa.array(list(LANE_PHRASES.values()), pa.string())
    label_piece = phrases.take(pa.array(_index_of(kl, keys)))
    where = _join(_const(" through", n), *pts, sep="")
    return Pieces("alp", "lane", tok, _str_col(lanes, "sample_token"), kinds, [
        ("label", label_piece, _const(NO_LABEL_LANE, n)),
        ("bbox", where, None),
    ])


# ----------------------------------------------------------------------------- hashing, table


_HASH_CON = None


def text_hashes(texts, with_distinct: bool = False):
    """sha256 hex of the UTF-8 text of each string (DuckDB's sha256: C++, all cores; the tests
    check it against hashlib). With `with_distinct`: (hashes, number of distinct hashes)."""
    import duckdb
    import pyarrow as pa

    global _HASH_CON
    if _HASH_CON is None:
        _HASH_CON = duckdb.connect(":memory:")
        _HASH_CON.execute("SET preserve_insertion_order = true")
    arr = texts.combine_chunks() if isinstance(texts, pa.ChunkedArray) else texts
    _HASH_CON.register("vlp_texts", pa.table({"text": arr}))
    try:
        out = _HASH_CON.sql("SELECT sha256(text) AS h FROM vlp_texts").to_arrow_table().column("h")
    finally:
        _HASH_CON.unregister("vlp_texts")
    out = out.combine_chunks().cast(pa.string())
    if len(out) != len(arr):
        raise VLPError(f"text_hashes: got {len(out)} hashes for {len(arr)} texts")
    if not with_distinct:
        return out
    _HASH_CON.register("vlp_hashes", pa.table({"h": out}))
    try:
        n = _HASH_CON.execute("SELECT count(DISTINCT h) FROM vlp_hashes").fetchall()[0][0]
    finally:
        _HASH_CON.unregister("vlp_hashes")
    return out, int(n)


PROMPT_COLUMNS = ("key", "paradigm", "kind", "token", "sample_token", "city", "split", "variant",
                  "text", "text_hash", "label", "template_version", "clip_tokens")


def prompt_schema():
    import pyarrow as pa

    s = pa.string()
    return pa.schema([("key", s), ("paradigm", s), ("kind", s), ("token", s), ("sample_token", s),
                      ("city", s), ("split", s), ("variant", s), ("text", s), ("text_hash", s),
                      ("label", s), ("template_version", pa.int32()), ("clip_tokens", pa.int32())])


def pieces_tables(p: Pieces, variants: tuple, city, split):
    """Yield (variant, pa.Table) for one kind: one table per variant."""
    import pyarrow as pa

    n = len(p.token)
    groups = GROUPS[(p.paradigm, p.kind)]
    full_text = full_hash = None
    for v in variants:
        same_as_full = DROPS[v] not in groups
        if same_as_full and full_text is not None:
            text, (hashes, distinct) = full_text, full_hash
        else:
            text = p.text(v)
            hashes, distinct = text_hashes(text, with_distinct=True)
            if v == "full" or same_as_full:
                full_text, full_hash = text, (hashes, distinct)
        p.extra[f"distinct/{v}"] = distinct
        n_tok = p.n_tokens(v)
        key = _join(_const(prompt_key(p.paradigm, p.kind, v, ""), n), p.token, sep="")  # + token
        yield v, pa.table({
            "key": key, "paradigm": _const(p.paradigm, n), "kind": _const(p.kind, n), "token": p.token,
            "sample_token": p.sample_token, "city": city, "split": split, "variant": _const(v, n),
            "text": text, "text_hash": hashes, "label": p.label,
            "template_version": pa.array(np.full(n, TEMPLATE_VERSION, dtype=np.int32)),
            "clip_tokens": pa.array(n_tok.astype(np.int32)),
        }, schema=prompt_schema())


def _lookup(sample_tokens, samples_tok, values):
    """values[index of sample token] for each sample token (all present: caller filtered)."""
    import pyarrow as pa

    idx = _index_of(sample_tokens, samples_tok)
    if (idx < 0).any():
        raise VLPError(f"sample token {sample_tokens[int(np.flatnonzero(idx < 0)[0])]} not in table samples")
    return values.take(pa.array(idx))


def select_rows(samples, agents, lanes, split: str):
    """Filter to the split; agents to those that get prompts (`vlp.contracts.gets_prompt`: in_range
    and labelled). -> (samples, agents, lanes, scenes)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from data.splits import resolve_split

    _require(samples, "samples", ["sample_token", "scene_name", "city", "split"])
    _require(agents, "agents", ["sample_token", "label", "in_range"])
    _require(lanes, "lanes", ["sample_token"])
    scenes = resolve_split(split, samples)
    keep = _index_of(_str_col(samples, "scene_name"), sorted(scenes)) >= 0
    samples = _keep_rows(samples, keep)
    stok = _str_col(samples, "sample_token")
    in_range = agents.column("in_range").to_numpy(zero_copy_only=False)
    a_keep = (_index_of(_str_col(agents, "sample_token"), stok) >= 0) & \
        gets_prompt(np.asarray(_str_col(agents, "label").to_pylist(), dtype=object), in_range)
    agents = _keep_rows(agents, a_keep)
    lanes = _keep_rows(lanes, _index_of(_str_col(lanes, "sample_token"), stok) >= 0)
    return samples, agents, lanes, scenes


def render_prompts(samples, agents, lanes, cfg: PromptConfig | None = None, progress: bool = False):
    """Yield (paradigm, kind, variant, pa.Table, Pieces) for every kind and variant (no I/O).

    `samples`, `agents`, `lanes` are pyarrow tables with the columns of docs/contracts.md,
    already filtered to the wanted split (see `select_rows`)."""
    cfg = cfg or PromptConfig()
    variants = parse_variants(cfg.variants)
    stok = _str_col(samples, "sample_token")
    city = _str_col(samples, "city")
    split = _str_col(samples, "split")
    alp_ego, slp_ego = ego_pieces(samples, cfg)
    fg = fg_pieces(agents, cfg)
    fg_city, fg_split = _lookup(fg.sample_token, stok, city), _lookup(fg.sample_token, stok, split)
    lane = lane_pieces(lanes, cfg)
    ln_city, ln_split = _lookup(lane.sample_token, stok, city), _lookup(lane.sample_token, stok, split)
    for p, c, s in ((alp_ego, city, split), (fg, fg_city, fg_split), (lane, ln_city, ln_split),
                    (slp_ego, city, split)):
        for v, t in pieces_tables(p, variants, c, s):
            yield p.paradigm, p.kind, v, t, p


# ----------------------------------------------------------------------------- build


def _tables_fingerprint_input(tables_dir: Path) -> str:
    m = tables_dir / "manifest.json"
    if not m.is_file():
        raise VLPError(f"{m} not found: the derived tables are missing (run `cli.py build-tables` first)")
    from data.io import sha256_file

    return sha256_file(m)


def prompts_fingerprint(work: Path, cfg: PromptConfig) -> dict:
    """The explicit inputs of a build (stored in WORK/prompts/manifest.json)."""
    return {
        "format": FORMAT_VERSION,
        "template_version": TEMPLATE_VERSION,
        "tables_manifest_sha256": _tables_fingerprint_input(Path(work) / "tables"),
        "variants": list(parse_variants(cfg.variants)),
        "split": cfg.split,
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()
                   if k not in ("variants", "split")},
    }


def prompts_up_to_date(work: Path, cfg: PromptConfig) -> dict | None:
    """The stored manifest when prompts.parquet matches the inputs, else None."""
    from data.io import fingerprint
    from vlp.manifest import read_manifest

    out = Path(work) / "prompts"
    mpath, ppath = out / "manifest.json", out / "prompts.parquet"
    if not (mpath.is_file() and ppath.is_file()):
        return None
    try:
        man = read_manifest(mpath, "prompts", FORMAT_VERSION, "rebuilt")
    except VLPError:  # damaged, foreign or an older format: rebuilt
        return None
    if man.get("fingerprint") != fingerprint(prompts_fingerprint(work, cfg)):
        return None
    if man.get("bytes") != ppath.stat().st_size:
        return None
    return man


def format_stats(stats: list[dict]) -> str:
    """Aligned summary table: rows, distinct share, token max / p99 per kind and variant."""
    head = ("kind", "variant", "rows", "distinct", "share", "tok max", "tok p99", "1s-steps", "over")
    rows = [(d["kind"], d["variant"], f"{d['rows']:,}", f"{d['distinct']:,}",
             f"{d['distinct'] / d['rows']:.3f}" if d["rows"] else "-", str(d["max_tokens"]),
             str(d["p99_tokens"]), f"{d['coarse']:,}", f"{d['over_budget']:,}") for d in stats]
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([line(head), line(tuple("-" * w for w in widths))] + [line(r) for r in rows])


def write_prompts(path: Path, samples, agents, lanes, cfg: PromptConfig, progress: bool = False) -> list[dict]:
    """Render and write prompts.parquet atomically; -> per kind/variant stats."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
    from data.io import atomic_path

    variants = parse_variants(cfg.variants)
    stats = []
    bar = progress_bar(total=len(KINDS) * len(variants), desc="prompts", unit="part", disable=not progress)
    # Rendering (Python + Arrow kernels) overlaps with Parquet encoding, which releases the GIL:
    # a writer thread takes finished parts from a small queue.
    import queue
    import threading

    parts: queue.Queue = queue.Queue(maxsize=2)
    errors: list = []
    low_card = ["paradigm", "kind", "city", "split", "variant", "label", "template_version", "clip_tokens",
                "sample_token"]
    with atomic_path(path) as tmp:
        with pq.ParquetWriter(tmp, prompt_schema(), compression="zstd", use_dictionary=low_card) as w:

            def writer():
                while (t := parts.get()) is not None:
                    if not errors:
                        try:
                            w.write_table(t, row_group_size=1 << 20)
                        except BaseException as e:  # re-raised in the main thread
                            errors.append(e)

            th = threading.Thread(target=writer, name="prompts-writer", daemon=True)
            th.start()
            try:
                for paradigm, kind, v, t, p in render_prompts(samples, agents, lanes, cfg):
                    if errors:
                        break
                    parts.put(t)
                    n_tok = t.column("clip_tokens").to_numpy()
                    stats.append({
                        "kind": f"{paradigm}/{kind}", "variant": v, "rows": t.num_rows,
                        "distinct": p.extra[f"distinct/{v}"],
                        "max_tokens": int(n_tok.max()) if len(n_tok) else 0,
                        "p99_tokens": int(np.percentile(n_tok, 99, method="higher")) if len(n_tok) else 0,
                        "coarse": p.extra.get("coarse", 0), "over_budget": int((n_tok > cfg.token_budget).sum()),
                    })
                    bar.update(1)
            finally:
                parts.put(None)
                th.join()
            if errors:
                raise errors[0]
    bar.close()
    return stats


def build_prompts(work, cfg: PromptConfig | None = None, dataroot=None, version=None, progress: bool = True,
                  log=None, tables_cfg=None) -> dict:
    """Build WORK/prompts/prompts.parquet (+ manifest.json, written last). A rerun with unchanged
    inputs (tables manifest, template version, variants, split, config) is a no-op.

    `log` (default: this module's logger at INFO) gets the summary lines; `tables_cfg` (a
    `data.tables.TablesConfig`, e.g. a wider range) is used when the tables are (re)built from
    `dataroot`. -> the manifest dict, with "noop": True when nothing was rebuilt."""
    from data.io import fingerprint, sha256_file
    from vlp.manifest import write_manifest

    log = log or logger.info

    from dataclasses import replace

    cfg = cfg or PromptConfig()
    cfg = replace(cfg, variants=parse_variants(cfg.variants))
    work = Path(work)
    t0 = time.perf_counter()
    if dataroot is not None:
        from data.tables import ensure_tables

        ensure_tables(dataroot, version, work, progress=progress, cfg=tables_cfg)
    elif not (work / "tables" / "manifest.json").is_file():
        raise VLPError(f"{work / 'tables'}: no derived tables; pass --dataroot/--version "
                       "(or run `cli.py build-tables` first)")
    man = prompts_up_to_date(work, cfg)
    if man is not None:
        log(f"prompts up to date: {work / 'prompts' / 'prompts.parquet'} ({man['rows']:,} rows, "
            f"fingerprint {man['fingerprint'][:12]}); nothing to do")
        return dict(man, noop=True)
    from data.tables import load_table

    inputs = prompts_fingerprint(work, cfg)
    samples = load_table(work, "samples")
    agents = load_table(work, "agents", columns=["token", "sample_token", "label", "x", "y", "l", "w", "h", "yaw",
                                                 "fut_traj", "fut_mask", "in_range"])
    lanes = load_table(work, "lanes", columns=["token", "sample_token", "kind", "points"])
    samples, agents, lanes, scenes = select_rows(samples, agents, lanes, cfg.split)
    out = work / "prompts" / "prompts.parquet"
    stats = write_prompts(out, samples, agents, lanes, cfg, progress=progress)
    man = {
        "format": FORMAT_VERSION, "template_version": TEMPLATE_VERSION,
        "fingerprint": fingerprint(inputs), "inputs": inputs,
        "rows": int(sum(d["rows"] for d in stats)), "bytes": out.stat().st_size,
        "sha256": sha256_file(out), "scenes": len(scenes), "samples": samples.num_rows, "stats": stats,
    }
    man = write_manifest(work / "prompts" / "manifest.json", man, "prompts")
    log(f"wrote {out} ({man['rows']:,} rows, {len(scenes)} scenes, {samples.num_rows:,} samples) "
        f"in {time.perf_counter() - t0:.1f} s")
    log(format_stats(stats))
    return dict(man, noop=False)
