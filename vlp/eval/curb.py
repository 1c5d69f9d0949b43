"""Curb collision rate (BEV-Planner's CCR): the share of planned steps where the ego footprint
crosses a road boundary.

The boundaries are the lanes table's `kind == 'boundary'` polylines (the contour of the union of
road segments and lanes, as VAD's map class; ego frame of the sample, clipped to VAD's range
x in [-30, 30] m, y in [-15, 15] m: a waypoint beyond it is tested against no boundary). The
footprint is the ego rectangle of the collision metric (`CollisionConfig`, defaults
`vlp.core.contracts.EGO_*`: 4.084 m x 1.85 m centred 1.44 m ahead of the rear axle) *rotated* by the planned heading, the trajectory's tangent
(`footprint_headings`, as the collision metric's default), as BEV-Planner rotates its ego box by the planned yaw. A step counts when
any boundary segment meets the rectangle (boundary included), exact geometry, no grid. Horizons
aggregate like the collision rate (`aggregate_planning`); the GT trajectory's own rate is
reported beside it, since annotated drives touch the kerb too (parking, tight turns).
"""
from __future__ import annotations

import numpy as np

from vlp.eval.metrics import CollisionConfig, footprint_headings, table_column


def boundary_segments(lanes, sample_tokens) -> list[np.ndarray]:
    """Per sample (in `sample_tokens` order) its boundary segments `(S, 2, 2)` float64 (ego frame)."""
    out = [[] for _ in sample_tokens]
    if lanes is None:
        return [np.zeros((0, 2, 2)) for _ in sample_tokens]
    index = {str(t): i for i, t in enumerate(sample_tokens)}
    toks = table_column(lanes, "sample_token")
    kinds = table_column(lanes, "kind")
    pts = lanes.column("points").to_pylist() if hasattr(lanes, "column") else list(lanes["points"])
    for tok, kind, p in zip(toks, kinds, pts):
        i = index.get(str(tok))
        if i is None or kind != "boundary" or p is None or len(p) < 2:
            continue
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2)
        out[i].append(np.stack([p[:-1], p[1:]], axis=1))  # (K-1, 2, 2)
    return [np.concatenate(s) if s else np.zeros((0, 2, 2)) for s in out]


def segments_hit_boxes(seg: np.ndarray, centre: np.ndarray, yaw: np.ndarray, length: float, width: float,
                       eps: float = 1e-9) -> np.ndarray:
    """`(B, S)` bool: segment s meets rotated rectangle b (Liang-Barsky clipping in the box frame).

    `seg (S, 2, 2)`, `centre (B, 2)`, `yaw (B,)`."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]  # (B, 1)
    d0 = seg[None, :, 0] - centre[:, None]  # (B, S, 2)
    d1 = seg[None, :, 1] - centre[:, None]
    u0, v0 = d0[..., 0] * c + d0[..., 1] * s, -d0[..., 0] * s + d0[..., 1] * c  # (B, S)
    u1, v1 = d1[..., 0] * c + d1[..., 1] * s, -d1[..., 0] * s + d1[..., 1] * c
    t_lo = np.zeros(u0.shape)
    t_hi = np.ones(u0.shape)
    ok = np.ones(u0.shape, dtype=bool)
    for p0, p1, half in ((u0, u1, length / 2 + eps), (v0, v1, width / 2 + eps)):
        dp = p1 - p0
        for sign in (1.0, -1.0):  # sign * (p0 + t dp) <= half
            a, b = sign * dp, half - sign * p0
            parallel = a == 0
            ok &= ~(parallel & (b < 0))
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(parallel, 0.0, b / np.where(parallel, 1.0, a))
            t_hi = np.where(~parallel & (a > 0), np.minimum(t_hi, t), t_hi)
            t_lo = np.where(~parallel & (a < 0), np.maximum(t_lo, t), t_lo)
    return ok & (t_lo <= t_hi)


def curb_crossings(traj: np.ndarray, segments: list[np.ndarray], cfg=None, step_mask: np.ndarray | None = None) -> np.ndarray:
    """Per-step indicator `(N, T)`: the footprint along `traj (N, T, 2)` meets a boundary segment of its sample."""
    cfg = cfg or CollisionConfig()
    traj = np.asarray(traj, dtype=np.float64)
    N, T, _ = traj.shape
    yaw = footprint_headings(traj, cfg.min_heading_step, step_mask)  # (N, T)
    centre = traj + cfg.ego_front_offset * np.stack([np.cos(yaw), np.sin(yaw)], -1)  # (N, T, 2)
    out = np.zeros((N, T), dtype=bool)
    for i, seg in enumerate(segments):
        if len(seg) == 0:
            continue
        out[i] = segments_hit_boxes(seg, centre[i], yaw[i], cfg.ego_length, cfg.ego_width).any(1)
    if step_mask is not None:
        out &= np.asarray(step_mask, dtype=bool)
    return out
