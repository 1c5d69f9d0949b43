"""`--protocol vad`: VAD's open-loop collision and L2 computation, reproduced as VAD's code does it.

VAD (`projects/mmdet3d_plugin/VAD/planner/metric_stp3.py`, `PlanningMetric`, called from
`VAD.compute_planner_metric_stp3`) is what published nuScenes planning numbers (VAD, VLP-VAD, and
many others) come from. It differs from our default rule (`vlp/eval/metrics.py`) in these ways, all
reproduced here:

* **Frame.** VAD's trajectories are LIDAR_TOP positions in the current lidar frame (x right,
  y forward); ours are rear-axle (ego pose) positions in the ego frame. A waypoint `p` moves to the
  lidar position `p + LIDAR_X * (cos h, sin h)`, with `h` the heading at that step from consecutive
  waypoints (`trajectory_headings`: the first from the origin, a step under 0.1 m keeps the previous
  heading), the same rule for prediction and GT, in float64; then to the lidar frame
  `(x_l, y_l) = (-y, x - LIDAR_X)`, and to float32 (VAD's tensors). L2 is measured between these
  lidar positions.
* **Two grids with truncation.** Obstacles are drawn with `cv2.fillPoly` at vertices rounded to
  integer pixels `(col, row) = round(((x_l, -y_l) + 50) / 0.5)`, i.e. on pixel *corners* at whole
  and half metres; the ego footprint (4.084 m x 1.85 m, centred 0.5 m ahead of the lidar,
  axis-aligned) is the set of pixels `skimage.draw.polygon` finds inside it on a grid whose origin
  is half a cell away (`bx = -49.75`), moved to each waypoint and *truncated* to int
  (`astype(np.int32)`), then clipped to the border (off-grid cells fold onto the edge). The result
  is 8 x 4 = 32 cells covering lidar x in [-1.0, 0.5] and y in [-1.5, 2.0] at the origin: the
  footprint reaches 0.5 m further left than right and its front 0.5 m is never tested.
* **Obstacle selection.** VAD keeps the GT boxes its test pipeline keeps: >= 1 lidar point
  (`num_lidar_pts > 0`, `use_valid_flag` off at test time), one of the 10 detection classes
  (`CustomObjectNameFilter`), centre strictly inside lidar x in (-15, 15), y in (-30, 30)
  (`CustomObjectRangeFilter`, `in_range_bev`). Of those, `get_birds_eye_view_label` draws the ones
  whose *category index* (the position of the category's name in nuScenes v1.0 `category.json`,
  `cat2idx` in VAD's converter) is in `human: 2..8` or `vehicle: 14..23`. Those lists are ST-P3's
  lidarseg indices, so in v1.0's category order they select wheelchair, stroller, personal
  mobility, police officer, construction worker, animal, car (2..8) and construction vehicle,
  ambulance, police car, trailer, barrier, traffic cone, pushable/pullable, debris, bicycle rack
  (14..22); after the detection-class filter: car, construction vehicle, trailer, police officer,
  construction worker, barrier, traffic cone. Adult and child pedestrians, trucks, buses,
  motorcycles and bicycles are never obstacles. Our synthetic `category.json` is alphabetical, so
  the index is looked up by *name* in `NUSCENES_V1_CATEGORIES` (never the file's own order).
  Obstacle corners are computed in float32 as VAD's are.

Everything else is as the default `stp3` protocol: a step where the GT trajectory collides is not
counted, horizons average their steps, only samples with a full 6-step future.

`cv2` and `skimage` are not dependencies: `fill_poly` re-implements OpenCV's `fillPoly` as
opencv-python 4.8.1 does it (`LINE_8`, shift 0: the polygon's edges drawn with the 8-connected
`Line`, plus scanlines over rows `[y_min, y_max)` from `round(x_left)` to `round(x_right)`, half up,
in 16-bit fixed point); it was checked pixel for pixel against `cv2.fillPoly` 4.8.1 on 20,000
random boxes through `obstacle_polygon` and 5,000 arbitrary integer quadrilaterals, with no
difference. Other OpenCV releases round the scanline ends differently (some `ceil` / `floor`),
which moves single edge pixels. `footprint_cells` re-implements `skimage.draw.polygon` (pixel
centres inside by the crossing rule; it gives the 32 cells VAD's own comment states). OpenCV's
clipping of edges that leave the image is not reproduced: a box needs a vertex beyond +-50 m for it
to matter, which VAD's +-15 / +-30 m window excludes for boxes under 40 m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.labels import DETECTION_CLASSES
from vlp.core.contracts import EGO_AHEAD_OF_LIDAR_M, EGO_LENGTH_M, EGO_WIDTH_M, LIDAR_X_M
from vlp.eval.metrics import trajectory_headings

# nuScenes v1.0 (trainval / mini / test) `category.json`, in file order: VAD's category index is a
# position in this list (`cat2idx[name] = idx` over `nusc.category`).
NUSCENES_V1_CATEGORIES = (
    "human.pedestrian.adult",  # 0
    "human.pedestrian.child",  # 1
    "human.pedestrian.wheelchair",  # 2
    "human.pedestrian.stroller",  # 3
    "human.pedestrian.personal_mobility",  # 4
    "human.pedestrian.police_officer",  # 5
    "human.pedestrian.construction_worker",  # 6
    "animal",  # 7
    "vehicle.car",  # 8
    "vehicle.motorcycle",  # 9
    "vehicle.bicycle",  # 10
    "vehicle.bus.bendy",  # 11
    "vehicle.bus.rigid",  # 12
    "vehicle.truck",  # 13
    "vehicle.construction",  # 14
    "vehicle.emergency.ambulance",  # 15
    "vehicle.emergency.police",  # 16
    "vehicle.trailer",  # 17
    "movable_object.barrier",  # 18
    "movable_object.trafficcone",  # 19
    "movable_object.pushable_pullable",  # 20
    "movable_object.debris",  # 21
    "static_object.bicycle_rack",  # 22
)
VAD_CATEGORY_INDEX = {"human": tuple(range(2, 9)), "vehicle": tuple(range(14, 24))}  # PlanningMetric.category_index


@dataclass(frozen=True)
class VADConfig:
    lidar_x: float = LIDAR_X_M  # m, LIDAR_TOP ahead of the rear axle (nuScenes' calibration; the synth rig's)
    ego_length: float = EGO_LENGTH_M  # m (PlanningMetric.H)
    ego_width: float = EGO_WIDTH_M  # m (PlanningMetric.W)
    ego_front: float = EGO_AHEAD_OF_LIDAR_M  # m, footprint centre ahead of the lidar
    bound: float = 50.0  # X_BOUND = Y_BOUND = [-50, 50, 0.5]
    res: float = 0.5
    window: tuple = (-15.0, -30.0, 15.0, 30.0)  # point_cloud_range [x_min, y_min, x_max, y_max], lidar frame
    min_heading_step: float = 0.1  # m; trajectory_headings: a shorter step keeps the previous heading

    @property
    def cells(self) -> int:
        return int(round(2 * self.bound / self.res))  # 200


def vad_category_index(categories) -> np.ndarray:
    """VAD's `cat2idx` of each category name (its position in nuScenes v1.0 `category.json`), -1 if absent."""
    index = {n: i for i, n in enumerate(NUSCENES_V1_CATEGORIES)}
    return np.array([index.get(str(c), -1) for c in categories], dtype=np.int64)


def vad_obstacle_rows(agents: dict, cfg: VADConfig = VADConfig()) -> np.ndarray:
    """Boolean mask over agents rows: the boxes VAD's test pipeline keeps *and* its metric draws.

    `agents`: mapping of arrays with `category, label, num_lidar_pts, x, y` (ego frame)."""
    idx = vad_category_index(agents["category"])
    selected = np.isin(idx, VAD_CATEGORY_INDEX["human"] + VAD_CATEGORY_INDEX["vehicle"])
    labels = np.asarray(agents["label"], dtype=object)
    detection = np.array([str(lab) in DETECTION_CLASSES for lab in labels], dtype=bool)
    lidar_pts = np.asarray(agents["num_lidar_pts"]) > 0
    xl, yl = ego_to_lidar(np.stack([np.asarray(agents["x"], np.float64), np.asarray(agents["y"], np.float64)], -1),
                          cfg.lidar_x).T.astype(np.float32)
    x0, y0, x1, y1 = np.asarray(cfg.window, dtype=np.float32)
    in_window = (xl > x0) & (yl > y0) & (xl < x1) & (yl < y1)  # mmdet3d in_range_bev: strict
    return selected & detection & lidar_pts & in_window


# --------------------------------------------------------------------------- frames


def ego_to_lidar(xy: np.ndarray, lidar_x: float) -> np.ndarray:
    """Ego-frame points `(..., 2)` (x forward, y left) -> the current lidar frame (x right, y forward)."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([-xy[..., 1], xy[..., 0] - lidar_x], axis=-1)


def lidar_positions(traj: np.ndarray, cfg: VADConfig = VADConfig()) -> np.ndarray:
    """Rear-axle waypoints `(N, T, 2)` (ego frame) -> LIDAR_TOP positions in the lidar frame, float32.

    The lidar sits `lidar_x` ahead of the rear axle along the heading at each step, the heading from
    consecutive waypoints (float64), the same rule for prediction and GT."""
    traj = np.asarray(traj, dtype=np.float64)
    h = trajectory_headings(traj, cfg.min_heading_step)  # (N, T)
    lidar_ego = traj + cfg.lidar_x * np.stack([np.cos(h), np.sin(h)], axis=-1)  # (N, T, 2)
    return ego_to_lidar(lidar_ego, cfg.lidar_x).astype(np.float32)


# --------------------------------------------------------------------------- footprint (skimage.draw.polygon)


def _point_in_polygon(x, y, xp, yp) -> np.ndarray:
    """skimage's crossing-number test (`_shared/geometry.pyx: point_in_polygon`), vectorised over points."""
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    j = len(xp) - 1
    for i in range(len(xp)):
        spans = ((yp[i] <= y) & (y < yp[j])) | ((yp[j] <= y) & (y < yp[i]))
        with np.errstate(divide="ignore", invalid="ignore"):
            cross = x < (xp[j] - xp[i]) * (y - yp[i]) / (yp[j] - yp[i]) + xp[i]
        inside ^= spans & cross
        j = i
    return inside


def footprint_offsets(cfg: VADConfig = VADConfig()) -> np.ndarray:
    """`rc (K, 2)` int: VAD's footprint pixels (`evaluate_single_coll`'s `polygon(pts[:, 1], pts[:, 0])`)."""
    H, W = cfg.ego_length, cfg.ego_width
    pts = np.array([[-H / 2.0 + cfg.ego_front, W / 2.0], [H / 2.0 + cfg.ego_front, W / 2.0],
                    [H / 2.0 + cfg.ego_front, -W / 2.0], [-H / 2.0 + cfg.ego_front, -W / 2.0]])
    bx = np.float32(-cfg.bound + cfg.res / 2.0)  # gen_dx_bx: a torch float32 tensor
    pts = (pts - bx) / np.float32(cfg.res)
    pts[:, [0, 1]] = pts[:, [1, 0]]
    r, c = pts[:, 1], pts[:, 0]
    rows = np.arange(int(max(0, r.min())), int(np.ceil(r.max())) + 1)
    cols = np.arange(int(max(0, c.min())), int(np.ceil(c.max())) + 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    keep = _point_in_polygon(cc.astype(np.float64), rr.astype(np.float64), c, r)
    return np.stack([rr[keep], cc[keep]], axis=-1)


def footprint_cells(traj_lidar: np.ndarray, cfg: VADConfig = VADConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Grid rows and cols `(N, T, K)` of VAD's footprint at lidar-frame waypoints (float32), truncated and clipped."""
    rc = footprint_offsets(cfg)  # (K, 2)
    t = np.asarray(traj_lidar, dtype=np.float32)[..., None, ::-1] / np.float32(cfg.res)  # (N, T, 1, 2): (y, x)
    t = t.astype(np.float64) + rc  # (N, T, K, 2): numpy float32 + int64 -> float64, as in VAD
    n = cfg.cells
    r = np.clip((n - t[..., 0]).astype(np.int32), 0, n - 1)
    c = np.clip(t[..., 1].astype(np.int32), 0, n - 1)
    return r, c


# --------------------------------------------------------------------------- obstacles (cv2.fillPoly)

_XY_SHIFT = 16
_XY_ONE = 1 << _XY_SHIFT


def line8(p0, p1) -> list[tuple[int, int]]:
    """Pixels `(x, y)` of OpenCV's `Line` (LineIterator, 8-connected, left to right)."""
    (x0, y0), (x1, y1) = p0, p1
    if x1 < x0:  # leftToRight: start at the left end
        x0, y0, x1, y1 = x1, y1, x0, y0
    dx, dy = x1 - x0, y1 - y0
    sy = -1 if dy < 0 else 1
    dy = abs(dy)
    if dy > dx:  # y is the major axis
        major, minor, major_step, minor_step = dy, dx, (0, sy), (1, 0)
    else:
        major, minor, major_step, minor_step = dx, dy, (1, 0), (0, sy)
    err = major - 2 * minor
    x, y, out = x0, y0, []
    for _ in range(major + 1):
        out.append((x, y))
        step_minor = err < 0
        err += -2 * minor + (2 * major if step_minor else 0)
        x += major_step[0] + (minor_step[0] if step_minor else 0)
        y += major_step[1] + (minor_step[1] if step_minor else 0)
    return out


def _cdiv(a: int, b: int) -> int:
    """C integer division (truncates toward zero)."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b > 0) else -q


def fill_poly(pts, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and cols of the pixels `cv2.fillPoly(img, [pts], 1)` sets (`pts (K, 2)` int `(x, y)`)."""
    pts = [(int(x), int(y)) for x, y in np.asarray(pts)]
    pix = set()
    edges = []
    p0 = pts[-1]
    for p1 in pts:
        pix.update(line8(p0, p1))
        if p0[1] != p1[1]:
            a, b = (p0, p1) if p0[1] < p1[1] else (p1, p0)
            dxf = _cdiv((p1[0] - p0[0]) << _XY_SHIFT, p1[1] - p0[1])
            edges.append((a[1], b[1], a[0] << _XY_SHIFT, dxf))  # y0, y1, x at y0 (fixed point), dx per row
        p0 = p1
    if len(edges) >= 2:
        y_min = min(e[0] for e in edges)
        y_max = min(max(e[1] for e in edges), height)
        for y in range(max(y_min, 0), y_max):
            xs = sorted(x + (y - y0) * d for y0, y1, x, d in edges if y0 <= y < y1)
            for xl, xr in zip(xs[0::2], xs[1::2]):
                x1, x2 = (xl + (_XY_ONE >> 1)) >> _XY_SHIFT, (xr + (_XY_ONE >> 1)) >> _XY_SHIFT
                pix.update((x, y) for x in range(max(x1, 0), min(x2, width - 1) + 1))
    if not pix:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    xy = np.array(sorted(pix), dtype=np.int64)
    ok = (xy[:, 0] >= 0) & (xy[:, 0] < width) & (xy[:, 1] >= 0) & (xy[:, 1] < height)
    return xy[ok, 1], xy[ok, 0]


def obstacle_polygon(x, y, yaw, length, width, cfg: VADConfig = VADConfig()) -> np.ndarray:
    """`_get_poly_region_in_image`: the box's 4 corners as integer `(col, row)` pixels, float32 as VAD."""
    x, y, yaw, length, width = (np.float32(v) for v in (x, y, yaw, length, width))
    trans = np.array([[x, y]]).T
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    corner = np.array([[length / 2, -length / 2, -length / 2, length / 2],
                       [width / 2, width / 2, -width / 2, -width / 2]])  # (2, 4)
    corner_lidar = np.matmul(rot, corner) + trans  # float32
    lidar2cv = np.array([[1, 0], [0, -1]])
    start = np.full((2, 1), -cfg.bound + cfg.res / 2.0, dtype=np.float32)
    res = np.full((2, 1), cfg.res, dtype=np.float32)
    cv = ((np.matmul(lidar2cv, corner_lidar) - start + res / 2.0).T / res[:, 0])
    return np.round(cv).astype(np.int32)


# --------------------------------------------------------------------------- collisions


def vad_collisions(pred_lidar: np.ndarray, gt_lidar: np.ndarray, obstacles: dict,
                   cfg: VADConfig = VADConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Per-step collision `(N, T)` of the predicted and of the GT lidar-frame trajectories.

    `obstacles`: `sample, step (M,) int, xy (M, 2) lidar frame, yaw (M,) lidar frame, lw (M, 2)` for
    the VAD-selected boxes at their valid future steps. Exactly `evaluate_single_coll` on the
    occupancy `get_birds_eye_view_label` draws; a box is only drawn where it can reach a footprint
    cell of that (sample, step), which changes no answer."""
    n = cfg.cells
    pr, pc = footprint_cells(pred_lidar, cfg)  # (N, T, K)
    gr, gc = footprint_cells(gt_lidar, cfg)
    N, T = pr.shape[:2]
    pred_col = np.zeros((N, T), dtype=bool)
    gt_col = np.zeros((N, T), dtype=bool)
    if len(obstacles["sample"]) == 0:
        return pred_col, gt_col
    # pixel of each box centre and a radius (pixels) that holds every pixel its polygon can set
    s, t = np.asarray(obstacles["sample"]), np.asarray(obstacles["step"])
    xy, yaw, lw = (np.asarray(obstacles[k], dtype=np.float64) for k in ("xy", "yaw", "lw"))
    ccol = (xy[:, 0] + cfg.bound) / cfg.res
    crow = (cfg.bound - xy[:, 1]) / cfg.res
    rad = 0.5 * np.hypot(lw[:, 0], lw[:, 1]) / cfg.res + 2.0
    for k in range(len(s)):
        i, st = s[k], t[k]
        near = []
        for r, c, out in ((pr, pc, pred_col), (gr, gc, gt_col)):
            d = np.max(np.abs(np.stack([r[i, st] - crow[k], c[i, st] - ccol[k]])), axis=0)
            if not out[i, st] and (d <= rad[k]).any():
                near.append((r, c, out))
        if not near:
            continue
        poly = obstacle_polygon(xy[k, 0], xy[k, 1], yaw[k], lw[k, 0], lw[k, 1], cfg)
        rows, cols = fill_poly(poly, n, n)
        occ = set(zip(rows.tolist(), cols.tolist()))
        for r, c, out in near:
            if any((a, b) in occ for a, b in zip(r[i, st].tolist(), c[i, st].tolist())):
                out[i, st] = True
    return pred_col, gt_col


def vad_obstacles(agents: dict, sample_tokens, cfg: VADConfig = VADConfig(), n_steps: int = 6) -> dict:
    """The VAD-selected boxes of the given samples at their valid future steps, in the lidar frame.

    `agents`: mapping of arrays with `sample_token, category, label, num_lidar_pts, x, y, l, w,
    fut_traj (A, 6, 2), fut_yaw (A, 6), fut_mask (A, 6)` (ego frame)."""
    index = {tok: i for i, tok in enumerate(sample_tokens)}
    sidx = np.array([index.get(str(tok), -1) for tok in agents["sample_token"]], dtype=np.int64)
    keep = (sidx >= 0) & vad_obstacle_rows(agents, cfg)
    rows = np.flatnonzero(keep)
    fut = np.asarray(agents["fut_traj"], dtype=np.float64).reshape(-1, n_steps, 2)[rows]
    fyaw = np.asarray(agents["fut_yaw"], dtype=np.float64).reshape(-1, n_steps)[rows]
    mask = np.asarray(agents["fut_mask"], dtype=bool).reshape(-1, n_steps)[rows]
    mask &= np.isfinite(fut).all(-1) & np.isfinite(fyaw)
    a, t = np.nonzero(mask)
    lw = np.stack([np.asarray(agents["l"], np.float64), np.asarray(agents["w"], np.float64)], -1)[rows]
    return {
        "sample": sidx[rows][a], "step": t,
        "xy": ego_to_lidar(fut[a, t], cfg.lidar_x).astype(np.float32),
        "yaw": (fyaw[a, t] + np.pi / 2).astype(np.float32),  # ego heading -> lidar heading (+90 deg)
        "lw": lw[a].astype(np.float32),
    }


def vad_planning_arrays(pred: np.ndarray, gt: np.ndarray, gt_mask: np.ndarray, agents: dict, sample_tokens,
                        cfg: VADConfig = VADConfig()) -> dict:
    """Per-step L2 on lidar positions and VAD's collision indicators, `(N, T)` each (what `planning_metrics` needs)."""
    gt = np.where(np.asarray(gt_mask, bool)[..., None], gt, pred)  # masked GT steps: L2 0 (sample excluded anyway)
    pl, gl = lidar_positions(pred, cfg), lidar_positions(gt, cfg)  # (N, T, 2) float32
    d = pl.astype(np.float64) - gl.astype(np.float64)
    l2 = np.hypot(d[..., 0], d[..., 1])
    obs = vad_obstacles(agents, sample_tokens, cfg)
    pred_col, gt_col = vad_collisions(pl, gl, obs, cfg)
    gt_col &= np.asarray(gt_mask, bool)
    return {"l2": l2, "pred_col": pred_col, "gt_col": gt_col, "col": pred_col & ~gt_col,
            "n_obstacle_box_steps": len(obs["sample"])}
