"""Scenes and keyframe samples: their order, keyframe sample_data, and the samples table.

Ego future: the ego poses of the next 6 keyframes via `sample.next`; mask 0 past the scene end.
Command: VAD's rule on the last valid future point (`command_ids`). Ego motion, past only:
`data/ego_status.py`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from data.tables.config import COMMANDS, TablesConfig, fixed_list_array
from data.tables.log import BuildLog
from data.nuscenes import CAMERAS, LIDAR, LOCATIONS, ROUTE_COMMANDS_FILE, STOP_POINTS_FILE, check_coordinates
from data.splits import SPLITS_META_KEY, SPLITS_SOURCE_META_KEY, check_split_lists, load_split_lists, scene_split_names
from data.geometry import make_transform, matrix_yaw, quat_to_matrix
from data.ego_status import CAN_BUS_FIELDS, past_ego_motion


@dataclass
class SampleOrder:
    rows: np.ndarray          # (S,) row in db sample table, in output order
    scene_of: np.ndarray      # (S,) scene row
    frame_idx: np.ndarray     # (S,)
    nextk: np.ndarray         # (S, K) output positions of the k-th next keyframe, -1 past the end
    prev: np.ndarray          # (S,) output position of the previous keyframe, -1 at the start
    pos_of_row: np.ndarray    # (n_sample_rows,) output position, -1 for dropped samples
    ego_t: np.ndarray = field(default=None)  # (S, 3) LIDAR_TOP keyframe ego translation (global)
    ego_q: np.ndarray = field(default=None)  # (S, 4)
    ego_R: np.ndarray = field(default=None)  # (S, 3, 3)
    lidar_sd: np.ndarray = field(default=None)  # (S,) sample_data row of LIDAR_TOP


@dataclass
class _Scenes:
    names: list[str]
    tokens: list[str]
    location: list[str]   # per scene row
    city: list[str]
    split: list[str]
    lists: dict | None
    lists_source: str


def scene_info(db, log: BuildLog) -> _Scenes:
    names = db.strings("scene", "name")
    tokens = db.strings("scene", "token")
    db.index("scene")
    if len(set(names)) != len(names):
        seen: dict = {}
        for j, nm in enumerate(names):
            if nm in seen:
                raise VLPError(f"{db.file('scene')}: token {tokens[j]!r} field 'name': duplicate scene name {nm!r} "
                               f"(also token {tokens[seen[nm]]!r}); scene names identify scenes in the splits")
            seen[nm] = j
    if db.records.get("map"):
        log_tokens = set(db.strings("log", "token"))
        for i, m in enumerate(db.records["map"]):
            lt = m.get("log_tokens") if isinstance(m, dict) else None
            if not isinstance(lt, list):
                raise db.bad_field("map", i, "log_tokens", f"expected a list of log tokens, got {lt!r}")
            gone = [t for t in lt if t not in log_tokens]
            if gone:
                raise db.bad_field("map", i, "log_tokens", f"log {gone[0]!r} does not exist" +
                              (f" ({len(gone)} tokens like this)" if len(gone) > 1 else ""))
    log_rows = db.refs("scene", "log_token", "log")
    locs_by_log = db.strings("log", "location")
    location = [locs_by_log[i] for i in log_rows]
    for j, loc in enumerate(location):
        if loc not in LOCATIONS:
            lr = int(log_rows[j])
            n_bad = sum(1 for l in location if l not in LOCATIONS)
            raise VLPError(f"{db.file('log')}: token {db.records['log'][lr]['token']!r} field 'location': "
                           f"unknown location {loc!r} (scene {names[j]!r}; known: {', '.join(LOCATIONS)})"
                           + (f" ({n_bad} scenes like this)" if n_bad > 1 else ""))
    city = [LOCATIONS[l] for l in location]
    own = db.dataroot / db.version / "vlp_splits.json"
    try:
        lists, source = load_split_lists(db.dataroot, db.version)
    except VLPError as e:
        if own.is_file():  # the dataset's own lists are damaged: not a missing file to work around
            raise
        lists = None
        err = e
    if lists is not None:
        check_split_lists(lists, source, names if Path(source) == own else None)
    try:
        if lists is None:
            raise err
        split = scene_split_names(names, lists, db.version)
        unlisted = sum(1 for s in split if not s)
        if unlisted:
            log.warn(f"{unlisted} of {len(names)} scenes are in no split of {source}; their split is ''")
    except VLPError as e:
        log.warn(f"{e}; the split column is '' for every scene")
        lists, source, split = None, "", [""] * len(names)
    return _Scenes(names, tokens, location, city, split, lists, source)


def order_samples(db, scenes: _Scenes, cfg: TablesConfig, log: BuildLog) -> SampleOrder:
    """Walk each scene's keyframe chain (first_sample_token, sample.next) -> output order."""
    n_rows = len(db.records["sample"])
    scene_of_row = db.refs("sample", "scene_token", "scene")
    nxt_row = db.refs("sample", "next", "sample", allow_empty=True)
    sidx = db.index("sample")
    first = db.values("scene", "first_sample_token")
    ts = db.floats("sample", "timestamp")
    if (ts < 0).any():
        j = int(np.flatnonzero(ts < 0)[0])
        raise db.bad_field("sample", j, "timestamp", f"negative timestamp {db.records['sample'][j]['timestamp']!r} "
                      "(microseconds since the epoch)", int((ts < 0).sum()))
    rows: list[int] = []
    scene_of: list[int] = []
    frame: list[int] = []
    empty: list[str] = []
    for j, tok in enumerate(first):
        if tok == "" or tok is None:
            empty.append(scenes.names[j])
            continue
        if tok not in sidx:
            raise VLPError(f"{db.file('scene')}: token {scenes.tokens[j]!r} field 'first_sample_token': "
                           f"sample {tok!r} does not exist")
        r = sidx[tok]
        k = 0
        while r >= 0:
            if scene_of_row[r] != j:
                rec = db.records["sample"][r]
                raise VLPError(f"{db.file('sample')}: token {rec['token']!r} field 'scene_token': the sample is "
                               f"in the keyframe chain of scene {scenes.names[j]!r} but names another scene")
            if k > n_rows:
                raise VLPError(f"{db.file('sample')}: scene {scenes.names[j]!r}: the sample.next chain has a cycle")
            rows.append(r)
            scene_of.append(j)
            frame.append(k)
            k += 1
            nr = int(nxt_row[r])
            if nr >= 0 and ts[nr] <= ts[r]:
                rec = db.records["sample"][nr]
                raise VLPError(f"{db.file('sample')}: token {rec['token']!r} field 'timestamp': {rec['timestamp']!r} is "
                               f"{'equal to' if ts[nr] == ts[r] else 'before'} the timestamp of the keyframe before it "
                               f"({db.records['sample'][r]['token']!r}, {db.records['sample'][r]['timestamp']!r}) in "
                               f"scene {scenes.names[j]!r}; keyframes follow each other in time")
            r = nr
    if empty:
        log.warn(f"skipped {len(empty)} empty scene(s) with no keyframes: {', '.join(empty[:5])}"
                 + (" ..." if len(empty) > 5 else ""))
    rows_a = np.asarray(rows, dtype=np.int64)
    pos_of_row = np.full(n_rows, -1, dtype=np.int64)
    pos_of_row[rows_a] = np.arange(len(rows_a))
    if len(rows_a) != len(set(rows)):
        raise VLPError(f"{db.file('sample')}: some samples lie in the keyframe chains of several scenes")
    orphans = n_rows - len(rows_a)
    if orphans:
        log.warn(f"skipped {orphans} sample(s) that no scene's keyframe chain reaches")
    s = len(rows_a)
    nxt = np.where(nxt_row[rows_a] >= 0, pos_of_row[np.maximum(nxt_row[rows_a], 0)], -1)
    nextk = np.full((s, cfg.fut_steps), -1, dtype=np.int64)
    cur = nxt
    for k in range(cfg.fut_steps):
        nextk[:, k] = cur
        cur = np.where(cur >= 0, nxt[np.maximum(cur, 0)], -1)
    prev = np.full(s, -1, dtype=np.int64)
    has = nxt >= 0
    prev[nxt[has]] = np.flatnonzero(has)
    return SampleOrder(rows=rows_a, scene_of=np.asarray(scene_of, dtype=np.int64),
                    frame_idx=np.asarray(frame, dtype=np.int64), nextk=nextk, prev=prev, pos_of_row=pos_of_row)


@dataclass
class KeyframeSampleData:
    rows: np.ndarray      # keyframe sample_data rows (kept samples only)
    pos: np.ndarray       # output sample position of each
    channel: list[str]
    ego_t: np.ndarray     # (n, 3)
    ego_q: np.ndarray     # (n, 4)
    cs_rows: np.ndarray   # calibrated_sensor row


def keyframe_sample_data(db, smp: SampleOrder, log: BuildLog) -> KeyframeSampleData:
    key = np.asarray(db.values("sample_data", "is_key_frame"), dtype=bool)
    rows = np.flatnonzero(key)
    srow = db.refs("sample_data", "sample_token", "sample", rows=rows)
    pos = smp.pos_of_row[srow]
    keep = pos >= 0
    rows, pos = rows[keep], pos[keep]
    cs = db.refs("sample_data", "calibrated_sensor_token", "calibrated_sensor", rows=rows)
    sensor_of_cs = db.refs("calibrated_sensor", "sensor_token", "sensor")
    channels = db.strings("sensor", "channel")
    channel = [channels[sensor_of_cs[c]] for c in cs]
    wanted = set(CAMERAS) | {LIDAR}
    sel = np.asarray([c in wanted for c in channel], dtype=bool)
    rows, pos, cs = rows[sel], pos[sel], cs[sel]
    channel = [c for c, k in zip(channel, sel) if k]
    ep = db.refs("sample_data", "ego_pose_token", "ego_pose", rows=rows)
    ego_t = db.floats("ego_pose", "translation", 3, rows=ep)
    check_coordinates(db, "ego_pose", "translation", ego_t, rows=ep)
    ego_q = db.quats("ego_pose", "rotation", rows=ep)
    # the sample's ego frame: its LIDAR_TOP keyframe
    s = len(smp.rows)
    is_lidar = np.asarray([c == LIDAR for c in channel], dtype=bool)
    lid = np.flatnonzero(is_lidar)
    counts = np.bincount(pos[lid], minlength=s)
    if (counts == 0).any():
        p = int(np.flatnonzero(counts == 0)[0])
        tok = db.records["sample"][smp.rows[p]]["token"]
        raise VLPError(f"{db.file('sample_data')}: sample {tok!r} has no LIDAR_TOP keyframe "
                       f"(field 'sample_token'; {int((counts == 0).sum())} samples like this); "
                       "the ego frame is the LIDAR_TOP keyframe's ego pose")
    if (counts > 1).any():
        p = int(np.flatnonzero(counts > 1)[0])
        tok = db.records["sample"][smp.rows[p]]["token"]
        raise VLPError(f"{db.file('sample_data')}: sample {tok!r} has {counts[p]} LIDAR_TOP keyframes "
                       "(field 'is_key_frame'); expected one")
    lidar_sd = np.empty(s, dtype=np.int64)
    lidar_sd[pos[lid]] = lid
    smp.lidar_sd = lidar_sd
    smp.ego_t = ego_t[lidar_sd]
    smp.ego_q = ego_q[lidar_sd]
    smp.ego_R = quat_to_matrix(smp.ego_q)
    return KeyframeSampleData(rows=rows, pos=pos, channel=channel, ego_t=ego_t, ego_q=ego_q, cs_rows=cs)


def samples_table(db, scenes: _Scenes, smp: SampleOrder, sd: KeyframeSampleData, cfg: TablesConfig, log: BuildLog):
    import json

    import pyarrow as pa

    s = len(smp.rows)
    ts = db.floats("sample", "timestamp").astype(np.int64)[smp.rows]
    R, t = smp.ego_R, smp.ego_t
    fut, mask = future_in_frame(t[smp.nextk.clip(0)], smp.nextk >= 0, R, t)  # (S,K,3), (S,K)
    fut_xy = fut[..., :2]
    n_valid = mask.sum(axis=1)
    last = np.where((n_valid > 0)[:, None], fut_xy[np.arange(s), np.maximum(n_valid - 1, 0)], 0.0)  # (S, 2)
    cmd_id = command_ids(last[:, 1], cfg.command_threshold)
    yaw = matrix_yaw(R)
    prev, nxt = smp.prev, smp.nextk[:, 0]
    has_p, has_n = prev >= 0, nxt >= 0
    ego = _past_ego_motion(db, smp, sd, cfg)
    lid_rows = sd.rows[smp.lidar_sd]
    lidar2ego = make_transform(db.quats("calibrated_sensor", "rotation", rows=sd.cs_rows[smp.lidar_sd]),
                               db.floats("calibrated_sensor", "translation", 3, rows=sd.cs_rows[smp.lidar_sd]))

    sample_tok = np.asarray(db.strings("sample", "token"), dtype=object)[smp.rows]
    prev_tok = np.where(has_p, sample_tok[np.maximum(prev, 0)], "")
    next_tok = np.where(has_n, sample_tok[np.maximum(nxt, 0)], "")
    stop_gap = _stop_gaps(db, sample_tok)
    sc = smp.scene_of
    col = lambda lst: [lst[i] for i in sc]  # noqa: E731
    table = pa.table({
        "sample_token": pa.array(sample_tok.tolist(), pa.string()),
        "scene_token": pa.array(col(scenes.tokens), pa.string()),
        "scene_name": pa.array(col(scenes.names), pa.string()),
        "location": pa.array(col(scenes.location), pa.string()),
        "city": pa.array(col(scenes.city), pa.string()),
        "split": pa.array(col(scenes.split), pa.string()),
        "timestamp": pa.array(ts, pa.int64()),
        "frame_idx": pa.array(smp.frame_idx.astype(np.int32)),
        "ego_translation": fixed_list_array(t.astype(np.float64), 3),
        "ego_rotation": fixed_list_array(smp.ego_q.astype(np.float64), 4),
        "ego_yaw": pa.array(yaw.astype(np.float64)),
        "ego_fut_traj": fixed_list_array(np.where(mask[..., None], fut_xy, 0.0).astype(np.float32), cfg.fut_steps, 2),
        "ego_fut_mask": fixed_list_array(mask, cfg.fut_steps),
        "command": pa.array([COMMANDS[i] for i in cmd_id], pa.string()),
        "command_id": pa.array(cmd_id.astype(np.int8)),
        "route_command_id": pa.array(_route_command_ids(db, sample_tok).astype(np.int8)),
        "stop_gap_m": pa.array(stop_gap, pa.float32(), mask=np.isnan(stop_gap)),
        "fut_valid": pa.array(mask.all(axis=1)),
        "ego_status": fixed_list_array(ego.ego_status.astype(np.float32), 6),
        "ego_status_valid": pa.array(ego.valid),
        "can_bus": fixed_list_array(ego.can_bus.astype(np.float32), len(CAN_BUS_FIELDS)),
        "ego_hist_traj": fixed_list_array(ego.hist_traj.astype(np.float32), cfg.hist_steps, 2),
        "ego_hist_mask": fixed_list_array(ego.hist_mask, cfg.hist_steps),
        "prev_sample_token": pa.array(prev_tok.tolist(), pa.string()),
        "next_sample_token": pa.array(next_tok.tolist(), pa.string()),
        "lidar_sample_data_token": pa.array(
            [db.records["sample_data"][sd.rows[i]]["token"] for i in smp.lidar_sd], pa.string()),
        "lidar_filename": pa.array(db.values("sample_data", "filename", rows=lid_rows), pa.string()),
        "lidar2ego": fixed_list_array(lidar2ego.reshape(-1, 16).astype(np.float32), 16),
    })
    md = {SPLITS_META_KEY: json.dumps(scenes.lists or {}).encode(),
          SPLITS_SOURCE_META_KEY: scenes.lists_source.encode()}
    return table.replace_schema_metadata(md)


def _route_command_ids(db, sample_tok) -> np.ndarray:
    """The route's command per sample (`COMMANDS` index) from DATAROOT/<version>/vlp_route_commands.json (the
    synthetic generator's: the turn at the ego route's next junction, known before it gets there); -1 where
    the file is absent (real nuScenes) or does not list the sample."""
    path = Path(db.dataroot) / db.version / ROUTE_COMMANDS_FILE
    out = np.full(len(sample_tok), -1, dtype=np.int64)
    if not path.is_file():
        return out
    try:
        cmds = json.loads(path.read_text())["commands"]
        ids = {c: i for i, c in enumerate(COMMANDS)}
        for k, tok in enumerate(sample_tok):
            c = cmds.get(tok)
            if c is not None:
                out[k] = ids[c]
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise VLPError(f"{path}: not a route-command file ({{\"commands\": {{sample token: {'|'.join(COMMANDS)}}}}}): "
                       f"{type(e).__name__} {e}") from None
    return out


def _stop_gaps(db, sample_tok) -> np.ndarray:
    """The ego's gap to its stop point per sample (m; +inf where it brakes for none) from
    DATAROOT/<version>/vlp_stop_points.json (the synthetic generator's, data.synth.STOP_POINT_RULE); NaN where
    the file is absent (real nuScenes) or does not list the sample (the table's null)."""
    path = Path(db.dataroot) / db.version / STOP_POINTS_FILE
    out = np.full(len(sample_tok), np.nan, dtype=np.float32)
    if not path.is_file():
        return out
    try:
        gaps = json.loads(path.read_text())["gap_m"]
        for k, tok in enumerate(sample_tok):
            if tok in gaps:
                g = gaps[tok]
                if g is not None and not (isinstance(g, (int, float)) and not isinstance(g, bool) and g >= 0):
                    raise ValueError(f"sample {tok}: gap {g!r} is not a number >= 0 or null")
                out[k] = np.inf if g is None else g
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise VLPError(f"{path}: not a stop-point file ({{\"gap_m\": {{sample token: metres >= 0 or null}}}}): "
                       f"{type(e).__name__} {e}") from None
    return out


def _past_ego_motion(db, smp: SampleOrder, sd: KeyframeSampleData, cfg: TablesConfig):
    """ego_status / can_bus / history of every keyframe from its own and earlier ego poses:
    the previous keyframes' and those of the scene's LIDAR_TOP sweeps (data/ego_status.py)."""
    key_ts = db.floats("sample_data", "timestamp", rows=sd.rows[smp.lidar_sd]).astype(np.int64)
    is_key = np.asarray(db.values("sample_data", "is_key_frame"), dtype=bool)
    rows = np.flatnonzero(~is_key)
    if len(rows):
        cs = db.refs("sample_data", "calibrated_sensor_token", "calibrated_sensor", rows=rows)
        lidar_cs = np.asarray([c == LIDAR for c in db.strings("sensor", "channel")], dtype=bool)[
            db.refs("calibrated_sensor", "sensor_token", "sensor")]
        rows = rows[lidar_cs[cs]]
    pos = smp.pos_of_row[db.refs("sample_data", "sample_token", "sample", rows=rows)] if len(rows) else rows
    rows = rows[pos >= 0]  # sweeps of dropped samples do not count
    pos = pos[pos >= 0]
    ep = db.refs("sample_data", "ego_pose_token", "ego_pose", rows=rows)
    sw_t = db.floats("ego_pose", "translation", 3, rows=ep)
    sw_R = quat_to_matrix(db.quats("ego_pose", "rotation", rows=ep)) if len(ep) else np.zeros((0, 3, 3))
    sw_ts = db.floats("sample_data", "timestamp", rows=rows).astype(np.int64)
    return past_ego_motion(smp.ego_t, smp.ego_R, key_ts, smp.scene_of, smp.prev, sw_t, sw_R, sw_ts,
                           smp.scene_of[pos], hist_steps=cfg.hist_steps, min_gap=cfg.status_min_gap,
                           max_dt=cfg.max_time_diff)


def command_ids(last_y: np.ndarray, threshold: float = 2.0) -> np.ndarray:
    """VAD's command rule on the last valid future point's lateral offset (ego frame, y left):
    y >= threshold -> 1 (left), y <= -threshold -> 0 (right), else 2 (straight)."""
    last_y = np.asarray(last_y, dtype=np.float64)
    return np.where(last_y >= threshold, 1, np.where(last_y <= -threshold, 0, 2)).astype(np.int64)


def future_in_frame(points: np.ndarray, valid: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Global points `(N, K, 3)` into frames (R `(N,3,3)`, t `(N,3)`); -> (points `(N,K,3)`, mask `(N,K)`).
    The mask is cumulative: a step is valid only if all steps before it are."""
    d = points - t[:, None, :]                                   # (N, K, 3)
    # R^T d, written out: einsum over (N, 3, 3) x (N, K, 3) is several times slower
    loc = np.stack([d[..., 0] * R[:, None, 0, i] + d[..., 1] * R[:, None, 1, i] + d[..., 2] * R[:, None, 2, i]
                    for i in range(3)], axis=-1)                 # (N, K, 3)
    mask = np.cumprod(valid, axis=1).astype(bool)
    loc[~mask] = 0.0
    return loc, mask
