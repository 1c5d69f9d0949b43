"""Open-loop planning metrics (L2, collision rate) and BEV occupancy IoU: pure numpy.

Conventions (docs/metrics.md: "Frames", "The ego footprint", "Collision", "Protocols"):

* Trajectories are `(N, T=6, 2)` cumulative positions of the next 6 keyframes (0.5 s apart)
  in each sample's current **ego frame** (x forward, y left, metres; origin = the nuScenes
  ego pose, i.e. the rear axle).
* Collision is measured on an occupancy grid of 200 x 200 cells of 0.5 m covering
  x, y in [-50, 50] m (ST-P3 / VAD). Obstacles are the ground-truth boxes drawn rotated at
  their GT future position and yaw for that step, only where their future mask is set. The ego
  footprint (`vlp.core.contracts.EGO_*`: 4.084 m x 1.85 m) is placed at each predicted waypoint; a step collides when a
  cell is covered by both. A step where the **GT** trajectory itself collides is not counted
  (its indicator is 0, the denominator is unchanged: VAD's `evaluate_coll`).
* A cell is covered by a rectangle when its centre lies inside the rectangle; the cell that
  contains the rectangle's centre is always covered, so an obstacle narrower than a cell (a
  pedestrian between cell centres) still occupies one cell, as the boundary pixels of VAD's
  `cv2.fillPoly` do. Cells outside the grid do not exist (VAD clips indices to the border,
  which folds off-grid footprint cells onto the edge row; we drop them).

Protocols (`protocol=`; `vad` lives in `vlp/eval/vad_metric.py` and aggregates as `stp3`):

* `stp3` (default; ST-P3 / VAD): for horizon k s (k = 1, 2, 3) the per-sample value is the
  mean of the per-step values over the first 2k steps; averaged over the samples whose
  6-step GT future is complete (`fut_valid`); the others are excluded and counted.
* `uniad`: per-timestep values at steps 2, 4, 6 (1, 2, 3 s), no averaging over the horizon;
  a step whose GT is masked contributes 0 and no sample is dropped (UniAD's PlanningMetric
  divides masked sums by the number of samples). The obstacles are the same as for `stp3`
  (UniAD builds them from vehicle occupancy only), so the protocols differ only in averaging.
* `vad`: VAD's own code reproduced, quirks included (lidar positions, its two grids and
  truncation, its obstacle selection by category index); see `vlp/eval/vad_metric.py`. The default
  stays the symmetric rule above: left and right are treated alike, every vehicle and pedestrian
  is an obstacle, and the cell tests are exact, so a difference between two planners is not an
  artefact of where the grid happens to fall; `vad` exists so numbers can stand beside published
  ones.

The collision computation never rasterises full grids: for each (sample, step) it enumerates
the at most 11 x 11 cells of the ego footprint and tests them against the obstacle boxes that
can reach them (a bounding-circle prefilter), which is exactly equivalent to drawing the
obstacles on the 200 x 200 grid and testing the footprint cells (`occupancy_grid` and
`footprint_grid` do that, for plots and for the equivalence test).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from vlp.core.contracts import EGO_CENTRE_X_M, EGO_LENGTH_M, EGO_WIDTH_M
from vlp.core.errors import VLPError
from vlp.core.grid import BEVGrid

# Horizons reported (seconds) and the keyframe period.
HORIZONS_S = (1, 2, 3)
DT_S = 0.5

# Obstacles for the collision metric, selected by nuScenes category *name*: every vehicle and
# every pedestrian. This is what ST-P3 intended: its index lists `vehicle: 14..23` and
# `human: 2..8` are indices of the nuScenes-lidarseg category list (14 vehicle.bicycle ...
# 23 vehicle.truck; 2 human.pedestrian.adult ... 8 human.pedestrian.wheelchair). VAD applies the
# same lists to nuScenes' *category table*: the position of the annotation's category in v1.0
# `category.json` (`cat2idx` in its converter; adult, child, wheelchair, stroller, ...), so `human`
# selects wheelchair .. car (8 is vehicle.car: cars are obstacles in VAD) and `vehicle` selects
# construction .. bicycle_rack; after its test pipeline's detection-class filter that leaves car,
# construction vehicle, trailer, police officer, construction worker, barrier and traffic cone,
# and misses adult / child pedestrians, trucks, buses, motorcycles and bicycles. `--protocol vad`
# (`vlp/eval/vad_metric.py`) reproduces that selection; the default selects by name instead.
OBSTACLE_CATEGORIES = (
    "vehicle.bicycle",
    "vehicle.bus.bendy",
    "vehicle.bus.rigid",
    "vehicle.car",
    "vehicle.construction",
    "vehicle.emergency.ambulance",
    "vehicle.emergency.police",
    "vehicle.motorcycle",
    "vehicle.trailer",
    "vehicle.truck",
    "human.pedestrian.adult",
    "human.pedestrian.child",
    "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility",
    "human.pedestrian.police_officer",
    "human.pedestrian.stroller",
    "human.pedestrian.wheelchair",
)
OBSTACLE_PREFIXES = ("vehicle.", "human.pedestrian.")  # also admits sub-categories not listed above

# BEV occupancy classes of the perception head, in channel order (docs/contracts.md).
OCC_CLASSES = ("vehicle", "pedestrian", "divider", "ped_crossing", "boundary")

PROTOCOLS = ("stp3", "uniad")


@dataclass(frozen=True)
class CollisionConfig:
    grid: BEVGrid = field(
        default_factory=lambda: BEVGrid(x_range=(-50.0, 50.0), y_range=(-50.0, 50.0), bev_h=200, bev_w=200)
    )  # ST-P3 / VAD collision grid: 200 x 200 cells of 0.5 m over x, y in [-50, 50] m
    ego_length: float = EGO_LENGTH_M  # m, along x (nuScenes Renault Zoe, as ST-P3 / VAD)
    ego_width: float = EGO_WIDTH_M  # m, along y
    # Footprint centre ahead of the trajectory point, metres. VAD's trajectories are lidar
    # positions and its footprint is centred 0.5 m ahead of the lidar; our trajectories are ego
    # pose positions (rear axle), about 0.94 m (LIDAR_TOP's x offset) behind the lidar, so the
    # same footprint is centred 0.5 + 0.94 = 1.44 m ahead of our trajectory point (docs/metrics.md).
    ego_front_offset: float = EGO_CENTRE_X_M
    rotate_footprint: bool = True  # True (default): turned with the planned heading at each waypoint (`footprint_headings`, the trajectory's tangent; GT and predicted alike); False: axis-aligned as VAD (heading ignored)
    min_heading_step: float = 0.1  # m; a shorter step keeps the previous heading (stopped car)


def is_obstacle(categories) -> np.ndarray:
    """Boolean mask of the categories that count as obstacles (vehicles and pedestrians by name)."""
    cats = np.asarray(categories, dtype=object)
    return np.array([isinstance(c, str) and c.startswith(OBSTACLE_PREFIXES) for c in cats], dtype=bool)


# --------------------------------------------------------------------------- obstacles


@dataclass
class Obstacles:
    """GT obstacle boxes flattened over (sample, step): one entry per box per valid future step."""

    sample: np.ndarray  # (M,) int, index into the evaluated sample order
    step: np.ndarray  # (M,) int in [0, T)
    xy: np.ndarray  # (M, 2) box centre, ego frame of the sample
    yaw: np.ndarray  # (M,) rad
    lw: np.ndarray  # (M, 2) length (along yaw), width

    def __len__(self) -> int:
        return len(self.sample)

    @staticmethod
    def empty() -> "Obstacles":
        return Obstacles(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)))


def table_column(table: Any, name: str, shape: tuple = ()) -> np.ndarray:
    """A column of a pyarrow Table or a mapping of arrays as numpy, reshaped to (n, *shape)."""
    if isinstance(table, Mapping):
        if name not in table:
            raise KeyError(name)
        arr = np.asarray(table[name])
    else:
        import pyarrow as pa

        if name not in table.column_names:
            raise KeyError(name)
        col = table.column(name).combine_chunks()
        if isinstance(col.type, (pa.FixedSizeListType, pa.ListType, pa.LargeListType)):
            flat = col
            while isinstance(flat.type, (pa.FixedSizeListType, pa.ListType, pa.LargeListType)):
                flat = flat.flatten()
            arr = flat.to_numpy(zero_copy_only=False)
        else:
            arr = col.to_numpy(zero_copy_only=False)
    n = len(table[name]) if isinstance(table, Mapping) else table.num_rows
    return arr.reshape((n, *shape)) if shape else arr



def gt_futures_of(samples: Any, tokens: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The predicted tokens' GT: futures `(N, 6, 2)` as stored (NaN where unknown), their valid mask
    `(N, 6)` (listed valid and finite) and the rows into the samples table. A token the table lacks
    is a VLPError. Shared by the open-loop evaluation and the PDM score, which zero them their own way."""
    all_tokens = table_column(samples, "sample_token").astype(str)
    index = {t: i for i, t in enumerate(all_tokens)}
    missing = [t for t in tokens if t not in index]
    if missing:
        raise VLPError(f"samples table has no sample_token {missing[0]!r} ({len(missing)} predicted samples missing)")
    rows = np.array([index[t] for t in tokens], dtype=np.int64)
    fut = table_column(samples, "ego_fut_traj", (6, 2)).astype(np.float64)[rows]  # (N, 6, 2)
    mask = table_column(samples, "ego_fut_mask", (6,)).astype(bool)[rows] & np.isfinite(fut).all(-1)  # (N, 6)
    return fut, mask, rows

def obstacles_from_agents(agents: Any, sample_tokens, n_steps: int = 6) -> Obstacles:
    """Collect the obstacle boxes of the given samples from the agents table.

    `agents`: pyarrow Table (or mapping of arrays) with `sample_token, category, l, w,
    fut_traj (6x2), fut_yaw (6), fut_mask (6)`; positions and yaws in the sample's current ego
    frame. Only vehicles and pedestrians (`OBSTACLE_CATEGORIES`) at steps with `fut_mask` set.
    """
    index = {tok: i for i, tok in enumerate(sample_tokens)}
    toks = table_column(agents, "sample_token")
    if len(toks) == 0:
        return Obstacles.empty()
    sidx = np.array([index.get(t, -1) for t in toks], dtype=np.int64)
    keep = (sidx >= 0) & is_obstacle(table_column(agents, "category"))
    rows = np.nonzero(keep)[0]
    if len(rows) == 0:
        return Obstacles.empty()
    fut = table_column(agents, "fut_traj", (n_steps, 2)).astype(np.float64)[rows]  # (A, T, 2)
    yaw = table_column(agents, "fut_yaw", (n_steps,)).astype(np.float64)[rows]  # (A, T)
    mask = table_column(agents, "fut_mask", (n_steps,)).astype(bool)[rows]  # (A, T)
    lw = np.stack([table_column(agents, "l"), table_column(agents, "w")], axis=1).astype(np.float64)[rows]  # (A, 2)
    mask &= np.isfinite(fut).all(-1) & np.isfinite(yaw)
    a, t = np.nonzero(mask)
    return Obstacles(sample=sidx[rows][a], step=t, xy=fut[a, t], yaw=yaw[a, t], lw=lw[a])


# --------------------------------------------------------------------------- footprint


def trajectory_headings(traj: np.ndarray, min_step: float = 0.1) -> np.ndarray:
    """Heading of each waypoint from consecutive waypoints (the first from the origin), `(N, T)`.

    A step shorter than `min_step` metres keeps the previous heading (0 = ego x axis at start).
    """
    traj = np.asarray(traj, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(traj[:, :1]), traj[:, :-1]], axis=1)  # (N, T, 2)
    d = traj - prev  # (N, T, 2)
    moving = np.hypot(d[..., 0], d[..., 1]) >= min_step  # (N, T)
    raw = np.arctan2(d[..., 1], d[..., 0])  # (N, T)
    out = np.zeros(traj.shape[:2])
    h = np.zeros(traj.shape[0])
    for t in range(traj.shape[1]):  # T = 6: a loop over steps, vectorised over samples
        h = np.where(moving[:, t], raw[:, t], h)
        out[:, t] = h
    return out


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def footprint_headings(traj: np.ndarray, min_step: float = 0.1, mask: np.ndarray | None = None) -> np.ndarray:
    """The planned heading at each waypoint, `(N, T)`: the trajectory's tangent there, estimated as the
    mean of the headings of the chords before and after it (`trajectory_headings`: the first chord from the
    origin, a chord under `min_step` keeps the previous heading); the last waypoint extrapolates the last
    chord's turn by half a step. Exact on a circular arc driven at constant speed (a chord's heading is the
    tangent's half-way between its ends), so a rear axle that drives an arc gets the body's heading, and
    the footprint centred ahead of it sits on the body (docs/metrics.md, "The ego footprint"). `mask (N, T)`:
    the valid steps (a GT future's prefix); a masked step's chord keeps the last valid heading, so the last
    valid waypoint takes its own chord's heading (no waypoint beyond it to say where it turns)."""
    traj = np.asarray(traj, dtype=np.float64)
    if mask is not None:  # masked points repeat the last valid one: their chords are stops (heading kept)
        m = np.asarray(mask, dtype=bool)
        last = np.maximum.accumulate(np.where(m, np.arange(m.shape[1]), -1), axis=1)  # (N, T) last valid step
        held = np.take_along_axis(traj, np.maximum(last, 0)[..., None], axis=1)
        traj = np.where(m[..., None], traj, np.where((last >= 0)[..., None], held, 0.0))
    c = trajectory_headings(traj, min_step)  # (N, T) chord headings
    if c.shape[1] < 2:
        return c
    ext = c[:, -1] + _wrap(c[:, -1] - c[:, -2])
    if mask is not None:
        ext = np.where(m[:, -1], ext, c[:, -1])  # the future ends earlier: no turn to extrapolate
    nxt = np.concatenate([c[:, 1:], ext[:, None]], axis=1)  # the chord after each waypoint
    return c + 0.5 * _wrap(nxt - c)


def _footprint_pose(traj: np.ndarray, cfg: CollisionConfig, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Footprint centres `(N, T, 2)` and yaws `(N, T)` for the trajectory points (`mask`: valid steps)."""
    traj = np.asarray(traj, dtype=np.float64)
    if cfg.rotate_footprint:
        yaw = footprint_headings(traj, cfg.min_heading_step, mask)  # (N, T)
    else:
        yaw = np.zeros(traj.shape[:2])
    off = cfg.ego_front_offset * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (N, T, 2)
    return traj + off, yaw


def _inside(px, py, cx, cy, yaw, length, width, eps: float = 1e-9) -> np.ndarray:
    """Points (px, py) inside rotated rectangles (broadcasting)."""
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = px - cx, py - cy
    u = dx * c + dy * s
    v = -dx * s + dy * c
    return (np.abs(u) <= length / 2 + eps) & (np.abs(v) <= width / 2 + eps)


def _cell_of(grid: BEVGrid, xy: np.ndarray) -> np.ndarray:
    """Integer cell (row, col) containing each point, `(..., 2)`; may lie outside the grid."""
    r, c = grid.to_cell(xy[..., 0], xy[..., 1])
    return np.stack([np.floor(r), np.floor(c)], axis=-1).astype(np.int64)


def _footprint_cells(centres: np.ndarray, yaws: np.ndarray, cfg: CollisionConfig):
    """Cells covered by the ego footprint at each pose.

    Returns `(cells (N, T, K, 2) int, valid (N, T, K) bool)`: K = the window of candidate cells
    around the footprint's bounding box; `valid` marks the covered cells inside the grid.
    """
    g = cfg.grid
    half = 0.5 * np.hypot(cfg.ego_length, cfg.ego_width)  # bounding radius of the footprint
    n = int(np.ceil(2 * half / min(g.dx, g.dy))) + 2  # window side in cells
    lo = _cell_of(g, centres - half)  # (N, T, 2) lowest row / col of the window
    ar = np.arange(n)
    rows = lo[..., 0, None, None] + ar[:, None]  # (N, T, n, 1)
    cols = lo[..., 1, None, None] + ar[None, :]  # (N, T, 1, n)
    rows, cols = np.broadcast_arrays(rows, cols)  # (N, T, n, n)
    cx = g.x_range[0] + (rows + 0.5) * g.dx
    cy = g.y_range[0] + (cols + 0.5) * g.dy
    inside = _inside(
        cx, cy, centres[..., 0, None, None], centres[..., 1, None, None], yaws[..., None, None],
        cfg.ego_length, cfg.ego_width,
    )  # (N, T, n, n)
    own = _cell_of(g, centres)  # (N, T, 2)
    inside |= (rows == own[..., 0, None, None]) & (cols == own[..., 1, None, None])
    in_grid = (rows >= 0) & (rows < g.bev_h) & (cols >= 0) & (cols < g.bev_w)
    shape = centres.shape[:2] + (n * n,)
    cells = np.stack([rows.reshape(shape), cols.reshape(shape)], axis=-1)  # (N, T, K, 2)
    return cells, (inside & in_grid).reshape(shape)


def collisions(
    traj: np.ndarray,
    obstacles: Obstacles,
    cfg: CollisionConfig = CollisionConfig(),
    step_mask: np.ndarray | None = None,
    chunk: int = 16384,
) -> np.ndarray:
    """Per-step collision indicator `(N, T)` bool of the ego footprint along `traj` with the obstacles.

    `traj (N, T, 2)`: ego-frame waypoints of the trajectory point (ego pose). `step_mask (N, T)`:
    steps to test (others are False), e.g. the GT future mask when `traj` is the GT trajectory.
    """
    traj = np.asarray(traj, dtype=np.float64)
    N, T, _ = traj.shape
    out = np.zeros((N, T), dtype=bool)
    if len(obstacles) == 0 or N == 0:
        return out
    g = cfg.grid
    centres, yaws = _footprint_pose(traj, cfg, step_mask)  # (N, T, 2), (N, T)
    cells, valid = _footprint_cells(centres, yaws, cfg)  # (N, T, K, 2), (N, T, K)
    if step_mask is not None:
        valid &= np.asarray(step_mask, dtype=bool)[..., None]
    s, t = obstacles.sample, obstacles.step
    # Prefilter pairs (obstacle, footprint at its sample/step) by bounding circles: every cell
    # the footprint covers has its centre within r_ego of the footprint centre, every cell the box
    # covers within max(box radius, half cell diagonal) of the box centre.
    cell_half_diag = 0.5 * np.hypot(g.dx, g.dy)
    r_ego = 0.5 * np.hypot(cfg.ego_length, cfg.ego_width)
    r_box = np.maximum(0.5 * np.hypot(obstacles.lw[:, 0], obstacles.lw[:, 1]), cell_half_diag)  # (M,)
    d = np.hypot(*(obstacles.xy - centres[s, t]).T)  # (M,)
    cand = np.nonzero((d <= r_box + r_ego + 1e-6) & valid[s, t].any(-1))[0]
    if len(cand) == 0:
        return out
    box_cell = _cell_of(g, obstacles.xy)  # (M, 2) the cell holding each box centre
    for i in range(0, len(cand), chunk):
        p = cand[i : i + chunk]  # (P,)
        pc = cells[s[p], t[p]]  # (P, K, 2)
        pv = valid[s[p], t[p]]  # (P, K)
        px = g.x_range[0] + (pc[..., 0] + 0.5) * g.dx  # (P, K)
        py = g.y_range[0] + (pc[..., 1] + 0.5) * g.dy  # (P, K)
        hit = _inside(
            px, py, obstacles.xy[p, 0, None], obstacles.xy[p, 1, None], obstacles.yaw[p, None],
            obstacles.lw[p, 0, None], obstacles.lw[p, 1, None],
        )  # (P, K)
        hit |= (pc[..., 0] == box_cell[p, 0, None]) & (pc[..., 1] == box_cell[p, 1, None])
        pair_hit = (hit & pv).any(-1)  # (P,)
        out[s[p][pair_hit], t[p][pair_hit]] = True
    return out


# --------------------------------------------------------------------------- reference rasters


def _rect_grid(cx, cy, yaw, length, width, grid: BEVGrid) -> np.ndarray:
    """(H, W) bool: cells covered by one rectangle (same rule as `collisions`)."""
    xs, ys = grid.cell_centres()
    m = _inside(xs[:, None], ys[None, :], cx, cy, yaw, length, width)
    r, c = _cell_of(grid, np.array([cx, cy], dtype=np.float64))
    if 0 <= r < grid.bev_h and 0 <= c < grid.bev_w:
        m[r, c] = True
    return m


def occupancy_grid(obstacles: Obstacles, n_samples: int, n_steps: int = 6, cfg: CollisionConfig = CollisionConfig()):
    """Obstacle occupancy `(N, T, H, W)` bool on the collision grid (slow reference; small N only)."""
    g = cfg.grid
    occ = np.zeros((n_samples, n_steps, g.bev_h, g.bev_w), dtype=bool)
    for k in range(len(obstacles)):
        occ[obstacles.sample[k], obstacles.step[k]] |= _rect_grid(
            *obstacles.xy[k], obstacles.yaw[k], *obstacles.lw[k], g
        )
    return occ


def footprint_grid(traj: np.ndarray, cfg: CollisionConfig = CollisionConfig()) -> np.ndarray:
    """Ego footprint cells `(N, T, H, W)` bool along `traj` (slow reference; small N only)."""
    g = cfg.grid
    centres, yaws = _footprint_pose(traj, cfg)
    N, T = centres.shape[:2]
    out = np.zeros((N, T, g.bev_h, g.bev_w), dtype=bool)
    for i in range(N):
        for t in range(T):
            out[i, t] = _rect_grid(*centres[i, t], yaws[i, t], cfg.ego_length, cfg.ego_width, g)
    return out


# --------------------------------------------------------------------------- planning metrics


def l2_per_step(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance per waypoint, `(N, T)` metres."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(gt, dtype=np.float64)
    return np.hypot(d[..., 0], d[..., 1])


def aggregate_planning(
    l2: np.ndarray,
    col: np.ndarray,
    gt_mask: np.ndarray,
    protocol: str = "stp3",
    horizons_s=HORIZONS_S,
    dt: float = DT_S,
) -> dict:
    """Average per-step L2 `(N, T)` and collision indicators `(N, T)` into horizon values.

    `col` must already have the GT-colliding steps set to 0. Returns a dict with `L2` and
    `col` (percent) per horizon (`"1s"`, `"2s"`, `"3s"`, `"avg"`), per-step curves, and
    `n_samples`, `n_evaluated`, `n_excluded` (stp3: samples without a full future).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; one of {PROTOCOLS}")
    l2 = np.asarray(l2, dtype=np.float64)
    col = np.asarray(col, dtype=np.float64)
    mask = np.asarray(gt_mask, dtype=bool)
    N, T = l2.shape
    steps = [int(round(h / dt)) for h in horizons_s]
    if max(steps, default=0) > T:
        raise ValueError(f"horizon {max(horizons_s)} s needs {max(steps)} steps, trajectories have {T}")
    res: dict = {"protocol": protocol, "n_samples": int(N)}
    if protocol == "stp3":
        keep = mask.all(axis=1)
        res.update(n_evaluated=int(keep.sum()), n_excluded=int(N - keep.sum()))
        l2k, colk = l2[keep], col[keep]
        nanmean = (lambda a: float(a.mean())) if keep.any() else (lambda a: float("nan"))
        res["L2"] = {f"{h}s": nanmean(l2k[:, :k].mean(1)) for h, k in zip(horizons_s, steps)}
        res["col"] = {f"{h}s": 100.0 * nanmean(colk[:, :k].mean(1)) for h, k in zip(horizons_s, steps)}
        res["per_step"] = {
            "L2": [nanmean(l2k[:, t]) for t in range(T)],
            "col": [100.0 * nanmean(colk[:, t]) for t in range(T)],
        }
    else:
        l2m, colm = l2 * mask, col * mask  # masked steps contribute 0
        res.update(n_evaluated=int(N), n_excluded=0)
        den = max(N, 1)
        res["L2"] = {f"{h}s": float(l2m[:, k - 1].sum() / den) for h, k in zip(horizons_s, steps)}
        res["col"] = {f"{h}s": 100.0 * float(colm[:, k - 1].sum() / den) for h, k in zip(horizons_s, steps)}
        res["per_step"] = {
            "L2": [float(l2m[:, t].sum() / den) for t in range(T)],
            "col": [100.0 * float(colm[:, t].sum() / den) for t in range(T)],
        }
    for key in ("L2", "col"):
        vals = [res[key][f"{h}s"] for h in horizons_s]
        res[key]["avg"] = float(np.mean(vals))
    res["n_masked_steps"] = int((~mask).sum())
    return res


def planning_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    gt_mask: np.ndarray,
    obstacles: Obstacles,
    protocol: str = "stp3",
    cfg: CollisionConfig = CollisionConfig(),
) -> dict:
    """L2 and collision of predicted trajectories against GT, under a protocol.

    `pred, gt (N, T, 2)` ego-frame waypoints; `gt_mask (N, T)` GT validity; `obstacles` for the
    same sample order (`obstacles_from_agents`). Adds `n_gt_collision_steps` (steps not counted
    because the GT trajectory itself collides) and the raw per-sample arrays under `"_arrays"`.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    gt_mask = np.asarray(gt_mask, dtype=bool)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must both be (N, T, 2)")
    if not np.isfinite(pred).all():
        raise ValueError("predicted trajectories contain NaN or inf")
    gt = np.where(gt_mask[..., None], gt, pred)  # masked GT steps: L2 0, never tested for collision
    l2 = l2_per_step(pred, gt)  # (N, T)
    gt_col = collisions(gt, obstacles, cfg, step_mask=gt_mask)  # (N, T)
    pred_col = collisions(pred, obstacles, cfg)  # (N, T)
    return planning_from_arrays(l2, pred_col, gt_col, gt_mask, protocol)


def planning_from_arrays(l2, pred_col, gt_col, gt_mask, protocol: str = "stp3") -> dict:
    """Horizon values from per-step L2 and the predicted / GT collision indicators `(N, T)`.

    A step where the GT collides is not counted (`col = pred_col & ~gt_col`)."""
    gt_mask = np.asarray(gt_mask, dtype=bool)
    col = np.asarray(pred_col, bool) & ~np.asarray(gt_col, bool)
    res = aggregate_planning(l2, col, gt_mask, protocol)
    considered = gt_mask.all(1)[:, None] if protocol == "stp3" else gt_mask
    res["n_gt_collision_steps"] = int((gt_col & considered).sum())
    res["_arrays"] = {"l2": np.asarray(l2, np.float64), "pred_col": np.asarray(pred_col, bool),
                      "gt_col": np.asarray(gt_col, bool), "col": col}
    return res


# --------------------------------------------------------------------------- the scene-dependent split

# NAVSIM-style filtering (Dauner et al. 2024 drop the samples a constant-velocity agent already drives
# well): the samples whose GT 3 s future departs from constant velocity. docs/metrics.md, "Splits".
DEPARTS_SPEED_RANGE_MPS = 1.5  # the 6 step speeds span >= 1.5 m/s: it brakes, starts or stops (>= 0.5 m/s^2 over 3 s)
DEPARTS_TURN_DEG = 15.0  # or its heading at 3 s (`footprint_headings`) differs from now by >= 15 deg: it turns
SCENE_DEPENDENT = "scene-dependent"


def departs_from_constant_velocity(gt: np.ndarray, gt_mask: np.ndarray, dt: float = DT_S,
                                   speed_range: float = DEPARTS_SPEED_RANGE_MPS,
                                   turn_deg: float = DEPARTS_TURN_DEG) -> np.ndarray:
    """`(N,)` bool: the samples of the scene-dependent split. A sample belongs when its GT future is
    complete (`gt_mask` all set) and it departs from constant velocity within it: the speeds of its steps
    (|p_k - p_(k-1)| / dt, p_0 the origin) span at least `speed_range` m/s, or the planned heading at its
    last waypoint differs from the current one (the ego frame's x axis) by at least `turn_deg` degrees.
    Uses the GT alone, so every planner is measured on the same samples."""
    gt = np.asarray(gt, dtype=np.float64)
    full = np.asarray(gt_mask, dtype=bool).all(1)
    if gt.shape[0] == 0:
        return full
    p = np.concatenate([np.zeros_like(gt[:, :1]), gt], axis=1)
    v = np.hypot(*np.moveaxis(np.diff(p, axis=1), -1, 0)) / dt  # (N, T) step speeds
    turn = np.degrees(np.abs(footprint_headings(gt)[:, -1]))
    return full & ((v.max(1) - v.min(1) >= speed_range) | (turn >= turn_deg))


# --------------------------------------------------------------------------- perception


def bev_iou(pred: np.ndarray, gt: np.ndarray, classes=OCC_CLASSES) -> dict:
    """Per-class BEV occupancy IoU over the whole split: sum(pred & gt) / sum(pred | gt).

    `pred, gt (N, K, H, W)` bool. A class with an empty union gets NaN (not 0, not 1).
    """
    pred = np.asarray(pred, dtype=bool)
    gt = np.asarray(gt, dtype=bool)
    if pred.shape != gt.shape or pred.ndim != 4:
        raise ValueError(f"occupancy pred {pred.shape} and gt {gt.shape} must both be (N, K, H, W)")
    if len(classes) != pred.shape[1]:
        raise ValueError(f"{pred.shape[1]} occupancy channels but {len(classes)} class names")
    inter = (pred & gt).sum(axis=(0, 2, 3)).astype(np.float64)  # (K,)
    union = (pred | gt).sum(axis=(0, 2, 3)).astype(np.float64)  # (K,)
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
    out = {name: float(v) for name, v in zip(classes, iou)}
    finite = iou[np.isfinite(iou)]
    out["mean"] = float(finite.mean()) if len(finite) else float("nan")
    return out
