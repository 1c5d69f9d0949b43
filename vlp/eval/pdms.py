"""NAVSIM v1.1's PDM score (non-reactive pseudo-simulation) on any nuScenes-format dataroot: pure numpy.

Per sample (docs/metrics.md, "PDM score"):

1. The plan (W waypoints at 2 Hz in the ego frame: 6 = 3 s, 8 = 4 s) is interpolated to 10 Hz poses
   (x, y and the heading of travel), prefixed by the ego's current pose, and tracked from the ego's
   current state (speed, acceleration, yaw rate from `samples.ego_status`) by NAVSIM's batch LQR
   tracker on its kinematic bicycle model (`BatchLQRTracker`, `BatchKinematicBicycleModel`; ported).
2. The other objects replay their logged futures (`agents.fut_traj / fut_yaw / fut_mask`, 2 Hz,
   interpolated to 10 Hz, held at constant velocity for up to 1 s past their last keyframe, or to the
   end of the TTC window where they are logged to the end of the horizon).
3. The tracked states are scored as NAVSIM's `PDMScorer` does: NC (at-fault collision 0 with a
   vehicle / pedestrian / cyclist, 0.5 with a static object), DAC (every footprint corner inside the
   map's drivable area at every step), TTC (ego box projected 0, 0.3, 0.6, 0.9 s ahead at constant
   velocity against the objects at those times), C (nuPlan's comfort bounds over the tracked states),
   EP (progress of the box centre along the route centreline, over the larger of the planner's and
   the reference planner's, each multiplied by its NC x DAC; 1 when that larger progress is < 5 m).
   PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12.
4. The reference planner (PDM-Closed-like) drives the route centreline (the lanes of the map that
   the GT future runs along, continued through the lane graph) with IDM at 5 target speeds (0.2 ..
   1.0 x 15 m/s: PDM-Closed's fallback when the map has no speed limit) on 3 lateral offsets
   (-1, 0, 1 m); its 15 proposals are tracked and scored the same way and the best one is kept.

NAVSIM sources (autonomousvision/navsim, tag v1.1): `navsim/evaluate/pdm_score.py`,
`navsim/planning/simulation/planner/pdm_planner/scoring/{pdm_scorer,pdm_scorer_utils,pdm_comfort_metrics}.py`,
`.../simulation/{batch_lqr,batch_lqr_utils,batch_kinematic_bicycle}.py`, `.../proposal/batch_idm_policy.py`,
`navsim/planning/metric_caching/metric_cache_processor.py` (PDM-Closed's parameters).
"""
from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from data.nuscenes import load_map
from data.tables import read_manifest
from vlp.core.contracts import EGO_CENTRE_X_M, EGO_LENGTH_M, EGO_WIDTH_M
from vlp.core.errors import VLPError
from vlp.eval.baselines import const_velocity
from vlp.eval.choices import PDMS_BASELINES
from vlp.eval.metrics import gt_futures_of, table_column
from vlp.eval.report import align_columns

# state array columns (NAVSIM's StateIndex)
X, Y, H, VX, VY, AX, AY, STEER, STEER_RATE, W, WDOT = range(11)
N_STATE = 11
KEYFRAME_DT = 0.5  # s between waypoints
SUBSCORES = ("nc", "dac", "ttc", "ep", "c")


@dataclass(frozen=True)
class PDMSConfig:
    dt: float = 0.1  # s, simulation step (10 Hz)
    # the ego: nuScenes' Renault Zoe (the footprint of every other metric), rear-axle reference
    ego_length: float = EGO_LENGTH_M
    ego_width: float = EGO_WIDTH_M
    ego_centre_x: float = EGO_CENTRE_X_M  # box centre ahead of the rear axle
    wheel_base: float = 2.588  # m, Renault Zoe
    # LQR tracker (NAVSIM's BatchLQRTracker defaults)
    q_lon: float = 10.0
    r_lon: float = 1.0
    q_lat: tuple = (1.0, 10.0, 0.0)
    r_lat: float = 1.0
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    stopping_gain: float = 0.5
    stopping_velocity: float = 0.2
    # bicycle model
    max_steering: float = np.pi / 3
    accel_time_constant: float = 0.2
    steering_time_constant: float = 0.05
    # scorer (PDMScorerConfig / pdm_scorer_utils)
    weights: tuple = (5.0, 5.0, 2.0)  # TTC, EP, C
    progress_threshold: float = 5.0  # m
    ttc_steps: tuple = (0, 3, 6, 9)  # 10 Hz steps the ego box is projected ahead (0 .. 0.9 s)
    ttc_stopped_speed: float = 5e-3  # m/s: a stopped ego has no TTC infraction
    collision_stopped_speed: float = 5e-2  # m/s: stopped ego / stopped track
    ahead_deg: float = 30.0  # nuPlan is_agent_ahead
    behind_deg: float = 150.0  # nuPlan is_agent_behind
    # objects
    agent_radius: float = 80.0  # m: objects farther from the ego are ignored
    extrapolate_s: float = 1.0  # s an object is held at constant velocity past its last keyframe
    # reference planner (PDM-Closed in NAVSIM's metric cache)
    speed_limit: float = 15.0  # m/s (PDM-Closed's fallback_target_velocity; nuScenes maps have no limits)
    speed_fractions: tuple = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets: tuple = (-1.0, 0.0, 1.0)
    idm_accel_max: float = 1.5
    idm_decel_max: float = 3.0
    idm_headway: float = 1.5
    idm_min_gap: float = 1.0
    idm_exponent: float = 10.0
    # route centreline
    route_back: float = 10.0  # m of centreline behind the ego
    route_ahead: float = 100.0  # m ahead
    route_step: float = 1.0  # m between centreline points
    snap_radius: float = 3.0  # m: a GT point snaps to a lane centreline this close with a compatible heading
    lane_step: float = 0.5  # m, discretisation of the map's arcline paths
    drivable_layers: tuple = ("drivable_area", "road_segment", "road_block", "lane", "lane_connector", "carpark_area")


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------- the plan at 10 Hz


def plan_headings(traj: np.ndarray, min_step: float = 0.1) -> np.ndarray:
    """Headings `(N, W)` of waypoints `(N, W, 2)` (from the origin): the direction from the previous to the
    next waypoint (the last: from the previous); a step shorter than `min_step` keeps the previous heading."""
    traj = np.asarray(traj, np.float64)
    n, w, _ = traj.shape
    pts = np.concatenate([np.zeros((n, 1, 2)), traj], axis=1)  # (N, W+1, 2)
    nxt = np.concatenate([pts[:, 2:], pts[:, -1:]], axis=1)  # (N, W, 2)
    d = nxt - pts[:, :-1]
    out = np.zeros((n, w))
    prev = np.zeros(n)
    for i in range(w):
        ok = np.hypot(d[:, i, 0], d[:, i, 1]) >= min_step
        prev = np.where(ok, np.arctan2(d[:, i, 1], d[:, i, 0]), prev)
        out[:, i] = prev
    return out


def plan_poses(traj: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """`(N, W, 2)` waypoints at 2 Hz -> `(N, 5W + 1, 3)` poses at 10 Hz from the ego's current pose (0, 0, 0),
    linear in x, y and (unwrapped) heading, as nuPlan's InterpolatedTrajectory."""
    traj = np.asarray(traj, np.float64)
    n, w, _ = traj.shape
    head = plan_headings(traj)
    key = np.concatenate([np.zeros((n, 1, 3)), np.concatenate([traj, head[..., None]], axis=-1)], axis=1)
    key[..., 2] = np.unwrap(key[..., 2], axis=1)
    tk = KEYFRAME_DT * np.arange(w + 1)
    t = dt * np.arange(int(round(w * KEYFRAME_DT / dt)) + 1)
    i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, w - 1)
    f = ((t - tk[i]) / KEYFRAME_DT)[None, :, None]
    return key[:, i] * (1 - f) + key[:, i + 1] * f


# --------------------------------------------------------------------------- LQR tracker + bicycle model


def _profiles(poses: np.ndarray, dt: float, jerk_penalty: float, curvature_rate_penalty: float):
    """Velocity and curvature profiles `(B, P-1)` fitted to poses `(B, P, 3)` by regularised least squares
    (batch_lqr_utils.get_velocity_curvature_profiles_with_derivatives_from_poses)."""
    d = np.diff(poses, axis=1)
    xy, dh = d[..., :2], _wrap(d[..., 2])
    head = poses[:, :-1, 2]
    b, m = dh.shape
    y = xy.reshape(b, -1)
    col = np.zeros((b, 2 * m))
    col[:, 0::2], col[:, 1::2] = np.cos(head), np.sin(head)
    A = np.repeat(col[..., None] * dt ** 2, m, axis=2)
    A[..., 0] = col * dt
    upper = np.repeat(np.triu(np.ones((m, m), bool), k=1), 2, axis=0)
    A[:, upper] = 0.0
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] += np.eye(m - 2)
    band[:, :-1] -= np.eye(m - 2)
    R = np.concatenate([np.zeros((m - 2, 1)), band], axis=1)
    At = A.transpose(0, 2, 1)
    x = np.linalg.solve(At @ A + jerk_penalty * (R.T @ R)[None], (At @ y[..., None]))[..., 0]
    vel = x[:, :1] + np.pad(np.cumsum(x[:, 1:] * dt, axis=1), ((0, 0), (1, 0)))  # (B, M)
    A = np.repeat(np.tri(m)[None], b, axis=0)
    A[:, :, 0] = vel * dt
    A[:, 1:, 1:] *= (vel * dt ** 2)[:, 1:, None]
    Q = curvature_rate_penalty * np.eye(m)
    Q[0, 0] = 1e-10
    At = A.transpose(0, 2, 1)
    x = np.linalg.solve(At @ A + Q[None], At @ dh[..., None])[..., 0]
    curv = x[:, :1] + np.pad(np.cumsum(x[:, 1:] * dt, axis=1), ((0, 0), (1, 0)))
    return vel, curv


def initial_states(speed, accel_x, accel_y, yaw_rate, cfg: PDMSConfig = PDMSConfig()) -> np.ndarray:
    """`(N, 11)` ego states at the origin of the ego frame from its current speed, accelerations and yaw rate."""
    speed = np.asarray(speed, np.float64)
    st = np.zeros((len(speed), N_STATE))
    st[:, VX], st[:, AX], st[:, AY], st[:, W] = speed, accel_x, accel_y, yaw_rate
    moving = speed > 0.5
    st[:, STEER] = np.where(moving, np.arctan(np.asarray(yaw_rate) * cfg.wheel_base / np.where(moving, speed, 1.0)), 0.0)
    st[:, STEER] = np.clip(st[:, STEER], -cfg.max_steering, cfg.max_steering)
    return st


def track(poses: np.ndarray, init: np.ndarray, cfg: PDMSConfig = PDMSConfig()) -> np.ndarray:
    """Track poses `(B, P, 3)` (index 0: the current pose) from states `init (B, 11)` with NAVSIM's batch LQR
    on its kinematic bicycle model; -> states `(B, P, 11)`. AY holds the kinematic lateral acceleration
    v * yaw rate (NAVSIM's bicycle model leaves it 0; docs/metrics.md)."""
    poses = np.asarray(poses, np.float64)
    b, p, _ = poses.shape
    dt, nh = cfg.dt, cfg.tracking_horizon
    vel, curv = _profiles(poses, dt, cfg.jerk_penalty, cfg.curvature_rate_penalty)
    nv = vel.shape[1]
    q = np.diag(cfg.q_lat)
    out = np.zeros((b, p, N_STATE))
    out[:, 0] = init
    st = init.copy()
    st[:, AY] = 0.0
    for i in range(p - 1):
        ref = poses[:, i]
        ex, ey = st[:, X] - ref[:, 0], st[:, Y] - ref[:, 1]
        lat = np.stack([-ex * np.sin(ref[:, 2]) + ey * np.cos(ref[:, 2]), _wrap(st[:, H] - ref[:, 2]), st[:, STEER]], -1)
        v = st[:, VX]
        ri = min(i + nh, nv - 1)
        v_ref = vel[:, ri]
        kp = np.empty((b, nh))
        n_ref = ri - i
        kp[:, :n_ref] = curv[:, i:ri]
        kp[:, n_ref:] = curv[:, ri, None]
        stop = (v_ref <= cfg.stopping_velocity) & (v <= cfg.stopping_velocity)
        bl = nh * dt
        acc_lqr = -1.0 / (bl * cfg.q_lon * bl + cfg.r_lon) * bl * cfg.q_lon * (v - v_ref)
        acc = np.where(stop, -cfg.stopping_gain * (v - v_ref), acc_lqr)
        vp = v[:, None] + np.pad(np.cumsum(np.repeat(acc[:, None] * dt, nh, axis=1), axis=1), ((0, 0), (1, 0)))[:, :nh]
        A = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
        Bm = np.zeros((b, 3))
        g = np.zeros((b, 3))
        for k in range(nh):
            S = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
            S[:, 0, 1] = vp[:, k] * dt
            S[:, 1, 2] = vp[:, k] * dt / cfg.wheel_base
            aff = np.zeros((b, 3))
            aff[:, 1] = -vp[:, k] * kp[:, k] * dt
            A = S @ A
            Bm = np.einsum("bij,bj->bi", S, Bm)
            Bm[:, 2] += dt
            g = np.einsum("bij,bj->bi", S, g) + aff
        err = np.einsum("bij,bj->bi", A, lat) + g
        err[:, 1:] = np.arctan2(np.sin(err[:, 1:]), np.cos(err[:, 1:]))
        btq = Bm @ q  # (b, 3)
        sr = -(btq * err).sum(1) / ((btq * Bm).sum(1) + cfg.r_lat)
        sr = np.where(stop, 0.0, sr)
        st = _propagate(st, acc, sr, cfg)
        out[:, i + 1] = st
    out[:, 1:, AY] = out[:, 1:, VX] * out[:, 1:, W]
    return out


def _propagate(st: np.ndarray, accel_cmd, steer_rate_cmd, cfg: PDMSConfig) -> np.ndarray:
    """One step of NAVSIM's BatchKinematicBicycleModel (first-order delays on acceleration and steering)."""
    dt = cfg.dt
    a = st[:, AX] + dt / (dt + cfg.accel_time_constant) * (accel_cmd - st[:, AX])
    ideal_steer = dt * steer_rate_cmd + st[:, STEER]
    steer = st[:, STEER] + dt / (dt + cfg.steering_time_constant) * (ideal_steer - st[:, STEER])
    sr = (steer - st[:, STEER]) / dt
    v = st[:, VX]
    out = st.copy()
    out[:, X] = st[:, X] + dt * v * np.cos(st[:, H])
    out[:, Y] = st[:, Y] + dt * v * np.sin(st[:, H])
    out[:, H] = _wrap(st[:, H] + dt * v * np.tan(st[:, STEER]) / cfg.wheel_base)
    out[:, VX] = v + dt * a
    out[:, VY] = 0.0
    out[:, STEER] = np.clip(st[:, STEER] + dt * sr, -cfg.max_steering, cfg.max_steering)
    out[:, W] = out[:, VX] * np.tan(out[:, STEER]) / cfg.wheel_base
    out[:, AX], out[:, AY] = a, 0.0
    out[:, WDOT] = (out[:, W] - st[:, W]) / dt
    out[:, STEER_RATE] = sr
    return out


# --------------------------------------------------------------------------- comfort (pdm_comfort_metrics.py)

COMFORT_BOUNDS = {  # nuPlan's ego_is_comfortable, as NAVSIM v1.1 copies it
    "lon_accel": (-4.05, 2.40),  # m/s^2
    "lat_accel": (-4.89, 4.89),  # m/s^2
    "jerk": (-8.37, 8.37),  # m/s^3 (magnitude of the acceleration vector, differentiated)
    "lon_jerk": (-4.13, 4.13),  # m/s^3
    "yaw_accel": (-1.93, 1.93),  # rad/s^2
    "yaw_rate": (-0.95, 0.95),  # rad/s
}


@functools.lru_cache(maxsize=64)
def _savgol_operator(p: int, window: int, poly: int, deriv: int, dt: float) -> np.ndarray:
    """scipy's `savgol_filter` (mode "interp") along a length-`p` axis as the `(p, p)` matrix it applies
    (the filter is linear: its response to the unit impulses)."""
    from scipy.signal import savgol_filter

    return savgol_filter(np.eye(p), window_length=window, polyorder=poly, deriv=deriv, delta=dt, axis=0)


def comfort_values(states: np.ndarray, dt: float = 0.1) -> dict:
    """The six filtered comfort signals `(B, P)` exactly as NAVSIM computes them (Savitzky-Golay windows
    included: accelerations over the whole horizon, the acceleration fed to jerk over 8 steps, yaw
    derivatives over 5 steps: nuPlan passes no window to them)."""
    p = states.shape[1]

    def acc(sig, window):
        return np.round(sig @ _savgol_operator(p, min(window, p), 2, 0, dt).T, 8)

    def deriv(sig, window, poly, order):
        return sig @ _savgol_operator(p, min(window, p), poly, order, dt).T

    mag = np.hypot(states[..., AX], states[..., AY])
    head = np.unwrap(states[..., H], axis=-1)
    return {
        "lon_accel": acc(states[..., AX], p),
        "lat_accel": acc(states[..., AY], p),
        "jerk": np.round(deriv(acc(mag, 8), p, 2, 1), 8),
        "lon_jerk": np.round(deriv(acc(states[..., AX], 8), p, 2, 1), 8),
        "yaw_accel": np.round(deriv(head, 5, 3, 2), 8),
        "yaw_rate": np.round(deriv(head, 5, 2, 1), 8),
    }


def comfort(states: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """`(B,)` bool: every comfort signal strictly inside its bounds at every step (nuPlan's `_within_bound`)."""
    vals = comfort_values(states, dt)
    ok = np.ones(states.shape[0], bool)
    for k, (lo, hi) in COMFORT_BOUNDS.items():
        ok &= ((vals[k] > lo) & (vals[k] < hi)).all(-1)
    return ok


# --------------------------------------------------------------------------- the map


def arcline_points(arcs: list, step: float) -> np.ndarray:
    """A lane's arcline paths (map expansion `arcline_path_3`, devkit `discretize_lane`) -> `(K, 3)` x, y, yaw."""
    out = []
    for arc in arcs:
        x, y, h = (float(v) for v in arc["start_pose"])
        r = float(arc.get("radius", 999.0)) or 999.0
        pts = [(x, y, h)]
        for mode, length in zip(arc["shape"], arc["segment_length"]):
            length = float(length)
            n = max(1, int(np.ceil(length / step))) if length > 1e-6 else 0
            for _ in range(n):
                d = length / n
                if mode == "S":
                    x, y = x + d * np.cos(h), y + d * np.sin(h)
                else:
                    k = (1.0 if mode == "L" else -1.0) / r
                    x += (np.sin(h + d * k) - np.sin(h)) / k
                    y -= (np.cos(h + d * k) - np.cos(h)) / k
                    h += d * k
                pts.append((x, y, h))
        out.append(np.asarray(pts))
    if not out:
        return np.zeros((0, 3))
    pts = np.concatenate(out)
    keep = np.r_[True, np.hypot(*np.diff(pts[:, :2], axis=0).T) > 1e-6]
    return pts[keep]


class PDMMap:
    """One location's drivable area, lanes, intersections and lane centrelines (global frame)."""

    def __init__(self, m, cfg: PDMSConfig = PDMSConfig()):
        import shapely
        from scipy.spatial import cKDTree

        self.file = m.file
        idx, xy = m.node_xy()
        polys = {r.get("token"): r for r in m.layers.get("polygon", [])}

        def poly(pt, layer, tok):
            p = polys.get(pt)
            if p is None:
                raise VLPError(f"{m.file}: layer {layer!r} token {tok!r}: polygon {pt!r} does not exist")
            try:
                ext = xy[[idx[n] for n in p.get("exterior_node_tokens", [])]]
                holes = [xy[[idx[n] for n in (h.get("node_tokens") if isinstance(h, dict) else h)]]
                         for h in p.get("holes", [])]
            except KeyError as e:
                raise VLPError(f"{m.file}: polygon {pt!r} refers to node {e.args[0]!r}, which does not exist") from None
            if len(ext) < 3:
                return None
            g = shapely.polygons(ext, holes=[h for h in holes if len(h) >= 3] or None)
            return g if shapely.is_valid(g) else shapely.make_valid(g)

        def layer_polys(layer):
            out = []
            for r in m.layers.get(layer, []) or []:
                pts = r.get("polygon_tokens") or ([r["polygon_token"]] if r.get("polygon_token") else [])
                out += [(r, g) for g in (poly(pt, layer, r.get("token")) for pt in pts) if g is not None]
            return out

        drivable = [g for layer in cfg.drivable_layers for _, g in layer_polys(layer)]
        if not drivable:
            raise VLPError(f"{m.file}: no drivable_area / road_segment / lane polygons (the PDM score needs the "
                           "drivable area; install the nuScenes map expansion v1.3)")
        self.drivable = shapely.union_all(np.asarray(drivable, dtype=object))
        shapely.prepare(self.drivable)
        lanes = [g for layer in ("lane", "lane_connector") for _, g in layer_polys(layer)]
        self.lanes = np.asarray(lanes, dtype=object)
        self.lane_tree = shapely.STRtree(self.lanes) if len(lanes) else None
        inter = [g for r, g in layer_polys("road_segment") if r.get("is_intersection")]
        self.intersection = shapely.union_all(np.asarray(inter, dtype=object)) if inter else None
        if self.intersection is not None:
            shapely.prepare(self.intersection)
        # lane centrelines
        arcs = m.layers.get("arcline_path_3") or {}
        conn = m.layers.get("connectivity") or {}
        self.lane_tokens = [t for t, a in arcs.items() if isinstance(a, list) and a]
        self.lane_pts = [arcline_points(arcs[t], cfg.lane_step) for t in self.lane_tokens]
        ok = [i for i, p in enumerate(self.lane_pts) if len(p) >= 2]
        self.lane_tokens = [self.lane_tokens[i] for i in ok]
        self.lane_pts = [self.lane_pts[i] for i in ok]
        tok_index = {t: i for i, t in enumerate(self.lane_tokens)}
        self.outgoing = [[tok_index[o] for o in (conn.get(t) or {}).get("outgoing", []) if o in tok_index]
                         for t in self.lane_tokens]
        if self.lane_pts:
            self.pts = np.concatenate(self.lane_pts)
            self.pt_lane = np.concatenate([np.full(len(p), i) for i, p in enumerate(self.lane_pts)])
            self.pt_index = np.concatenate([np.arange(len(p)) for p in self.lane_pts])
            self.tree = cKDTree(self.pts[:, :2])
        else:
            self.tree = None

    def in_drivable(self, gx, gy) -> np.ndarray:
        import shapely

        return shapely.contains_xy(self.drivable, gx, gy)

    def in_intersection(self, gx, gy) -> np.ndarray:
        import shapely

        if self.intersection is None:
            return np.zeros(np.shape(gx), bool)
        return shapely.contains_xy(self.intersection, gx, gy)

    def multiple_lanes(self, corners_g: np.ndarray) -> np.ndarray:
        """`(Q, 4, 2)` global footprint corners -> `(Q,)` bool: NAVSIM's MULTIPLE_LANES (more than one lane
        polygon holds a corner and none holds all four)."""
        import shapely

        q = len(corners_g)
        if self.lane_tree is None or not q:
            return np.zeros(q, bool)
        pts = shapely.points(corners_g.reshape(-1, 2))
        pi, li = self.lane_tree.query(pts, predicate="intersects")
        if not len(pi):
            return np.zeros(q, bool)
        box = pi // 4
        key = box * len(self.lanes) + li
        uk, cnt = np.unique(key, return_counts=True)
        ub = uk // len(self.lanes)
        n_lanes = np.bincount(ub, minlength=q)
        all4 = np.zeros(q, bool)
        all4[ub[cnt == 4]] = True
        return (n_lanes > 1) & ~all4

    def route(self, path_g: np.ndarray, ahead: float, cfg: PDMSConfig) -> np.ndarray:
        """The route centreline (global `(K, 2)`) along a driven path `(D, 3)` (x, y, heading, 1 m apart):
        each path point snapped to the nearest lane centreline point with a heading within 45 deg, then the
        last lane continued through its straightest successors for `ahead` m; the path itself where no lane
        matches."""
        if self.tree is None:
            return path_g[:, :2]
        k = min(8, len(self.pts))
        dist, nn = self.tree.query(path_g[:, :2], k=k, distance_upper_bound=cfg.snap_radius)
        dist, nn = dist.reshape(len(path_g), k), nn.reshape(len(path_g), k)
        found = np.isfinite(dist)
        nn_safe = np.where(found, nn, 0)
        dh = np.abs(_wrap(self.pts[nn_safe, 2] - path_g[:, None, 2]))
        good = found & (dh < np.pi / 4)
        first = np.argmax(good, axis=1)
        hit = good.any(1)
        chosen = nn_safe[np.arange(len(path_g)), first]
        out = np.where(hit[:, None], self.pts[chosen, :2], path_g[:, :2])
        if not hit.any():
            return out
        last = chosen[np.flatnonzero(hit)[-1]]
        lane, j = int(self.pt_lane[last]), int(self.pt_index[last])
        ext = [self.lane_pts[lane][j + 1:, :2]]
        length = float(np.hypot(*np.diff(np.vstack([out[-1:], ext[0]]), axis=0).T).sum()) if len(ext[0]) else 0.0
        for _ in range(20):
            if length >= ahead or not self.outgoing[lane]:
                break
            end_h = self.lane_pts[lane][-1, 2]
            lane = min(self.outgoing[lane], key=lambda o: abs(_wrap(self.lane_pts[o][0, 2] - end_h)))
            seg = self.lane_pts[lane][:, :2]
            ext.append(seg)
            length += float(np.hypot(*np.diff(seg, axis=0).T).sum())
        return np.vstack([out, *ext])


def load_maps(dataroot, locations, cfg: PDMSConfig = PDMSConfig()) -> dict:
    return {loc: PDMMap(load_map(dataroot, loc), cfg) for loc in sorted(set(locations))}


# --------------------------------------------------------------------------- polylines


def resample_polyline(pts: np.ndarray, s0: float, s1: float, step: float) -> np.ndarray:
    """Points of a polyline `(K, 2)` at arc lengths s0, s0 + step, ..., s1 measured from the projection of the
    origin onto it; extended straight past both ends."""
    pts = np.asarray(pts, np.float64)
    keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]
    pts = pts[keep]
    if len(pts) == 1:
        pts = np.vstack([pts, pts + [1.0, 0.0]])
    seg = np.diff(pts, axis=0)
    sl = np.hypot(seg[:, 0], seg[:, 1])
    arc = np.r_[0.0, np.cumsum(sl)]
    s_origin = float(project(np.zeros((1, 2)), pts)[0][0])
    s = s_origin + np.arange(s0, s1 + 1e-9, step)
    u0, u1 = seg[0] / sl[0], seg[-1] / sl[-1]
    x = np.interp(s, arc, pts[:, 0])
    y = np.interp(s, arc, pts[:, 1])
    lo, hi = s < 0, s > arc[-1]
    x[lo], y[lo] = pts[0, 0] + s[lo] * u0[0], pts[0, 1] + s[lo] * u0[1]
    x[hi], y[hi] = pts[-1, 0] + (s[hi] - arc[-1]) * u1[0], pts[-1, 1] + (s[hi] - arc[-1]) * u1[1]
    return np.stack([x, y], -1)


def project(points: np.ndarray, line: np.ndarray):
    """Arc length and signed lateral offset (left +) of `points (..., 2)` on polyline `line (M, 2)`:
    the nearest point of the nearest segment (shapely's `project`). -> (s, d) each `points.shape[:-1]`."""
    pts = np.asarray(points, np.float64)
    a, bpt = line[:-1], line[1:]
    seg = bpt - a
    sl2 = np.maximum((seg ** 2).sum(-1), 1e-12)
    arc = np.r_[0.0, np.cumsum(np.sqrt(sl2))]
    rel = pts[..., None, :] - a  # (..., M-1, 2)
    t = np.clip((rel * seg).sum(-1) / sl2, 0.0, 1.0)
    near = a + t[..., None] * seg
    d2 = ((pts[..., None, :] - near) ** 2).sum(-1)
    i = np.argmin(d2, axis=-1)
    ti = np.take_along_axis(t, i[..., None], -1)[..., 0]
    s = arc[i] + ti * np.sqrt(sl2[i])
    cross = seg[i, 0] * (pts[..., 1] - a[i, 1]) - seg[i, 1] * (pts[..., 0] - a[i, 0])
    d = np.sign(cross) * np.sqrt(np.take_along_axis(d2, i[..., None], -1)[..., 0])
    return s, d


def project_batched(points: np.ndarray, lines: np.ndarray):
    """`points (N, Q, 2)` on per-row polylines `lines (N, M, 2)` (evenly spaced vertices) -> (s, d) `(N, Q)`:
    the nearest vertex (one k-d tree over all rows, each row shifted far apart), then the nearer of its two
    segments."""
    from scipy.spatial import cKDTree

    n, m = lines.shape[:2]
    q = points.shape[1]
    if not n or not q:
        return np.zeros((n, q)), np.zeros((n, q))
    shift = (np.arange(n) * 1e5)[:, None]
    tree = cKDTree(np.stack([lines[..., 0] + shift, lines[..., 1]], -1).reshape(-1, 2))
    _, j = tree.query(np.stack([points[..., 0] + shift, points[..., 1]], -1).reshape(-1, 2))
    j = j.reshape(n, q) % m
    seg = np.diff(lines, axis=1)  # (N, M-1, 2)
    sl = np.maximum(np.hypot(seg[..., 0], seg[..., 1]), 1e-9)
    arc = np.concatenate([np.zeros((n, 1)), np.cumsum(sl, axis=1)], axis=1)
    best_s = best_d = best_e = None
    for i in (np.clip(j - 1, 0, m - 2), np.clip(j, 0, m - 2)):
        a0 = np.take_along_axis(lines, i[..., None], 1)  # (N, Q, 2)
        sg = np.take_along_axis(seg, i[..., None], 1)
        ln = np.take_along_axis(sl, i, 1)
        rel = points - a0
        t = np.clip((rel * sg).sum(-1) / ln ** 2, 0.0, 1.0)
        e = np.hypot(*(rel - t[..., None] * sg).transpose(2, 0, 1))
        sv = np.take_along_axis(arc, i, 1) + t * ln
        dv = np.sign(sg[..., 0] * rel[..., 1] - sg[..., 1] * rel[..., 0]) * e
        if best_e is None:
            best_s, best_d, best_e = sv, dv, e
        else:
            take = e < best_e
            best_s, best_d, best_e = np.where(take, sv, best_s), np.where(take, dv, best_d), np.minimum(e, best_e)
    return best_s, best_d


# --------------------------------------------------------------------------- the scene of each sample


@dataclass
class Scenes:
    """Everything the score needs for N samples, in each sample's ego frame, at 10 Hz (S = P + 9 steps).

    Objects are padded to K per sample (`valid`)."""

    init: np.ndarray  # (N, 11) the ego's current state
    ax: np.ndarray  # (N, K, S) object centre x
    ay: np.ndarray  # (N, K, S) centre y
    ayaw: np.ndarray  # (N, K, S)
    avx: np.ndarray  # (N, K, S) velocity x (m/s)
    avy: np.ndarray  # (N, K, S)
    present: np.ndarray  # (N, K, S) bool
    al: np.ndarray  # (N, K) length
    aw: np.ndarray  # (N, K) width
    is_agent: np.ndarray  # (N, K) vehicle / pedestrian / cyclist (NC 0); else a static object (NC 0.5)
    centreline: np.ndarray  # (N, M, 2) the route centreline, `route_step` apart
    pose: np.ndarray  # (N, 3) global x, y, yaw of the ego frame
    location: np.ndarray  # (N,) object: location name (key of `maps`)
    maps: dict = field(default_factory=dict)  # location -> PDMMap

    def __len__(self):
        return len(self.init)

    def subset(self, rows) -> "Scenes":
        kw = {k: getattr(self, k)[rows] for k in ("init", "ax", "ay", "ayaw", "avx", "avy", "present", "al", "aw",
                                                   "is_agent", "centreline", "pose", "location")}
        return Scenes(**kw, maps=self.maps)


def is_agent_category(categories) -> np.ndarray:
    """nuPlan's AGENT_TYPES (vehicle, pedestrian, bicycle) among nuScenes categories: `vehicle.*` and
    `human.pedestrian.*`; the rest (movable_object.*, static_object.*, animal) are static objects."""
    return np.array([isinstance(c, str) and c.startswith(("vehicle.", "human.pedestrian.")) for c in categories], bool)


def object_tracks(x0, y0, yaw0, vx0, vy0, fut, fut_yaw, fut_mask, n_steps: int, cfg: PDMSConfig = PDMSConfig()):
    """Logged objects `(K,)` current box + 6 future keyframes -> 10 Hz tracks `(K, n_steps)`: x, y, yaw, vx,
    vy, present. Linear between valid keyframes (gaps bridged), constant velocity past the last valid one
    for `extrapolate_s` (to the end when the object is logged to the last keyframe)."""
    k = len(x0)
    nk = fut.shape[1]
    kx = np.concatenate([np.asarray(x0)[:, None], fut[..., 0]], 1).astype(np.float64)  # (K, 7)
    ky = np.concatenate([np.asarray(y0)[:, None], fut[..., 1]], 1).astype(np.float64)
    kyaw = np.unwrap(np.concatenate([np.asarray(yaw0)[:, None], fut_yaw], 1).astype(np.float64), axis=1)
    kv = np.concatenate([np.ones((k, 1), bool), fut_mask], 1) & np.isfinite(kx) & np.isfinite(ky)
    kv[:, 0] = True
    tk = KEYFRAME_DT * np.arange(nk + 1)
    t = cfg.dt * np.arange(n_steps)
    out = {n: np.zeros((k, n_steps)) for n in ("x", "y", "yaw", "vx", "vy")}
    present = np.zeros((k, n_steps), bool)
    vx0 = np.where(np.isfinite(vx0), vx0, 0.0)
    vy0 = np.where(np.isfinite(vy0), vy0, 0.0)
    for i in range(k):
        idx = np.flatnonzero(kv[i])
        tt, xx, yy, hh = tk[idx], kx[i, idx], ky[i, idx], kyaw[i, idx]
        if len(idx) >= 2:
            vxl, vyl = (xx[-1] - xx[-2]) / (tt[-1] - tt[-2]), (yy[-1] - yy[-2]) / (tt[-1] - tt[-2])
        else:
            vxl, vyl = float(vx0[i]), float(vy0[i])
        x = np.interp(t, tt, xx)
        y = np.interp(t, tt, yy)
        past = t > tt[-1]
        x[past] = xx[-1] + vxl * (t[past] - tt[-1])
        y[past] = yy[-1] + vyl * (t[past] - tt[-1])
        out["x"][i], out["y"][i], out["yaw"][i] = x, y, np.interp(t, tt, hh)
        if len(idx) >= 2:
            seg = np.clip(np.searchsorted(tt, t, side="right") - 1, 0, len(tt) - 2)
            vx = (xx[seg + 1] - xx[seg]) / (tt[seg + 1] - tt[seg])
            vy = (yy[seg + 1] - yy[seg]) / (tt[seg + 1] - tt[seg])
            vx[past], vy[past] = vxl, vyl
        else:
            vx, vy = np.full(n_steps, vxl), np.full(n_steps, vyl)
        out["vx"][i], out["vy"][i] = vx, vy
        limit = np.inf if idx[-1] == nk else tt[-1] + cfg.extrapolate_s
        present[i] = t <= limit + 1e-9
    return out["x"], out["y"], out["yaw"], out["vx"], out["vy"], present


def _ego_path(gt: np.ndarray, step: float = 1.0) -> np.ndarray:
    """The GT future `(W, 2)` from the origin, densified to `(D, 3)` x, y, heading about `step` m apart."""
    pts = np.vstack([np.zeros((1, 2)), gt])
    sl = np.hypot(*np.diff(pts, axis=0).T)
    arc = np.r_[0.0, np.cumsum(sl)]
    if arc[-1] < step:
        return np.array([[0.0, 0.0, 0.0]])
    s = np.arange(0.0, arc[-1] + 1e-9, step)
    x, y = np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])
    h = np.arctan2(np.gradient(y), np.gradient(x))
    return np.stack([x, y, h], -1)


def build_scenes(samples, agents, tokens, gt: np.ndarray, maps: dict, n_waypoints: int,
                 cfg: PDMSConfig = PDMSConfig()) -> Scenes:
    """Scenes for `tokens` (rows of the samples table, in order) with GT futures `gt (N, 6, 2)` (full)."""
    all_tok = table_column(samples, "sample_token").astype(str)
    index = {t: i for i, t in enumerate(all_tok)}
    rows = np.array([index[t] for t in tokens], dtype=np.int64)
    n = len(rows)
    status = table_column(samples, "ego_status", (6,)).astype(np.float64)[rows]
    status = np.where(np.isfinite(status), status, 0.0)
    have = set(samples.column_names) if hasattr(samples, "column_names") else set(samples)
    if "ego_status_valid" in have:  # a scene's first keyframe has no past pose: speed from the GT's first step
        no_past = ~table_column(samples, "ego_status_valid").astype(bool)[rows]
        status[no_past] = 0.0
        status[no_past, 5] = np.hypot(gt[no_past, 0, 0], gt[no_past, 0, 1]) / KEYFRAME_DT
    init = initial_states(status[:, 5], status[:, 2], status[:, 3], status[:, 4], cfg)
    pos = table_column(samples, "ego_translation", (3,)).astype(np.float64)[rows]
    yaw = table_column(samples, "ego_yaw").astype(np.float64)[rows]
    pose = np.stack([pos[:, 0], pos[:, 1], yaw], -1)
    loc = table_column(samples, "location").astype(str)[rows].astype(object)
    # objects
    n_steps = n_waypoints * 5 + max(cfg.ttc_steps) + 1
    a_tok = table_column(agents, "sample_token").astype(str)
    want = {t: i for i, t in enumerate(tokens)}
    a_row = np.array([want.get(t, -1) for t in a_tok], dtype=np.int64)
    ax0, ay0 = table_column(agents, "x").astype(np.float64), table_column(agents, "y").astype(np.float64)
    sel = np.flatnonzero((a_row >= 0) & (np.hypot(ax0, ay0) <= cfg.agent_radius))
    sel = sel[np.argsort(a_row[sel], kind="stable")]
    owner = a_row[sel]
    counts = np.bincount(owner, minlength=n)
    kmax = max(1, int(counts.max(initial=0)))
    slot = np.arange(len(sel)) - np.repeat(np.r_[0, np.cumsum(counts)[:-1]], counts)
    cat = table_column(agents, "category").astype(object)[sel]
    tr = object_tracks(ax0[sel], ay0[sel], table_column(agents, "yaw").astype(np.float64)[sel],
                       table_column(agents, "vx").astype(np.float64)[sel], table_column(agents, "vy").astype(np.float64)[sel],
                       table_column(agents, "fut_traj", (6, 2)).astype(np.float64)[sel],
                       table_column(agents, "fut_yaw", (6,)).astype(np.float64)[sel],
                       table_column(agents, "fut_mask", (6,)).astype(bool)[sel], n_steps, cfg)
    arrs = [np.zeros((n, kmax, n_steps)) for _ in range(5)] + [np.zeros((n, kmax, n_steps), bool)]
    for a, v in zip(arrs, tr):
        a[owner, slot] = v
    al, aw = np.zeros((n, kmax)), np.zeros((n, kmax))
    al[owner, slot] = table_column(agents, "l").astype(np.float64)[sel]
    aw[owner, slot] = table_column(agents, "w").astype(np.float64)[sel]
    isag = np.zeros((n, kmax), bool)
    isag[owner, slot] = is_agent_category(cat)
    # route centrelines
    m = int(round((cfg.route_back + cfg.route_ahead) / cfg.route_step)) + 1
    cl = np.zeros((n, m, 2))
    for i in range(n):
        path = _ego_path(gt[i])
        c, s = np.cos(pose[i, 2]), np.sin(pose[i, 2])
        g = np.stack([pose[i, 0] + c * path[:, 0] - s * path[:, 1], pose[i, 1] + s * path[:, 0] + c * path[:, 1],
                      path[:, 2] + pose[i, 2]], -1)
        mp = maps.get(loc[i])
        route_g = mp.route(g, cfg.route_ahead, cfg) if mp is not None else g[:, :2]
        dx, dy = route_g[:, 0] - pose[i, 0], route_g[:, 1] - pose[i, 1]
        local = np.stack([c * dx + s * dy, -s * dx + c * dy], -1)
        cl[i] = resample_polyline(local, -cfg.route_back, cfg.route_ahead, cfg.route_step)[:m]
    return Scenes(init=init, ax=arrs[0], ay=arrs[1], ayaw=arrs[2], avx=arrs[3], avy=arrs[4], present=arrs[5],
                  al=al, aw=aw, is_agent=isag, centreline=cl, pose=pose, location=loc, maps=maps)


# --------------------------------------------------------------------------- boxes


def ego_corners(states: np.ndarray, cfg: PDMSConfig) -> np.ndarray:
    """`(..., 11)` states -> `(..., 4, 2)` footprint corners FL, RL, RR, FR (NAVSIM's BBCoordsIndex order)."""
    c, s = np.cos(states[..., H]), np.sin(states[..., H])
    cx = states[..., X] + cfg.ego_centre_x * c
    cy = states[..., Y] + cfg.ego_centre_x * s
    hl, hw = cfg.ego_length / 2, cfg.ego_width / 2
    sx = np.array([hl, -hl, -hl, hl])
    sy = np.array([hw, hw, -hw, -hw])
    x = cx[..., None] + c[..., None] * sx - s[..., None] * sy
    y = cy[..., None] + s[..., None] * sx + c[..., None] * sy
    return np.stack([x, y], -1)


def obb_overlap(c1, h1, l1, w1, c2, h2, l2, w2) -> np.ndarray:
    """Separating-axis test of rotated rectangles (centres `(..., 2)`, headings, full lengths and widths);
    touching counts as overlap (shapely's `intersects`)."""
    d = c2 - c1
    u1 = np.stack([np.cos(h1), np.sin(h1)], -1)
    v1 = np.stack([-np.sin(h1), np.cos(h1)], -1)
    u2 = np.stack([np.cos(h2), np.sin(h2)], -1)
    v2 = np.stack([-np.sin(h2), np.cos(h2)], -1)
    ok = np.ones(np.shape(h1 + h2), bool)
    for ax in (u1, v1, u2, v2):
        r1 = l1 / 2 * np.abs((u1 * ax).sum(-1)) + w1 / 2 * np.abs((v1 * ax).sum(-1))
        r2 = l2 / 2 * np.abs((u2 * ax).sum(-1)) + w2 / 2 * np.abs((v2 * ax).sum(-1))
        ok &= np.abs((d * ax).sum(-1)) <= r1 + r2 + 1e-9
    return ok


def _relative_angle(ex, ey, eh, px, py) -> np.ndarray:
    """nuPlan's get_agent_relative_angle: angle between the ego heading and the direction ego -> object."""
    dx, dy = px - ex, py - ey
    n = np.maximum(np.hypot(dx, dy), 1e-9)
    return np.arccos(np.clip((np.cos(eh) * dx + np.sin(eh) * dy) / n, -1.0, 1.0))


def _first_blocked(b, k, order, qualifies):
    """Per (trajectory b, object k) events in `order`: the events that come before the first non-qualifying
    event of their pair (NAVSIM's `collided_track_ids` lists). -> bool mask over the events that count."""
    if not len(b):
        return np.zeros(0, bool)
    pair = b.astype(np.int64) * (int(k.max()) + 1) + k
    big = np.iinfo(np.int64).max
    first_nq = {}
    nq = ~qualifies
    if nq.any():
        up, inv = np.unique(pair[nq], return_inverse=True)
        mins = np.full(len(up), big)
        np.minimum.at(mins, inv, order[nq])
        first_nq = dict(zip(up.tolist(), mins.tolist()))
    lim = np.array([first_nq.get(p, big) for p in pair.tolist()])
    return qualifies & (order < lim)


# --------------------------------------------------------------------------- the scorer


def _to_global(scn: Scenes, rows, x, y):
    c, s = np.cos(scn.pose[rows, 2]), np.sin(scn.pose[rows, 2])
    return scn.pose[rows, 0] + c * x - s * y, scn.pose[rows, 1] + s * x + c * y


def _per_location(scn: Scenes, rows, fn, *xy_arrays):
    """Apply `fn(map, *global arrays) -> bool array` grouped by location (rows: sample index per element)."""
    out = np.zeros(np.shape(rows), bool)
    for loc in np.unique(scn.location[rows]) if np.size(rows) else []:
        m = scn.location[rows] == loc
        mp = scn.maps.get(loc)
        if mp is None:
            continue
        out[m] = fn(mp, *(a[m] for a in xy_arrays))
    return out


def score(states: np.ndarray, rows: np.ndarray, scn: Scenes, cfg: PDMSConfig = PDMSConfig()) -> dict:
    """Sub-scores of tracked trajectories `states (B, P, 11)`, trajectory b belonging to sample `rows[b]`.
    -> {"nc", "dac", "ttc", "c", "progress"} each `(B,)` (progress: raw metres along the route centreline)."""
    bsz, p, _ = states.shape
    rows = np.asarray(rows)
    corners = ego_corners(states, cfg)  # (B, P, 4, 2)
    rr = np.broadcast_to(rows[:, None, None], corners.shape[:3])
    gx, gy = _to_global(scn, rr, corners[..., 0], corners[..., 1])
    inside = _per_location(scn, rr, lambda mp, a, b: mp.in_drivable(a, b), gx, gy)
    off_road = ~inside.all(-1)  # (B, P)
    dac = ~off_road.any(-1)

    hh = states[..., H]
    cx = states[..., X] + cfg.ego_centre_x * np.cos(hh)
    cy = states[..., Y] + cfg.ego_centre_x * np.sin(hh)
    speed = np.hypot(states[..., VX], states[..., VY])
    r_ego = np.hypot(cfg.ego_length, cfg.ego_width) / 2
    r_obj = np.hypot(scn.al, scn.aw) / 2  # (N, K)
    area_cache = {}

    def areas(b, t):
        """multiple lanes, non-drivable, intersection (rear axle) at (b, t) pairs."""
        key = b.astype(np.int64) * p + t
        uk, inv = np.unique(key, return_inverse=True)
        ub, ut = uk // p, uk % p
        todo = np.array([k not in area_cache for k in uk.tolist()], bool)
        if todo.any():
            tb, tt = ub[todo], ut[todo]
            cg = np.stack(_to_global(scn, rows[tb, None], corners[tb, tt, :, 0], corners[tb, tt, :, 1]), -1)
            ml = np.zeros(len(tb), bool)
            for loc in np.unique(scn.location[rows[tb]]):
                m = scn.location[rows[tb]] == loc
                if loc in scn.maps:
                    ml[m] = scn.maps[loc].multiple_lanes(cg[m])
            rx, ry = _to_global(scn, rows[tb], states[tb, tt, X], states[tb, tt, Y])
            inter = _per_location(scn, rows[tb], lambda mp, a, b: mp.in_intersection(a, b), rx, ry)
            for k, a, b_, c in zip(uk[todo].tolist(), ml, off_road[tb, tt], inter):
                area_cache[k] = (a, b_, c)
        vals = np.array([area_cache[k] for k in uk.tolist()], bool).reshape(-1, 3)
        return vals[inv, 0], vals[inv, 1], vals[inv, 2]

    # candidate (trajectory, object) pairs: bounding boxes of the ego's path (TTC projections included) and of
    # the object's track overlap, grown by both bounding radii
    reach = speed * cfg.dt * max(cfg.ttc_steps)
    e_lo = np.stack([(cx - reach).min(1), (cy - reach).min(1)], -1)  # (B, 2)
    e_hi = np.stack([(cx + reach).max(1), (cy + reach).max(1)], -1)
    big = 1e9
    o_lo = np.stack([np.where(scn.present, scn.ax, big).min(-1), np.where(scn.present, scn.ay, big).min(-1)], -1)
    o_hi = np.stack([np.where(scn.present, scn.ax, -big).max(-1), np.where(scn.present, scn.ay, -big).max(-1)], -1)
    grow = (r_ego + r_obj)[rows][..., None]  # (B, K, 1)
    cand = ((o_lo[rows] - grow <= e_hi[:, None]) & (o_hi[rows] + grow >= e_lo[:, None])).all(-1)
    pb, pk = np.nonzero(cand)
    pn = rows[pb]

    def events(shift_steps: int, shift_s: float):
        """Overlaps of the ego box at t (moved `shift_s` at its velocity) with objects at t + shift -> (b, k, t)."""
        ot = np.arange(p) + shift_steps  # object step
        ex = cx + speed * np.cos(hh) * shift_s
        ey = cy + speed * np.sin(hh) * shift_s
        ox = scn.ax[pn, pk][:, ot]  # (pairs, P)
        oy = scn.ay[pn, pk][:, ot]
        near = scn.present[pn, pk][:, ot] & (np.hypot(ox - ex[pb], oy - ey[pb]) <= r_ego + r_obj[pn, pk][:, None])
        i, t = np.nonzero(near)
        b, k, n = pb[i], pk[i], pn[i]
        hit = obb_overlap(np.stack([ex[b, t], ey[b, t]], -1), hh[b, t], cfg.ego_length, cfg.ego_width,
                          np.stack([ox[i, t], oy[i, t]], -1), scn.ayaw[n, k, ot[t]], scn.al[n, k], scn.aw[n, k])
        return b[hit], k[hit], t[hit]

    # NC (_calculate_no_at_fault_collision + get_collision_type)
    nc = np.ones(bsz)
    b, k, t = events(0, 0.0)
    if len(b):
        n = rows[b]
        ox, oy = scn.ax[n, k, t], scn.ay[n, k, t]
        ospeed = np.hypot(scn.avx[n, k, t], scn.avy[n, k, t])
        ego_stopped = speed[b, t] <= cfg.collision_stopped_speed
        track_stopped = ~scn.is_agent[n, k] | (ospeed <= cfg.collision_stopped_speed)
        behind = _relative_angle(states[b, t, X], states[b, t, Y], hh[b, t], ox, oy) > np.deg2rad(cfg.behind_deg)
        fl, fr = corners[b, t, 0], corners[b, t, 3]
        front = obb_overlap((fl + fr) / 2, hh[b, t] + np.pi / 2, cfg.ego_width, 0.0,
                            np.stack([ox, oy], -1), scn.ayaw[n, k, t], scn.al[n, k], scn.aw[n, k])
        ml, nd, _ = areas(b, t)
        stopped_track = ~ego_stopped & track_stopped
        active_front = ~ego_stopped & ~track_stopped & ~behind & front
        lateral = ~ego_stopped & ~track_stopped & ~behind & ~front
        at_fault = stopped_track | active_front | (lateral & (ml | nd))
        counts = _first_blocked(b, k, t, at_fault)
        val = np.where(scn.is_agent[n, k], 0.0, 0.5)
        np.minimum.at(nc, b[counts], val[counts])
    # TTC (_calculate_ttc)
    ttc = np.ones(bsz)
    eb, ek, eo, eq = [], [], [], []
    for j, step in enumerate(cfg.ttc_steps):
        b, k, t = events(step, step * cfg.dt)
        if not len(b):
            continue
        moving = speed[b, t] >= cfg.ttc_stopped_speed
        b, k, t = b[moving], k[moving], t[moving]
        n = rows[b]
        ang = _relative_angle(states[b, t, X], states[b, t, Y], hh[b, t], scn.ax[n, k, t + step], scn.ay[n, k, t + step])
        ahead = ang < np.deg2rad(cfg.ahead_deg)
        not_behind = ang <= np.deg2rad(cfg.behind_deg)
        ml, nd, inter = areas(b, t) if len(b) else (np.zeros(0, bool),) * 3
        eb.append(b), ek.append(k), eo.append(t * len(cfg.ttc_steps) + j), eq.append(ahead | ((ml | nd | inter) & not_behind))
    if eb:
        b, k, o, q = (np.concatenate(a) for a in (eb, ek, eo, eq))
        counts = _first_blocked(b, k, o, q)
        ttc[np.unique(b[counts])] = 0.0
    # EP (raw) and comfort
    s, _ = project_batched(np.stack([cx[:, [0, -1]], cy[:, [0, -1]]], -1), scn.centreline[rows])
    progress = np.clip(s[:, 1] - s[:, 0], 0.0, None)
    return {"nc": nc, "dac": dac.astype(np.float64), "ttc": ttc, "c": comfort(states, cfg.dt).astype(np.float64),
            "progress": progress}


def aggregate(sub: dict, groups: np.ndarray, cfg: PDMSConfig = PDMSConfig()) -> dict:
    """EP and PDMS of scored trajectories; EP normalised within each group (NAVSIM's `_aggregate_scores`:
    raw progress x NC x DAC over the group's maximum; 1 when that maximum is at most 5 m, 0 where NC x DAC = 0)."""
    multi = sub["nc"] * sub["dac"]
    raw = sub["progress"] * multi
    groups = np.asarray(groups)
    ug, inv = np.unique(groups, return_inverse=True)
    gmax = np.zeros(len(ug))
    np.maximum.at(gmax, inv, raw)
    mx = gmax[inv]
    ep = np.where(mx > cfg.progress_threshold, raw / np.where(mx > 0, mx, 1.0), np.where(multi == 0.0, 0.0, 1.0))
    w_ttc, w_ep, w_c = cfg.weights
    pdms = multi * (w_ttc * sub["ttc"] + w_ep * ep + w_c * sub["c"]) / (w_ttc + w_ep + w_c)
    return {**sub, "ep": ep, "pdms": pdms}


# --------------------------------------------------------------------------- the reference planner


def reference_proposals(scn: Scenes, n_poses: int, cfg: PDMSConfig = PDMSConfig()) -> np.ndarray:
    """PDM-Closed-like proposals `(N, Q, n_poses, 3)` (Q = offsets x speeds): IDM along the route
    centreline shifted by each lateral offset, lead objects from their logged futures."""
    n = len(scn)
    cl = scn.centreline
    offs = np.asarray(cfg.lateral_offsets, np.float64)
    v_t = np.asarray(cfg.speed_fractions, np.float64) * cfg.speed_limit
    no, nv = len(offs), len(v_t)
    seg = np.diff(cl, axis=1)
    heading = np.arctan2(seg[..., 1], seg[..., 0])  # (N, M-1)
    heading = np.concatenate([heading, heading[:, -1:]], axis=1)
    arc = cfg.route_step * np.arange(cl.shape[1])  # resampled at fixed steps
    s0, _ = project_batched(np.zeros((n, 1, 2)), cl)
    s0 = s0[:, 0]
    # objects on the centreline at each step
    k, st = scn.ax.shape[1], n_poses
    sa = np.zeros((n, k, st))
    da = np.zeros((n, k, st))
    for lo in range(0, n, 64):
        hi = min(n, lo + 64)
        pts = np.stack([scn.ax[lo:hi, :, :st], scn.ay[lo:hi, :, :st]], -1).reshape(hi - lo, -1, 2)
        s_, d_ = project_batched(pts, cl[lo:hi])
        sa[lo:hi], da[lo:hi] = s_.reshape(hi - lo, k, st), d_.reshape(hi - lo, k, st)
    ia = np.clip(np.searchsorted(arc, sa), 0, len(arc) - 1)
    ph = np.take_along_axis(heading, ia.reshape(n, -1), 1).reshape(n, k, st)
    v_along = scn.avx[:, :, :st] * np.cos(ph) + scn.avy[:, :, :st] * np.sin(ph)
    front = cfg.ego_centre_x + cfg.ego_length / 2
    # IDM for every (sample, offset, speed)
    x = np.repeat(s0[:, None], no * nv, 1).reshape(n, no, nv)
    v = np.broadcast_to(scn.init[:, VX, None, None], (n, no, nv)).copy()
    prog = np.zeros((n, no, nv, st))
    prog[..., 0] = x
    a_max, b_max = cfg.idm_accel_max, cfg.idm_decel_max
    for i in range(1, st):
        lat_ok = np.abs(da[:, None, :, i - 1] - offs[None, :, None]) < (cfg.ego_width + scn.aw[:, None, :]) / 2  # (N, O, K)
        ahead = scn.present[:, None, :, i - 1] & lat_ok
        gap_all = sa[:, None, :, i - 1] - scn.al[:, None, :] / 2  # (N, O, K) rear of the object
        gap_all = gap_all[:, :, None, :] - (x[..., None] + front)  # (N, O, V, K)
        ahead = ahead[:, :, None, :] & (sa[:, None, None, :, i - 1] > x[..., None])  # centre ahead of the rear axle
        gap = np.where(ahead, gap_all, np.inf)
        j = np.argmin(gap, axis=-1)
        g = np.take_along_axis(gap, j[..., None], -1)[..., 0]
        vl = np.take_along_axis(np.broadcast_to(v_along[:, None, None, :, i - 1], gap.shape), j[..., None], -1)[..., 0]
        vl = np.where(np.isfinite(g), np.maximum(vl, 0.0), 0.0)
        s_star = cfg.idm_min_gap + v * cfg.idm_headway + v * (v - vl) / (2 * np.sqrt(a_max * b_max))
        s_alpha = np.maximum(g, cfg.idm_min_gap)
        acc = a_max * (1 - (v / v_t[None, None, :]) ** cfg.idm_exponent - np.where(np.isfinite(g), (s_star / s_alpha) ** 2, 0.0))
        acc = np.clip(acc, -b_max, a_max)
        x = x + cfg.dt * v
        v = np.maximum(v + cfg.dt * acc, 0.0)
        prog[..., i] = x
    # poses along the offset paths
    px = np.stack([np.interp(prog[r].ravel(), arc, cl[r, :, 0]) for r in range(n)]).reshape(prog.shape)
    py = np.stack([np.interp(prog[r].ravel(), arc, cl[r, :, 1]) for r in range(n)]).reshape(prog.shape)
    uh = np.unwrap(heading, axis=1)
    ph = np.stack([np.interp(prog[r].ravel(), arc, uh[r]) for r in range(n)]).reshape(prog.shape)
    px = px - np.sin(ph) * offs[None, :, None, None]
    py = py + np.cos(ph) * offs[None, :, None, None]
    poses = np.stack([px, py, ph], -1).reshape(n, no * nv, st, 3)
    # the first pose is the ego's (the tracker starts from it)
    poses[:, :, 0] = 0.0
    return poses


def reference_planner(scn: Scenes, n_poses: int, cfg: PDMSConfig = PDMSConfig()) -> tuple[np.ndarray, dict]:
    """The best proposal per sample, tracked: -> states `(N, n_poses, 11)` and its scores (EP within its proposals)."""
    n = len(scn)
    poses = reference_proposals(scn, n_poses, cfg)
    q = poses.shape[1]
    rows = np.repeat(np.arange(n), q)
    states = track(poses.reshape(n * q, n_poses, 3), scn.init[rows], cfg)
    res = aggregate(score(states, rows, scn, cfg), rows, cfg)
    best = np.argmax(res["pdms"].reshape(n, q), axis=1)
    pick = np.arange(n) * q + best
    return states[pick], {k: v[pick] for k, v in res.items()}


def pdm_scores(traj: np.ndarray, scn: Scenes, cfg: PDMSConfig = PDMSConfig(), chunk: int = 128) -> dict:
    """Per-sample PDMS and sub-scores of planned waypoints `traj (N, W, 2)` (W = 6 or 8, 2 Hz) on `scn`.
    -> dict of `(N,)` arrays: nc, dac, ttc, ep, c, pdms, progress, ref_progress, ref_pdms."""
    traj = np.asarray(traj, np.float64)
    out = {k: [] for k in ("nc", "dac", "ttc", "ep", "c", "pdms", "progress", "ref_progress", "ref_pdms")}
    for lo in range(0, len(traj), chunk):
        hi = min(len(traj), lo + chunk)
        sub = scn.subset(np.arange(lo, hi))
        poses = plan_poses(traj[lo:hi], cfg.dt)
        n, p = poses.shape[:2]
        ref_states, ref = reference_planner(sub, p, cfg)
        states = track(poses, sub.init, cfg)
        both = np.concatenate([states, ref_states])
        rows = np.r_[np.arange(n), np.arange(n)]
        res = aggregate(score(both, rows, sub, cfg), rows, cfg)
        for k in ("nc", "dac", "ttc", "ep", "c", "pdms", "progress"):
            out[k].append(res[k][:n])
        out["ref_progress"].append(ref["progress"] * ref["nc"] * ref["dac"])
        out["ref_pdms"].append(ref["pdms"])
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


# --------------------------------------------------------------------------- evaluation (vlp/evaluate.py)

# the per-sample results file (`eval-<split>-pdms.samples.parquet`), one row per sample:
SAMPLE_COLUMNS = (
    "run", "split", "protocol", "sample_token", "scene_token", "scene_name", "city",
    "evaluated",  # the sample has a full GT future (the route); the others are excluded (scores null)
    "horizon_s",  # the planner's horizon (3.0 for 6 waypoints, 4.0 for 8)
    "nc", "dac", "ttc", "ep", "c", "pdms",  # sub-scores and the score
    "progress_m", "ref_progress_m",  # raw progress along the route (m; x NC x DAC for the reference)
    "ref_pdms",  # the reference planner's own score (EP within its proposals)
)


def dataroot_for(work, dataroot=None) -> str:
    """The dataroot the PDM score reads maps from: `dataroot`, else the one WORK/tables/manifest.json records."""
    if dataroot:
        return str(dataroot)
    man = read_manifest(work) or {}
    root = man.get("dataroot")
    if not root or not Path(root).is_dir():
        raise VLPError(f"{Path(work) / 'tables' / 'manifest.json'}: records no existing dataroot ({root!r}); "
                       "pass --dataroot (the PDM score reads the map expansion's drivable area and lanes)")
    return str(root)


def gt_futures(samples, tokens):
    """-> (rows into the samples table, GT futures (N, 6, 2), full-future mask (N,))."""
    fut, mask, rows = gt_futures_of(samples, tokens)
    full = mask.all(1)
    return rows, np.where(np.isfinite(fut), fut, 0.0), full


def scenes_for(samples, agents, tokens, dataroot, n_waypoints: int = 6, cfg: PDMSConfig = PDMSConfig()):
    """-> (Scenes of the evaluated tokens, their positions in `tokens`, full-future mask over `tokens`)."""
    for name, table, cols in (("samples", samples, ("sample_token", "location", "ego_translation", "ego_yaw",
                                                    "ego_status", "ego_fut_traj", "ego_fut_mask")),
                              ("agents", agents, ("sample_token", "category", "x", "y", "yaw", "l", "w", "vx", "vy",
                                                  "fut_traj", "fut_yaw", "fut_mask"))):
        have = set(table.column_names) if hasattr(table, "column_names") else set(table)
        for c in cols:
            if c not in have:
                raise VLPError(f"{name} table has no column {c!r} (needed by the PDM score; rebuild with "
                               "`cli.py build-tables`)")
    rows, gt, full = gt_futures(samples, tokens)
    keep = np.flatnonzero(full)
    locs = table_column(samples, "location").astype(str)[rows[keep]]
    maps = load_maps(dataroot, locs, cfg)
    scn = build_scenes(samples, agents, [tokens[i] for i in keep], gt[keep], maps, n_waypoints, cfg)
    return scn, keep, full


def reference_waypoints(scn: Scenes, n_waypoints: int = 6, cfg: PDMSConfig = PDMSConfig()) -> np.ndarray:
    """The reference planner's chosen trajectory as 2 Hz waypoints `(N, n_waypoints, 2)`."""
    out = []
    step = int(round(KEYFRAME_DT / cfg.dt))
    for lo in range(0, len(scn), 128):
        sub = scn.subset(np.arange(lo, min(len(scn), lo + 128)))
        states, _ = reference_planner(sub, n_waypoints * step + 1, cfg)
        out.append(states[:, step::step, :2])
    return np.concatenate(out) if out else np.zeros((0, n_waypoints, 2))


def baseline_predict(name: str, samples, agents, eval_rows: np.ndarray, dataroot, cfg: PDMSConfig = PDMSConfig()) -> dict:
    """Predict-style dict of `gt` (the GT future; samples without a full one keep their valid steps, 0 elsewhere)
    or `pdm-ref` (the reference planner; samples without a full GT future get the constant-velocity plan)."""
    if name not in PDMS_BASELINES:
        raise VLPError(f"unknown baseline {name!r}")
    tokens = [str(t) for t in table_column(samples, "sample_token").astype(str)[eval_rows]]
    t0 = time.perf_counter()
    _, gt, full = gt_futures(samples, tokens)
    traj = gt.copy()
    if name == "pdm-ref":
        st = table_column(samples, "ego_status", (6,)).astype(np.float64)[eval_rows]
        traj = const_velocity(np.nan_to_num(st)).astype(np.float64)
        scn, keep, _ = scenes_for(samples, agents, tokens, dataroot, 6, cfg)
        traj[keep] = reference_waypoints(scn, 6, cfg)
    latency = 1000.0 * (time.perf_counter() - t0) / max(len(tokens), 1)
    return {"sample_token": tokens, "traj": traj.astype(np.float32), "n_params": 0,
            "latency_ms": float(latency) if name == "pdm-ref" else 0.0}


def evaluate_pdms(pred: dict, samples, agents, dataroot, split: str = "", cfg: PDMSConfig = PDMSConfig()) -> dict:
    """The eval result (`protocol: "pdms"`) of a predict-style dict: means of PDMS and its sub-scores over the
    samples with a full GT future, the reference planner's, the setup; per-sample arrays under `_arrays`."""
    tokens = [str(t) for t in pred["sample_token"]]
    traj = np.asarray(pred["traj"], dtype=np.float64)
    if traj.ndim != 3 or traj.shape[0] != len(tokens) or traj.shape[1] not in (6, 8) or traj.shape[2] != 2:
        raise VLPError(f"prediction traj has shape {traj.shape}, expected ({len(tokens)}, 6 or 8, 2) "
                       "(waypoints 0.5 s apart: 3 s or 4 s)")
    if len(set(tokens)) != len(tokens):
        raise VLPError("prediction has duplicate sample_token entries")
    if not np.isfinite(traj).all():
        bad = int(np.flatnonzero(~np.isfinite(traj).all(axis=(1, 2)))[0])
        raise VLPError(f"predicted trajectory of sample {tokens[bad]} is not finite")
    w = traj.shape[1]
    scn, keep, full = scenes_for(samples, agents, tokens, dataroot, w, cfg)
    res = pdm_scores(traj[keep], scn, cfg)
    n = len(tokens)
    arrays = {k: np.full(n, np.nan) for k in (*SUBSCORES, "pdms", "progress", "ref_progress", "ref_pdms")}
    for k in arrays:
        arrays[k][keep] = res[k]

    def means(keys):
        return {k.upper() if k != "pdms" else "PDMS": float(np.mean(arrays[k][keep])) if len(keep) else float("nan")
                for k in keys}

    out = {
        "format": 2,
        "split": split,
        "protocol": "pdms",
        "rotate_footprint": True,  # the simulated footprint follows the tracked heading
        "n_samples": n,
        "n_evaluated": int(len(keep)),
        "n_excluded_no_full_future": int(n - len(keep)),
        "horizon_s": w * KEYFRAME_DT,
        "n_waypoints": w,
        "pdms": means(("pdms", *SUBSCORES)),
        "reference": {"PDMS": float(np.mean(arrays["ref_pdms"][keep])) if len(keep) else float("nan"),
                      "progress_m": float(np.mean(arrays["ref_progress"][keep])) if len(keep) else float("nan")},
        "progress_m": float(np.mean(arrays["progress"][keep])) if len(keep) else float("nan"),
        "pdms_setup": {"navsim": "v1.1 PDMS, non-reactive (vlp/eval/pdms.py)", "dataroot": str(dataroot),
                       **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()}},
        "n_params": pred.get("n_params"),
        "latency_ms": pred.get("latency_ms"),
    }
    out["_arrays"] = {"tokens": tokens, "evaluated": full, **arrays}
    return out


def sample_results(result: dict, samples, run: str):
    """The per-sample PDMS table (`SAMPLE_COLUMNS`) of an `evaluate_pdms` result."""
    import pyarrow as pa

    arr = result["_arrays"]
    tokens = arr["tokens"]
    n = len(tokens)
    have = set(samples.column_names) if hasattr(samples, "column_names") else set(samples)
    index = {t: i for i, t in enumerate(table_column(samples, "sample_token").astype(str))}
    rows = np.array([index[t] for t in tokens], dtype=np.int64)

    def col(name):
        return pa.array(table_column(samples, name).astype(str)[rows].tolist() if name in have else [""] * n, pa.string())

    def f32(name):
        v = np.asarray(arr[name], np.float64)
        return pa.array(v.astype(np.float32), mask=~np.isfinite(v))

    return pa.table({
        "run": pa.array([run] * n, pa.string()),
        "split": pa.array([result.get("split", "")] * n, pa.string()),
        "protocol": pa.array(["pdms"] * n, pa.string()),
        "sample_token": pa.array(tokens, pa.string()),
        "scene_token": col("scene_token"), "scene_name": col("scene_name"), "city": col("city"),
        "evaluated": pa.array(np.asarray(arr["evaluated"], bool)),
        "horizon_s": pa.array(np.full(n, result["horizon_s"], np.float32)),
        **{k: f32(k) for k in (*SUBSCORES, "pdms")},
        "progress_m": f32("progress"), "ref_progress_m": f32("ref_progress"), "ref_pdms": f32("ref_pdms"),
    })


def format_table(rows: list[tuple[str, dict]]) -> str:
    """An aligned text table of PDMS results, one line per (name, result), percentages."""
    head = ["", "PDMS", "NC", "DAC", "TTC", "EP", "C", "ref PDMS", "horizon", "n"]
    lines = []
    for name, r in rows:
        p = r.get("pdms") or {}
        f = lambda v: "n/a" if v is None or not np.isfinite(v) else f"{100 * v:.1f}"
        lines.append([name, f(p.get("PDMS")), *(f(p.get(k)) for k in ("NC", "DAC", "TTC", "EP", "C")),
                      f((r.get("reference") or {}).get("PDMS")), f"{r.get('horizon_s', float('nan')):.1f} s",
                      str(r.get("n_evaluated", ""))])
    table = align_columns(head, lines)
    r0 = rows[0][1] if rows else {}
    note = (f"protocol pdms: NAVSIM v1.1's PDM score, non-reactive, over the planner's horizon "
            f"({r0.get('horizon_s', float('nan')):.1f} s at 10 Hz; NAVSIM's is 4 s); PDMS = NC x DAC x (5 TTC + 5 EP "
            "+ 2 C) / 12 per sample, means in %; ref PDMS: the PDM-Closed-like reference planner's own score; "
            "samples without a full GT future (the route) excluded")
    notes = [note] + [f"{name}: {r.get('n_samples')} samples, {r.get('n_excluded_no_full_future')} excluded"
                      for name, r in rows]
    return table + "\n\n" + "\n".join(notes)
