"""The agents table: boxes, velocities (the devkit's `box_velocity`, vectorised) and futures in the
current ego frame; `in_range` is `vlp.core.contracts.in_range` over the build's range."""
from __future__ import annotations

import numpy as np

from data.nuscenes import check_coordinates
from data.tables.config import TablesConfig, fixed_list_array
from data.tables.log import BuildLog
from data.tables.samples import SampleOrder, future_in_frame
from data.geometry import quat_x_axis
from data.labels import category_to_detection_name
from vlp.core.contracts import in_range as agent_in_range


AGENT_TABLES = ("attribute", "category", "instance", "sample", "sample_annotation", "visibility")


def _check_chains(db, smp: SampleOrder, srow: np.ndarray, inst: np.ndarray, prev: np.ndarray, nxt: np.ndarray) -> None:
    """An annotation's `next` must name one of the same instance, in a later sample of the same scene,
    whose `prev` names it back (so no chain can loop). VLPError naming the first record broken."""
    T = "sample_annotation"
    a = np.flatnonzero(nxt >= 0)
    b = nxt[a]
    pos = smp.pos_of_row  # sample row -> output position (-1: in no scene's keyframe chain)
    scene = np.where(pos >= 0, smp.scene_of[np.maximum(pos, 0)], -1 - np.arange(len(pos)))  # orphans: each its own
    ts = db.floats("sample", "timestamp")
    checks = (
        (prev[b] != a, "next", lambda j: f"names {db.records[T][b[j]]['token']!r}, whose prev is "
                                         f"{db.records[T][b[j]].get('prev')!r}, not this annotation (an inconsistent chain)"),
        (inst[b] != inst[a], "next", lambda j: f"names {db.records[T][b[j]]['token']!r}, an annotation of another instance"),
        (scene[srow[b]] != scene[srow[a]], "next", lambda j: f"names {db.records[T][b[j]]['token']!r}, an annotation in "
                                                            "another scene's sample"),
        (ts[srow[b]] <= ts[srow[a]], "next", lambda j: f"names {db.records[T][b[j]]['token']!r}, whose sample is not "
                                                       "later (a cyclic or reversed chain)"),
    )
    for bad, fld, why in checks:
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            raise db.bad_field(T, int(a[j]), fld, why(j), int(bad.sum()))
    p = np.flatnonzero(prev >= 0)
    bad = nxt[prev[p]] != p
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise db.bad_field(T, int(p[j]), "prev", f"names {db.records[T][prev[p[j]]]['token']!r}, whose next is "
                      f"{db.records[T][prev[p[j]]].get('next')!r}, not this annotation (an inconsistent chain)", int(bad.sum()))


def box_velocity_global(trans: np.ndarray, times: np.ndarray, prev: np.ndarray, nxt: np.ndarray,
                        max_time_diff: float = 1.5) -> np.ndarray:
    """The devkit's `NuScenes.box_velocity`, vectorised: `(A, 3)` global velocity, NaN when undefined.

    trans `(A, 3)`, times `(A,)` seconds (the annotations' sample timestamps), prev/nxt `(A,)`
    annotation rows (-1 when absent). Centred difference when both neighbours exist (allowed gap
    2 * max_time_diff), one-sided at a chain end (gap max_time_diff), NaN when neither exists
    or the gap is larger.
    """
    a = np.arange(len(trans))
    has_p, has_n = prev >= 0, nxt >= 0
    first = np.where(has_p, prev, a)
    last = np.where(has_n, nxt, a)
    dt = times[last] - times[first]
    limit = np.where(has_p & has_n, 2 * max_time_diff, max_time_diff)
    ok = (has_p | has_n) & (dt <= limit) & (dt > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = (trans[last] - trans[first]) / np.where(ok, dt, 1.0)[:, None]
    return np.where(ok[:, None], v, np.nan)


def agents_table(db, smp: SampleOrder, cfg: TablesConfig, log: BuildLog):
    import pyarrow as pa

    T = "sample_annotation"
    n = len(db.records[T])
    if n == 0:  # valid (nuScenes' v1.0-test has none): an empty agents table, no ALP object prompts
        log.warn(f"{db.file(T)} holds no annotations: the agents table is empty, so there are no ALP object "
                 "prompts, no occupancy of objects and no collisions to count")
    srow = db.refs(T, "sample_token", "sample")
    pos = smp.pos_of_row[srow]
    kept = pos >= 0
    if not kept.all():
        log.warn(f"skipped {int((~kept).sum())} annotation(s) of samples outside every scene's keyframe chain")
    trans = db.floats(T, "translation", 3)
    size = db.floats(T, "size", 3)            # (w, l, h)
    if (size < 0).any():
        j = int(np.flatnonzero((size < 0).any(axis=1))[0])
        raise db.bad_field(T, j, "size", f"negative box size {db.records[T][j]['size']!r}", int((size < 0).any(axis=1).sum()))
    zero = (size == 0).any(axis=1)
    if zero.any():
        log.warn(f"{int(zero.sum())} of {n} annotations have a zero box size (first: token "
                 f"{db.records[T][int(np.flatnonzero(zero)[0])]['token']!r}); kept: such a box covers no "
                 "occupancy cell, so it counts in no collision")
    check_coordinates(db, T, "translation", trans)
    quat = db.quats(T, "rotation")
    pn_rows = db.refs(T, ["prev", "next"], T, allow_empty=True)  # one lookup pass for both
    prev, nxt = pn_rows[:n], pn_rows[n:]
    inst = db.refs(T, "instance_token", "instance")
    _check_chains(db, smp, srow, inst, prev, nxt)
    cat_of_inst = db.refs("instance", "category_token", "category")
    cat_names = db.strings("category", "name")
    cat = cat_of_inst[inst]
    n_lidar = db.floats(T, "num_lidar_pts").astype(np.int64)
    n_radar = db.floats(T, "num_radar_pts").astype(np.int64) if n and "num_radar_pts" in db.records[T][0] \
        else np.zeros(n, dtype=np.int64)
    vis_vals = db.values(T, "visibility_token") if n and "visibility_token" in db.records[T][0] else [""] * n
    vis_names = {r.get("token"): r.get("level", "") for r in db.records["visibility"]}
    vis_set = sorted(set(vis_vals), key=str)
    unknown_vis = {v for v in vis_set if v not in vis_names and v != ""}
    if unknown_vis:
        j = next(i for i, v in enumerate(vis_vals) if v in unknown_vis)
        raise db.bad_field(T, j, "visibility_token", f"visibility {vis_vals[j]!r} does not exist")
    vis_code = {v: k for k, v in enumerate(vis_set)}
    vis_idx = np.fromiter(map(vis_code.__getitem__, vis_vals), dtype=np.int64, count=n)
    vis_int_u = np.asarray([int(v) if str(v).isdigit() else -1 for v in vis_set], dtype=np.int8)
    vis_lvl_u = [vis_names.get(v, "") for v in vis_set]
    attr_names = {r.get("token"): r.get("name", "") for r in db.records["attribute"]}
    at_keys = list(map(tuple, db.values(T, "attribute_tokens"))) if n and "attribute_tokens" in db.records[T][0] \
        else [()] * n
    at_set = list(set(at_keys))
    bad_at = [k for k in at_set if any(a not in attr_names for a in k)]
    if bad_at:
        j = at_keys.index(bad_at[0])
        a = next(a for a in bad_at[0] if a not in attr_names)
        raise db.bad_field(T, j, "attribute_tokens", f"attribute {a!r} does not exist")
    at_code = {k: i for i, k in enumerate(at_set)}
    at_idx = np.fromiter(map(at_code.__getitem__, at_keys), dtype=np.int64, count=n)
    at_str_u = [",".join(attr_names[a] for a in k) for k in at_set]
    del vis_vals, at_keys
    db.release(T)  # every field is extracted: drop the ~1M record dicts (the largest share of memory)

    # velocity: devkit rule in global coordinates, NaN when undefined
    times = db.floats("sample", "timestamp")[srow] * 1e-6
    v_g = box_velocity_global(trans, times, prev, nxt, cfg.max_time_diff)
    nan_v = int(np.isnan(v_g[kept, 0]).sum())
    if nan_v:
        log.warn(f"{nan_v} of {int(kept.sum())} annotations have no velocity (no prev/next annotation within "
                 f"{cfg.max_time_diff} s): vx, vy are NaN")

    # keep annotations of kept samples, in output-sample order
    order = np.flatnonzero(kept)
    order = order[np.argsort(pos[order], kind="stable")]
    p = pos[order]
    R = smp.ego_R[p]                     # (A, 3, 3) current ego rotation
    et = smp.ego_t[p]                    # (A, 3)
    bx = quat_x_axis(quat)               # (n, 3) every box's x axis (global)
    loc = np.einsum("aji,aj->ai", R, trans[order] - et)                   # (A, 3)
    yaw = _rel_yaw(R, bx[order])
    v3 = v_g[order].copy()
    v3[:, 2] = 0.0
    v_e = np.einsum("aji,aj->ai", R, v3)                                   # (A, 3), NaN kept
    # future: the next chain, valid while it lands on the k-th next keyframe
    K = cfg.fut_steps
    chain = np.full((len(order), K), -1, dtype=np.int64)
    cur = nxt[order]
    for k in range(K):
        chain[:, k] = cur
        cur = np.where(cur >= 0, nxt[np.maximum(cur, 0)], -1)
    c0 = np.maximum(chain, 0)
    on_time = (chain >= 0) & (pos[c0] == smp.nextk[p]) & (smp.nextk[p] >= 0)
    fut, fmask = future_in_frame(trans[c0], on_time, R, et)               # (A, K, 3), (A, K)
    fx = bx[c0]                                                            # (A, K, 3) future boxes' x axes
    fyaw = np.arctan2(np.einsum("aj,akj->ak", R[:, :, 1], fx), np.einsum("aj,akj->ak", R[:, :, 0], fx))
    fyaw = np.where(fmask, fyaw, 0.0)
    in_range = agent_in_range(loc[:, 0], loc[:, 1], n_lidar[order] + n_radar[order], cfg.x_range, cfg.y_range)
    labels_by_cat = pa.array([category_to_detection_name(c) for c in cat_names], pa.string())
    cat_o = pa.array(cat[order])
    take = lambda arr, idx: arr.take(pa.array(idx))  # noqa: E731  (C-speed gathers)
    return pa.table({
        "token": take(db.token_array(T), order),
        "sample_token": take(db.token_array("sample"), srow[order]),
        "instance_token": take(db.token_array("instance"), inst[order]),
        "category": pa.array(cat_names, pa.string()).take(cat_o),
        "label": labels_by_cat.take(cat_o),
        "attributes": take(pa.array(at_str_u, pa.string()), at_idx[order]),
        "x": pa.array(loc[:, 0].astype(np.float32)),
        "y": pa.array(loc[:, 1].astype(np.float32)),
        "z": pa.array(loc[:, 2].astype(np.float32)),
        "l": pa.array(size[order, 1].astype(np.float32)),
        "w": pa.array(size[order, 0].astype(np.float32)),
        "h": pa.array(size[order, 2].astype(np.float32)),
        "yaw": pa.array(yaw.astype(np.float32)),
        "vx": pa.array(v_e[:, 0].astype(np.float32)),
        "vy": pa.array(v_e[:, 1].astype(np.float32)),
        "num_lidar_pts": pa.array(n_lidar[order].astype(np.int32)),
        "num_radar_pts": pa.array(n_radar[order].astype(np.int32)),
        "visibility": pa.array(vis_int_u[vis_idx[order]]),
        "visibility_level": take(pa.array(vis_lvl_u, pa.string()), vis_idx[order]),
        "fut_traj": fixed_list_array(fut[..., :2].astype(np.float32), K, 2),
        "fut_yaw": fixed_list_array(fyaw.astype(np.float32), K),
        "fut_mask": fixed_list_array(fmask, K),
        "in_range": pa.array(in_range),
    })


def _rel_yaw(R: np.ndarray, box_x: np.ndarray) -> np.ndarray:
    """Yaw of a box (its global x axis `(N, 3)`) in the frames R `(N, 3, 3)`: atan2(ey . bx, ex . bx)."""
    ex, ey = R[:, :, 0], R[:, :, 1]
    return np.arctan2((ey * box_x).sum(-1), (ex * box_x).sum(-1))
