"""Past-only ego motion of each keyframe: the samples table's ego_status, can_bus and history.

Every value of a keyframe comes from its own ego pose and earlier ones, never from a later
pose. The past poses of a keyframe are those of its scene with an earlier timestamp: the
previous keyframes' ego poses (LIDAR_TOP keyframes) and, where the dataroot has them, the
ego poses of the LIDAR_TOP sweeps (non-keyframe sample_data, 20 Hz on real nuScenes; the
synthetic world writes keyframes only).

With P0 the keyframe's pose at t0 (current ego frame: rotation R0, x forward, y left):

- P1 = the latest past pose with t1 <= t0 - `min_gap` (0.1 s), at most `max_dt` before t0.
  On keyframes only this is the previous keyframe (0.5 s); with sweeps, one ~0.1 s back.
  velocity  v  = R0^T (p0 - p1) / (t0 - t1)          (vx, vy; z dropped)
  yaw_rate     = wrap(yaw0 - yaw1) / (t0 - t1)         (rad/s, + = turning left)
  `ego_status_valid` is false where no P1 exists (a scene's first keyframe without earlier
  sweeps): then every value below is 0.
- P2 = the latest past pose with t2 <= t1 - `min_gap`, at most `max_dt` before t1.
  acceleration a = R0^T (v01 - v12) / ((t0 - t2) / 2), v01 and v12 the global velocities of
  the two intervals (a central difference of the two, centred between them); 0 without P2.
- pose delta (dx, dy, dyaw): from the previous keyframe's ego pose Pp to P0, in the previous
  ego frame: (dx, dy) = first two of Rp^T (p0 - pp), dyaw = wrap(yaw0 - yawp); i.e. where the
  ego is now, seen from where it was at the previous keyframe (forward motion -> dx > 0, a left
  turn -> dyaw > 0). 0 at a scene's first keyframe (sweeps do not enter the delta: it is the
  motion between the two keyframes whose BEVs a temporal model aligns).

Columns (float32 unless stated; see docs/contracts.md):
- `ego_status` (6): vx, vy, ax, ay, yaw_rate, speed (speed = |(vx, vy)|), the old layout.
- `can_bus` (9): speed, ax, ay, yaw_rate, dx, dy, dyaw, vx, vy.
- `ego_status_valid` (bool).
- `ego_hist_traj` (4 x 2) + `ego_hist_mask` (4, bool): the ego positions of the previous 4
  keyframes in the current ego frame, index k = the (k+1)-th previous keyframe (nearest first,
  as ego_fut_traj's index k is the (k+1)-th next); 0 and mask false before the scene start.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.geometry import matrix_yaw, wrap_angle

CAN_BUS_FIELDS = ("speed", "ax", "ay", "yaw_rate", "dx", "dy", "dyaw", "vx", "vy")
EGO_STATUS_FIELDS = ("vx", "vy", "ax", "ay", "yaw_rate", "speed")


@dataclass
class EgoMotion:
    ego_status: np.ndarray   # (S, 6) float64
    can_bus: np.ndarray      # (S, 9)
    valid: np.ndarray        # (S,) bool
    hist_traj: np.ndarray    # (S, H, 2)
    hist_mask: np.ndarray    # (S, H) bool


def _latest_before(key_t: np.ndarray, key_scene: np.ndarray, pool_t: np.ndarray, pool_scene: np.ndarray,
                   limit_t: np.ndarray, max_dt_us: int) -> np.ndarray:
    """Index into the pool (sorted by scene, time) of the latest pose of each query's scene with
    time <= limit_t and >= key_t - max_dt_us; -1 when none."""
    # times relative to each scene's first pose keep scene * 2^40 + t inside int64
    big = np.iinfo(np.int64).max
    first = np.full(int(max(pool_scene.max(initial=-1), key_scene.max(initial=-1))) + 1, big, np.int64)
    np.minimum.at(first, pool_scene, pool_t)
    t_min = np.where(first == big, 0, first)
    span = np.int64(1) << 40
    pool_key = pool_scene * span + (pool_t - t_min[pool_scene])
    rel = np.clip(limit_t - t_min[key_scene], -1, span - 1)  # -1: before every pose of the scene
    j = np.searchsorted(pool_key, key_scene * span + rel, side="right") - 1
    jc = np.maximum(j, 0)
    ok = (j >= 0) & (rel >= 0)
    if not len(pool_t):
        return np.full(len(key_t), -1, np.int64)
    ok &= (pool_scene[jc] == key_scene) & (key_t - pool_t[jc] <= max_dt_us)
    return np.where(ok, j, -1)


def past_ego_motion(t: np.ndarray, R: np.ndarray, ts: np.ndarray, scene: np.ndarray, prev: np.ndarray,
                    sweep_t: np.ndarray, sweep_R: np.ndarray, sweep_ts: np.ndarray, sweep_scene: np.ndarray,
                    hist_steps: int = 4, min_gap: float = 0.1, max_dt: float = 1.5) -> EgoMotion:
    """Keyframes: global translation t `(S, 3)`, rotation R `(S, 3, 3)`, pose time ts `(S,)` (int us),
    scene id `(S,)`, prev `(S,)` (row of the previous keyframe, -1 at a scene start). Sweeps: the
    same for the extra past poses (any number, any order, possibly 0). -> EgoMotion."""
    s = len(t)
    ts = np.asarray(ts, np.int64)
    pool_t = np.concatenate([t, sweep_t.reshape(-1, 3)])
    pool_R = np.concatenate([R, sweep_R.reshape(-1, 3, 3)])
    pool_ts = np.concatenate([ts, np.asarray(sweep_ts, np.int64)])
    pool_sc = np.concatenate([np.asarray(scene, np.int64), np.asarray(sweep_scene, np.int64)])
    order = np.lexsort((pool_ts, pool_sc))
    pool_t, pool_R, pool_ts, pool_sc = pool_t[order], pool_R[order], pool_ts[order], pool_sc[order]
    pool_yaw = matrix_yaw(pool_R)
    gap, mdt = int(round(min_gap * 1e6)), int(round(max_dt * 1e6))
    sc = np.asarray(scene, np.int64)
    j1 = _latest_before(ts, sc, pool_ts, pool_sc, ts - gap, mdt)
    valid = j1 >= 0
    i1 = np.maximum(j1, 0)
    t1 = np.where(valid, pool_ts[i1], ts)
    j2 = np.where(valid, _latest_before(t1, sc, pool_ts, pool_sc, t1 - gap, mdt), -1)
    acc_ok = j2 >= 0
    i2 = np.maximum(j2, 0)
    t2 = np.where(acc_ok, pool_ts[i2], t1)

    yaw = matrix_yaw(R)
    dt01 = np.where(valid, (ts - t1) * 1e-6, 1.0)
    dt12 = np.where(acc_ok, (t1 - t2) * 1e-6, 1.0)
    v01 = np.where(valid[:, None], (t - pool_t[i1]) / dt01[:, None], 0.0)          # (S, 3) global
    v12 = np.where(acc_ok[:, None], (pool_t[i1] - pool_t[i2]) / dt12[:, None], 0.0)
    half = np.where(acc_ok, (ts - t2) * 0.5e-6, 1.0)
    a_g = np.where(acc_ok[:, None], (v01 - v12) / half[:, None], 0.0)
    v01[:, 2] = 0.0
    a_g[:, 2] = 0.0
    v_e = np.einsum("sji,sj->si", R, v01)                                           # (S, 3) ego frame
    a_e = np.einsum("sji,sj->si", R, a_g)
    yaw_rate = np.where(valid, wrap_angle(yaw - pool_yaw[i1]) / dt01, 0.0)
    speed = np.linalg.norm(v_e[:, :2], axis=1)

    has_p = np.asarray(prev) >= 0
    pc = np.maximum(prev, 0)
    d = np.einsum("sji,sj->si", R[pc], t - t[pc])                                   # (S, 3) previous ego frame
    d = np.where(has_p[:, None], d, 0.0)
    dyaw = np.where(has_p, wrap_angle(yaw - yaw[pc]), 0.0)

    hist = np.full((s, hist_steps), -1, np.int64)
    cur = np.asarray(prev, np.int64)
    for k in range(hist_steps):
        hist[:, k] = cur
        cur = np.where(cur >= 0, prev[np.maximum(cur, 0)], -1)
    hmask = hist >= 0
    rel = np.einsum("sji,skj->ski", R, t[np.maximum(hist, 0)] - t[:, None, :])     # (S, H, 3) current ego frame
    hist_xy = np.where(hmask[..., None], rel[..., :2], 0.0)

    status = np.stack([v_e[:, 0], v_e[:, 1], a_e[:, 0], a_e[:, 1], yaw_rate, speed], axis=1)
    can = np.stack([speed, a_e[:, 0], a_e[:, 1], yaw_rate, d[:, 0], d[:, 1], dyaw, v_e[:, 0], v_e[:, 1]], axis=1)
    return EgoMotion(ego_status=status, can_bus=can, valid=valid, hist_traj=hist_xy, hist_mask=hmask)
