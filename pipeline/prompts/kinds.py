"""The pieces of each prompt kind: ALP ego + SLP ego (samples), ALP foreground (agents), ALP lane
(lanes); a trajectory that does not fit the token budget is rewritten at 1 s steps."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vlp.core.errors import VLPError
from pipeline.prompts.config import PromptConfig
from pipeline.prompts.templates import (
    COMMAND_PHRASES, DROPS, EGO_LABEL, LABEL_PHRASES, LANE_PHRASES, NO_LABEL_AGENT, NO_LABEL_LANE,
    SLP_SUBJECT,
)
from pipeline.prompts.text import (
    check_finite, const_strings, fixed_array, index_of, join_strings, xy_strings, require_columns, str_column, to_tenths, fmt1, fmt_deg,
    traj_phrase,
)
from pipeline.prompts.tokens import content_tokens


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
        return join_strings(*[p for p in self._parts(variant) if p is not None], sep="")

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


def ego_pieces(samples, cfg: PromptConfig) -> tuple[Pieces, Pieces]:
    """ALP ego and SLP ego pieces from the samples table."""
    import pyarrow as pa

    require_columns(samples, "samples", ["sample_token", "ego_fut_traj", "ego_fut_mask", "command", "ego_status"])
    tok = str_column(samples, "sample_token")
    n = len(tok)
    fut = fixed_array(samples.column("ego_fut_traj"), (6, 2))
    mask = fixed_array(samples.column("ego_fut_mask"), (6,)).astype(bool)
    status = fixed_array(samples.column("ego_status"), (6,))
    toks = tok.to_pylist() if n else []
    check_finite("samples", toks, "ego_fut_traj", np.where(mask[..., None], fut, 0.0))
    check_finite("samples", toks, "ego_status[5] (speed)", status[:, 5])
    ft = to_tenths(np.where(mask[..., None], fut, 0.0))
    fx, fy = ft[..., 0], ft[..., 1]
    traj = traj_phrase(fx, fy, mask)
    l, w, h = cfg.ego_size
    size = join_strings(fmt1([l] * n), "x", fmt1([w] * n), "x", fmt1([h] * n), " m at the origin", sep="")
    bbox = join_strings(const_strings(",", n), const_strings(" ", n), size, sep="")
    alp = Pieces("alp", "ego", tok, tok, const_strings("ego", n), [
        ("label", const_strings(EGO_LABEL, n), const_strings(NO_LABEL_AGENT, n)),
        ("bbox", bbox, None),
        ("traj", traj, None),
    ])
    _fit_traj(alp, 2, lambda idx: traj_phrase(fx[idx], fy[idx], mask[idx], steps=[1, 3, 5]), cfg.token_budget)

    cmd = str_column(samples, "command").to_pylist()
    bad = [i for i, c in enumerate(cmd) if c not in COMMAND_PHRASES]
    if bad:
        raise VLPError(f"table samples: command {cmd[bad[0]]!r} of sample {toks[bad[0]]} is not one of "
                       f"{', '.join(COMMAND_PHRASES)}")
    command = pa.array([COMMAND_PHRASES[c] for c in cmd], pa.string()) if n else pa.array([], pa.string())
    speed = join_strings(const_strings(", speed ", n), fmt1(status[:, 5]), const_strings(" m/s", n), sep="")

    def slp_traj(idx=None, steps=None):
        if idx is None:
            return join_strings(speed, traj_phrase(fx, fy, mask, steps=steps), sep="")
        return join_strings(speed.take(pa.array(idx)), traj_phrase(fx[idx], fy[idx], mask[idx], steps=steps), sep="")

    slp = Pieces("slp", "ego", tok, tok, const_strings("ego", n), [
        (None, const_strings(SLP_SUBJECT, n), None),
        ("command", command, None),
        ("traj", slp_traj(), None),
    ])
    _fit_traj(slp, 2, lambda idx: slp_traj(idx, steps=[1, 3, 5]), cfg.token_budget)
    return alp, slp


def fg_pieces(agents, cfg: PromptConfig) -> Pieces:
    """ALP foreground pieces for agents rows with in_range and a label (caller filters)."""
    import pyarrow as pa

    require_columns(agents, "agents", ["token", "sample_token", "label", "x", "y", "l", "w", "h", "yaw",
                                "fut_traj", "fut_mask"])
    tok = str_column(agents, "token")
    n = len(tok)
    toks = tok.to_pylist() if n else []
    cols = {c: agents.column(c).to_numpy().astype(np.float64) for c in ("x", "y", "l", "w", "h", "yaw")}
    for c, v in cols.items():
        check_finite("agents", toks, c, v)
    fut = fixed_array(agents.column("fut_traj"), (6, 2))
    mask = fixed_array(agents.column("fut_mask"), (6,)).astype(bool)
    check_finite("agents", toks, "fut_traj", np.where(mask[..., None], fut, 0.0))
    labels = str_column(agents, "label")
    lab = labels.to_pylist()
    bad = [i for i, v in enumerate(lab) if v not in LABEL_PHRASES]
    if bad:
        raise VLPError(f"table agents: label {lab[bad[0]]!r} of annotation {toks[bad[0]]} is not a detection "
                       f"class ({', '.join(LABEL_PHRASES)})")
    import pyarrow.compute as pc

    keys = pa.array(list(LABEL_PHRASES), pa.string())
    phrases = pa.array(list(LABEL_PHRASES.values()), pa.string())
    label_piece = phrases.take(pa.array(index_of(lab, keys)))
    xt, yt = to_tenths(cols["x"]), to_tenths(cols["y"])
    # compact (no commas): 3 CLIP tokens fewer, so more trajectories fit at 0.5 s steps
    bbox = join_strings(const_strings(" at ", n), xy_strings(xt, yt), const_strings(" size ", n), fmt1(cols["l"]), const_strings("x", n),
                 fmt1(cols["w"]), const_strings("x", n), fmt1(cols["h"]), const_strings(" heading ", n),
                 fmt_deg(cols["yaw"]), const_strings("°", n), sep="")
    ft = to_tenths(np.where(mask[..., None], fut, 0.0))
    ox = np.where(mask, ft[..., 0] - xt[:, None], 0)
    oy = np.where(mask, ft[..., 1] - yt[:, None], 0)
    p = Pieces("alp", "fg", tok, str_column(agents, "sample_token"), labels, [
        ("label", label_piece, const_strings(NO_LABEL_AGENT, n)),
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
    xy = fixed_array(flat, (2,)) if len(flat) else np.zeros((0, 2))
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
    return to_tenths(pts[..., 0]), to_tenths(pts[..., 1])


def lane_pieces(lanes, cfg: PromptConfig) -> Pieces:
    import pyarrow as pa
    import pyarrow.compute as pc

    require_columns(lanes, "lanes", ["token", "sample_token", "kind", "points"])
    tok = str_column(lanes, "token")
    n = len(tok)
    toks = tok.to_pylist() if n else []
    kinds = str_column(lanes, "kind")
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
        p = join_strings(const_strings(" ", n), xy_strings(xt[:, k], yt[:, k]), sep="")
        if k > 0:
            same = (xt[:, k] == xt[:, k - 1]) & (yt[:, k] == yt[:, k - 1])
            p = pc.if_else(pa.array(same), "", p)
        pts.append(p)
    keys = pa.array(list(LANE_PHRASES), pa.string())
    phrases = pa.array(list(LANE_PHRASES.values()), pa.string())
    label_piece = phrases.take(pa.array(index_of(kl, keys)))
    where = join_strings(const_strings(" through", n), *pts, sep="")
    return Pieces("alp", "lane", tok, str_column(lanes, "sample_token"), kinds, [
        ("label", label_piece, const_strings(NO_LABEL_LANE, n)),
        ("bbox", where, None),
    ])
