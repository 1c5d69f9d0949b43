"""Rasterise ground-truth footprints (boxes, polylines, polygons) into a `BEVGrid` as bool masks.

All three rasterisers work row by row ("scanline"): for every grid row (a line `x = x_i`
through the row's cell centres) the footprint's intersection with that line is an interval of
`y` (or, for a polygon, a set of edge crossings), computed in closed form and vectorised over
all shapes x rows; the intervals are then filled into `(N, H, W)` masks with a difference array
and a cumulative sum. Cost is O(N*H) for the geometry plus a few passes over the output masks:
a batch of a few hundred agents takes milliseconds, also on VAD's / UniAD's 200 x 200 grids.

Convention (see `vlp/core/grid.py`): a cell is in a mask when its *centre* is inside the footprint
(box, capsule around a polyline: boundary included; polygon: even-odd rule). Masks index
`[n, row (x forward), col (y left)]`.

Non-empty guarantee (`min_one=True`, the default): a footprint that covers no cell centre
(a box smaller than a cell, a polyline thinner than a cell between two centres) still marks the
cell containing its reference point when that point is inside the grid: the box centre, or
each polyline / polygon vertex. So every footprint that lies (partly) in the grid gets a
non-empty mask and ALP never pools over zero cells; footprints wholly outside the grid give
empty masks (the caller should not pass them; `ALPLoss` reports them as `alp_empty`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from vlp.core.contracts import EGO_CENTRE_X_M, EGO_LENGTH_M, EGO_WIDTH_M
from vlp.core.grid import BEVGrid

# Relative tolerance on the boundary tests: a centre lying exactly on a box edge (or at exactly
# width_m / 2 from a polyline) counts as inside even after floating-point rounding.
_EPS = 1e-9

# The ego footprint in our ego frame (x forward, y left; origin at the rear axle) is the ST-P3 /
# VAD box moved by the lidar's x offset: vlp/core/contracts.py, docs/metrics.md "The ego footprint".


def ego_box(length: float = EGO_LENGTH_M, width: float = EGO_WIDTH_M, centre_x: float = EGO_CENTRE_X_M) -> np.ndarray:
    """The ego car's footprint as one `(1, 5)` box `(x, y, l, w, yaw)` in the current ego frame."""
    return np.array([[centre_x, 0.0, length, width, 0.0]], dtype=np.float64)


def check_frame(grid: BEVGrid, frame: str) -> None:
    """Refuse footprints in another frame than the grid's: ego-frame boxes rasterised into a BEVFormer
    grid (frame "fl", origin at the lidar) would land about 0.94 m off without a word."""
    if frame != grid.frame:
        raise ValueError(f"footprints in the {frame!r} frame given for a grid in the {grid.frame!r} frame: move them "
                         f"into it first (BEVFormerLayout.boxes_from_ego(boxes, lidar2ego) / points_from_ego / "
                         f"boxes_from_lidar give 'fl'; or vlp.VLPHead.masks(..., frame='ego' | 'lidar')) and pass "
                         f"frame={grid.frame!r}")


def _centres(grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = grid.cell_centres()
    return xs.astype(np.float64), ys.astype(np.float64)


def _linear_band(alpha: np.ndarray, beta: np.ndarray, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """The `y` interval where `lo <= alpha + beta * y <= hi` (elementwise; empty when lo_y > hi_y)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (lo - alpha) / beta
        b = (hi - alpha) / beta
    y_lo = np.minimum(a, b)
    y_hi = np.maximum(a, b)
    flat = beta == 0  # constraint does not depend on y: all or nothing
    inside = (alpha >= lo) & (alpha <= hi)
    y_lo = np.where(flat, np.where(inside, -np.inf, np.inf), y_lo)
    y_hi = np.where(flat, np.where(inside, np.inf, -np.inf), y_hi)
    return y_lo, y_hi


def _fill_intervals(n_shapes: int, grid: BEVGrid, shape_idx: np.ndarray, y_lo: np.ndarray, y_hi: np.ndarray) -> np.ndarray:
    """Union of closed `y` intervals per (shape, row) -> `(N, H, W)` bool.

    `shape_idx (S,)` maps each interval set to its shape; `y_lo, y_hi (S, H)` per row.
    Cells whose centre `y_j` satisfies `y_lo <= y_j <= y_hi` are set.
    """
    H, W = grid.bev_h, grid.bev_w
    y0, dy = grid.y_range[0], grid.dy
    # centre y_j = y0 + (j + 0.5) * dy  ->  j in [ceil(t_lo), floor(t_hi)] with t = (y - y0) / dy - 0.5
    with np.errstate(invalid="ignore", over="ignore"):
        t_lo = np.ceil((y_lo - y0) / dy - 0.5)
        t_hi = np.floor((y_hi - y0) / dy - 0.5)
    t_lo = np.clip(np.nan_to_num(t_lo, nan=W, posinf=W, neginf=0), 0, W)
    t_hi = np.clip(np.nan_to_num(t_hi, nan=-1, posinf=W - 1, neginf=-1), -1, W - 1)
    j_lo = t_lo.astype(np.int64)  # (S, H)
    j_hi = t_hi.astype(np.int64)  # (S, H)
    if len(shape_idx) == n_shapes and (shape_idx == np.arange(n_shapes)).all():
        # one interval per (shape, row), e.g. boxes: compare directly, nothing to accumulate
        j = np.arange(W)
        return (j >= j_lo[:, :, None]) & (j <= j_hi[:, :, None])  # (N, H, W)
    s, r = np.nonzero(j_lo <= j_hi)
    n = shape_idx[s]
    return _from_edges(n_shapes, H, W, n * H + r, j_lo[s, r], n * H + r, j_hi[s, r] + 1) > 0


def _from_edges(n_shapes: int, H: int, W: int, on_nr, on_j, off_nr, off_j) -> np.ndarray:
    """Difference array -> `(N, H, W)` counts: +1 at (shape*row, col) `on`, -1 at `off` (col <= W).

    Laid out column-major, `(W + 1, N * H)` int16, so the running sum over columns is W in-place
    vector adds of length N*H (numpy's cumsum, along either axis, is ~10x slower here); the
    edges are counted with a sort (`np.unique`), which beats `np.add.at` and a dense bincount.
    """
    NH = n_shapes * H
    diff = np.zeros((W + 1) * NH, dtype=np.int16)
    for nr, j, sign in ((on_nr, on_j, 1), (off_nr, off_j, -1)):
        at, count = np.unique(np.asarray(j, dtype=np.int64) * NH + nr, return_counts=True)
        diff[at] += (sign * count).astype(np.int16)
    counts = diff.reshape(W + 1, NH)[:W]  # (W, N*H)
    for j in range(1, W):
        counts[j] += counts[j - 1]
    return np.ascontiguousarray(counts.reshape(W, n_shapes, H).transpose(1, 2, 0))  # (N, H, W)


def _mark_points(masks: np.ndarray, grid: BEVGrid, shape_idx: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    """For shapes with an empty mask, set the cells containing their in-grid reference points."""
    if len(shape_idx) == 0:
        return
    empty = ~masks.reshape(len(masks), -1).any(axis=1)
    keep = empty[shape_idx] & grid.contains(x, y)
    if not keep.any():
        return
    r, c = grid.to_cell(x[keep], y[keep])
    r = np.clip(np.floor(r).astype(np.int64), 0, grid.bev_h - 1)
    c = np.clip(np.floor(c).astype(np.int64), 0, grid.bev_w - 1)
    masks[shape_idx[keep], r, c] = True


def box_masks(boxes, grid: BEVGrid, min_one: bool = True, frame: str = "ego") -> np.ndarray:
    """Rotated rectangles -> `(N, H, W)` bool masks.

    boxes: `(N, 5)` rows `(x, y, l, w, yaw)` in the grid's frame (metres, radians); `l` runs along
    the heading `yaw` (counter-clockwise from +x), `w` across it. A cell is in when its centre is
    inside the closed rectangle. With `min_one`, a box covering no centre gets the cell containing
    its centre, if that is in the grid (see the module doc). `frame`: the boxes' frame, which must be
    the grid's (`grid.frame`; a ValueError otherwise).
    """
    check_frame(grid, frame)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)  # (N, 5)
    N = len(boxes)
    if N == 0:
        return np.zeros((0, grid.bev_h, grid.bev_w), dtype=bool)
    xs, _ = _centres(grid)
    x0, y0, length, width, yaw = (boxes[:, k : k + 1] for k in range(5))  # each (N, 1)
    c, s = np.cos(yaw), np.sin(yaw)
    dxr = xs[None, :] - x0  # (N, H)
    # box frame: u = c*(x-x0) + s*(y-y0) along the heading, v = -s*(x-x0) + c*(y-y0) across it
    hl = length / 2 * (1 + _EPS) + _EPS
    hw = width / 2 * (1 + _EPS) + _EPS
    u_lo, u_hi = _linear_band(c * dxr - s * y0, np.broadcast_to(s, dxr.shape), -hl, hl)  # (N, H)
    v_lo, v_hi = _linear_band(-s * dxr - c * y0, np.broadcast_to(c, dxr.shape), -hw, hw)  # (N, H)
    masks = _fill_intervals(N, grid, np.arange(N), np.maximum(u_lo, v_lo), np.minimum(u_hi, v_hi))
    if min_one:
        _mark_points(masks, grid, np.arange(N), boxes[:, 0], boxes[:, 1])
    return masks


def _as_point_lists(shapes: Sequence) -> list[np.ndarray]:
    out = []
    for k, p in enumerate(shapes):
        p = np.asarray(p, dtype=np.float64)
        if p.size == 0:
            p = p.reshape(0, 2)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"shape {k}: expected a (K, 2) array of points, got {p.shape}")
        out.append(p)
    return out


def polyline_masks(polylines: Sequence, grid: BEVGrid, width_m: float, min_one: bool = True, frame: str = "ego") -> np.ndarray:
    """Polylines -> `(N, H, W)` bool "thin" masks: cells whose centre is within `width_m / 2` of a segment.

    polylines: a list of `(K, 2)` arrays of `(x, y)` vertices (K >= 1; a single point gives a disc,
    K = 0 an empty mask). Use `width_m >= max(dx, dy) * sqrt(2)` for masks without gaps; with a
    thinner width, `min_one` still marks the cells of the in-grid vertices of a polyline that
    would otherwise be empty. `frame`: as `box_masks`.
    """
    check_frame(grid, frame)
    polys = _as_point_lists(polylines)
    N = len(polys)
    H, W = grid.bev_h, grid.bev_w
    if N == 0:
        return np.zeros((0, H, W), dtype=bool)
    r = float(width_m) / 2
    if r < 0:
        raise ValueError(f"width_m must be >= 0, got {width_m}")
    # segments (a -> b) of all polylines, a 1-point polyline is a zero-length segment
    a_list, b_list, idx_list = [], [], []
    for n, p in enumerate(polys):
        if len(p) == 0:
            continue
        if len(p) == 1:
            a_list.append(p), b_list.append(p)
        else:
            a_list.append(p[:-1]), b_list.append(p[1:])
        idx_list.append(np.full(max(len(p) - 1, 1), n, dtype=np.int64))
    if not idx_list:
        return np.zeros((N, H, W), dtype=bool)
    a = np.concatenate(a_list)  # (S, 2)
    b = np.concatenate(b_list)  # (S, 2)
    seg_idx = np.concatenate(idx_list)  # (S,)
    xs, _ = _centres(grid)
    rr = r * (1 + _EPS) + _EPS

    d = b - a  # (S, 2)
    length = np.hypot(d[:, 0], d[:, 1])  # (S,)
    safe = np.where(length > 0, length, 1.0)
    ux, uy = d[:, 0] / safe, d[:, 1] / safe  # unit direction (S,)
    X = xs[None, :]  # (1, H)
    ax, ay, bx, by = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]  # each (S, 1)

    def disc(px, py):  # y interval of the disc of radius rr around (px, py) on each row line
        h2 = rr**2 - (X - px) ** 2  # (S, H)
        h = np.sqrt(np.maximum(h2, 0))
        return np.where(h2 >= 0, py - h, np.inf), np.where(h2 >= 0, py + h, -np.inf)

    lo1, hi1 = disc(ax, ay)
    lo2, hi2 = disc(bx, by)
    # the rectangle swept by the segment: 0 <= u <= L along it, |v| <= rr across it
    ux_, uy_ = ux[:, None], uy[:, None]
    u_lo, u_hi = _linear_band((X - ax) * ux_ - ay * uy_, np.broadcast_to(uy_, (len(a), len(xs))), -_EPS, length[:, None] * (1 + _EPS) + _EPS)
    v_lo, v_hi = _linear_band(-(X - ax) * uy_ - ay * ux_, np.broadcast_to(ux_, (len(a), len(xs))), -rr, rr)
    lo3, hi3 = np.maximum(u_lo, v_lo), np.minimum(u_hi, v_hi)
    rect = (length[:, None] > 0) & (lo3 <= hi3)
    lo3, hi3 = np.where(rect, lo3, np.inf), np.where(rect, hi3, -np.inf)
    # the capsule is convex, so its cut with a row line is one interval: the hull of the pieces
    y_lo = np.minimum(np.minimum(lo1, lo2), lo3)  # (S, H)
    y_hi = np.maximum(np.maximum(hi1, hi2), hi3)  # (S, H)
    masks = _fill_intervals(N, grid, seg_idx, y_lo, y_hi)
    if min_one:
        pts = np.concatenate([p for p in polys if len(p)])
        pidx = np.concatenate([np.full(len(p), n, dtype=np.int64) for n, p in enumerate(polys) if len(p)])
        _mark_points(masks, grid, pidx, pts[:, 0], pts[:, 1])
    return masks


def polygon_masks(polygons: Sequence, grid: BEVGrid, min_one: bool = True, frame: str = "ego") -> np.ndarray:
    """Closed polygons -> `(N, H, W)` bool masks by the even-odd rule on cell centres.

    polygons: a list of `(K, 2)` vertex arrays (the closing edge last -> first is implied; a
    repeated first vertex at the end is harmless). K < 3 has no interior; with `min_one` its
    in-grid vertices' cells are marked like a too-small polygon's. `frame`: as `box_masks`.
    """
    check_frame(grid, frame)
    polys = _as_point_lists(polygons)
    N = len(polys)
    H, W = grid.bev_h, grid.bev_w
    if N == 0:
        return np.zeros((0, H, W), dtype=bool)
    a_list, b_list, idx_list = [], [], []
    for n, p in enumerate(polys):
        if len(p) >= 3:
            a_list.append(p), b_list.append(np.roll(p, -1, axis=0))
            idx_list.append(np.full(len(p), n, dtype=np.int64))
    masks = np.zeros((N, H, W), dtype=bool)
    if idx_list:
        a = np.concatenate(a_list)  # (E, 2)
        b = np.concatenate(b_list)  # (E, 2)
        edge_idx = np.concatenate(idx_list)  # (E,)
        xs, _ = _centres(grid)
        X = xs[None, :]  # (1, H)
        ax, ay, bx, by = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]
        crosses = (ax > X) != (bx > X)  # half-open rule: each vertex counted once, (E, H)
        with np.errstate(divide="ignore", invalid="ignore"):
            y_star = ay + (X - ax) * (by - ay) / (bx - ax)  # (E, H) where the edge meets the row line
        # a ray from the centre towards +y crosses the edge when y_j < y_star:
        # those are columns j < k with k = ceil((y_star - y0) / dy - 0.5)
        with np.errstate(invalid="ignore"):
            k = np.ceil((y_star - grid.y_range[0]) / grid.dy - 0.5)
        k = np.clip(np.nan_to_num(k, nan=0), 0, W).astype(np.int64)
        e, r = np.nonzero(crosses & (k > 0))
        nr = edge_idx[e] * H + r
        masks = (_from_edges(N, H, W, nr, np.zeros_like(nr), nr, k[e, r]) % 2).astype(bool)
    if min_one:
        nz = [(n, p) for n, p in enumerate(polys) if len(p)]
        if nz:
            pts = np.concatenate([p for _, p in nz])
            pidx = np.concatenate([np.full(len(p), n, dtype=np.int64) for n, p in nz])
            _mark_points(masks, grid, pidx, pts[:, 0], pts[:, 1])
    return masks
