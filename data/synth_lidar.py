"""A ray-cast 32-beam LIDAR_TOP for the synthetic world (its `samples/LIDAR_TOP/*.pcd.bin`).

The beams (nuScenes' HDL-32E-like layout): 32 lasers at elevations evenly spaced from
`elev_bottom` (-30 deg, ring 0) to `elev_top` (+10 deg, ring 31), fired at `azimuth_steps`
(512, 0.70 deg; nuScenes has ~1,080) evenly spaced azimuths over a full turn starting along the
lidar's +x. Each ray returns its first hit within `max_range` (70 m) among

- the ground plane z = 0 (the ego frame's z = 0: the synthetic world is flat),
- the objects present at the keyframe (the annotated boxes and every other object the
  renderer draws: parked cars, walkers, cyclists, static objects), as boxes standing on the ground,
- the traffic lights' poles and housings (the renderer's boxes, data/synth_render.py),

or nothing (the sky, or too far). The lidar turns instantly: every ray sees the world at the
keyframe's timestamp (no motion distortion), and ranges are exact (no noise), so depth
targets built from these points match the rendered geometry exactly. Intensity (0..100) is
`100 * reflectivity * |cos(incidence)|`: reflectivity 0.15 for the ground, 0.5 for objects
and lights. Output: `(P, 5)` float32 x, y, z, intensity, ring in the LIDAR_TOP frame
(data/lidar.py has the file format); rays without a return give no point.

Boxes are tested only against the rays whose azimuth lies in the box's angular extent seen
from the lidar, so the cost grows with the objects' apparent size, not rays x boxes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LidarConfig:
    beams: int = 32                # lasers (rings)
    elev_bottom: float = -30.0     # deg, ring 0
    elev_top: float = 10.0         # deg, ring beams-1
    azimuth_steps: int = 512       # rays per laser per turn
    max_range: float = 70.0        # m
    ground_reflectivity: float = 0.15
    object_reflectivity: float = 0.5


def ray_directions(cfg: LidarConfig) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions `(A, B, 3)` in the lidar frame (azimuth-major: firing order) and ring `(A, B)`."""
    el = np.radians(np.linspace(cfg.elev_bottom, cfg.elev_top, cfg.beams))           # (B,)
    az = 2 * np.pi * np.arange(cfg.azimuth_steps) / cfg.azimuth_steps                # (A,)
    d = np.stack([np.cos(el)[None] * np.cos(az)[:, None], np.cos(el)[None] * np.sin(az)[:, None],
                  np.broadcast_to(np.sin(el)[None], (len(az), len(el)))], axis=-1)
    return d, np.broadcast_to(np.arange(cfg.beams)[None], (len(az), len(el)))


def _ramp(counts: np.ndarray) -> np.ndarray:
    """0..n-1 for each n in counts, concatenated: [2, 3] -> [0, 1, 0, 1, 2]."""
    first = np.cumsum(counts) - counts
    return np.arange(int(counts.sum())) - np.repeat(first, counts)


def cast(origin: np.ndarray, R_lidar: np.ndarray, centres: np.ndarray, sizes: np.ndarray, yaws: np.ndarray,
         cfg: LidarConfig = LidarConfig()) -> np.ndarray:
    """One sweep. origin `(3,)` world position of the lidar (z above the ground z = 0), R_lidar
    `(3, 3)` lidar -> world rotation (yaw only), boxes: centres `(N, 3)` world (at half height),
    sizes `(N, 3)` (w, l, h), yaws `(N,)`. -> `(P, 5)` float32 x, y, z, intensity, ring (lidar frame)."""
    origin = np.asarray(origin, float)
    d_l, ring = ray_directions(cfg)
    A, B = cfg.azimuth_steps, cfg.beams
    d_l, ring = d_l.reshape(-1, 3), ring.reshape(-1)                                  # ray r = a * B + b
    d_w = d_l @ np.asarray(R_lidar, float).T                                          # (A*B, 3) world
    # ground plane
    with np.errstate(divide="ignore"):
        t_best = np.where(d_w[:, 2] < 0, -origin[2] / d_w[:, 2], np.inf)
    cos_best = np.abs(d_w[:, 2])
    refl = np.full(len(d_w), cfg.ground_reflectivity)
    # boxes: only those that can be within range, only the rays in their azimuth extent
    centres, sizes, yaws = (np.asarray(a, float) for a in (centres, sizes, yaws))
    if len(centres):
        rel = centres - origin
        radius = 0.5 * np.hypot(sizes[:, 0], sizes[:, 1])                              # footprint's circle
        near = np.hypot(rel[:, 0], rel[:, 1])
        keep = (near - radius < cfg.max_range) & (near > radius + 1e-3)  # the lidar is never inside a box
        rel, sizes, yaws, radius, near = rel[keep], sizes[keep], yaws[keep], radius[keep], near[keep]
    if len(centres) and len(rel):
        c, s = np.cos(yaws), np.sin(yaws)
        # azimuth extent in the lidar frame: the centre's azimuth +- the half-angle of the bounding circle
        rel_l = rel @ np.asarray(R_lidar, float)                                      # (N, 3) lidar frame
        az_c = np.arctan2(rel_l[:, 1], rel_l[:, 0])
        half = np.arcsin(np.clip(radius / near, 0.0, 1.0))
        step = 2 * np.pi / A
        j_lo = np.ceil((az_c - half) / step).astype(np.int64)
        j_hi = np.floor((az_c + half) / step).astype(np.int64)
        n_col = np.maximum(j_hi - j_lo + 1, 0)
        # elevation extent: from the bottom seen at the nearest distance to the top at the nearest
        # (top above the lidar) or farthest (below) distance
        d_min, d_max = np.maximum(near - radius, 1e-3), near + radius
        bottom, top = rel[:, 2] - sizes[:, 2] / 2, rel[:, 2] + sizes[:, 2] / 2
        e_lo = np.arctan2(bottom, np.where(bottom < 0, d_min, d_max))
        e_hi = np.arctan2(top, np.where(top > 0, d_min, d_max))
        e0, de = np.radians(cfg.elev_bottom), np.radians(cfg.elev_top - cfg.elev_bottom) / max(B - 1, 1)
        b_lo = np.clip(np.ceil((e_lo - e0) / de - 1e-9), 0, B).astype(np.int64)
        b_hi = np.clip(np.floor((e_hi - e0) / de + 1e-9), -1, B - 1).astype(np.int64)
        n_beam = np.maximum(b_hi - b_lo + 1, 0)
        n_col = np.where(n_beam > 0, n_col, 0)
        box = np.repeat(np.arange(len(rel)), n_col)                                   # (C,) one per (box, column)
        col = (np.repeat(j_lo, n_col) + _ramp(n_col)) % A
        reps = n_beam[box]
        beam = np.repeat(b_lo[box], reps) + _ramp(reps)                               # (C',) one per (box, ray)
        ray = np.repeat(col, reps) * B + beam
        box = np.repeat(box, reps)
        # slab test in each box's frame (origin at the box centre, x along its yaw)
        cb, sb = c[box], s[box]
        dw = d_w[ray]
        o = -rel[box]                                                                 # lidar in box-centred world axes
        ob = np.stack([cb * o[:, 0] + sb * o[:, 1], -sb * o[:, 0] + cb * o[:, 1], o[:, 2]], axis=1)
        db = np.stack([cb * dw[:, 0] + sb * dw[:, 1], -sb * dw[:, 0] + cb * dw[:, 1], dw[:, 2]], axis=1)
        hb = 0.5 * sizes[box][:, [1, 0, 2]]                                           # half l, w, h
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-hb - ob) / db, (hb - ob) / db
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        axis = np.argmax(tmin, axis=1)
        t_near = tmin.max(axis=1)
        hit = (t_near <= tmax.min(axis=1)) & (t_near > 0) & np.isfinite(t_near)
        ray, t_near, cos_hit = ray[hit], t_near[hit], np.abs(db[hit, axis[hit]])
        t_box = np.full(len(d_w), np.inf)
        np.minimum.at(t_box, ray, t_near)
        won = t_near == t_box[ray]
        closer = t_box < t_best
        t_best = np.where(closer, t_box, t_best)
        cos_box = np.zeros(len(d_w))
        cos_box[ray[won]] = cos_hit[won]
        cos_best = np.where(closer, cos_box, cos_best)
        refl = np.where(closer, cfg.object_reflectivity, refl)
    ok = t_best <= cfg.max_range
    xyz = d_l[ok] * t_best[ok, None]
    inten = np.round(100.0 * refl[ok] * cos_best[ok])
    return np.concatenate([xyz, inten[:, None], ring[ok, None]], axis=1).astype(np.float32)
