"""The cameras table: 6 views per sample; cam2ego includes the ego motion between camera and lidar."""
from __future__ import annotations

import numpy as np

from data.tables.config import fixed_list_array
from data.tables.log import BuildLog
from data.tables.samples import KeyframeSampleData, SampleOrder
from data.geometry import invert_transform, make_transform
from data.nuscenes import CAMERAS


def cam2ego_transforms(s2e_q, s2e_t, cam_ego_q, cam_ego_t, cur_R, cur_t) -> np.ndarray:
    """(n, 4, 4) camera -> the sample's ego frame: the calibration (s2e_q (n, 4), s2e_t (n, 3)), the ego
    pose at the camera's own timestamp (cam_ego_q, cam_ego_t) and the sample's (LIDAR_TOP) ego pose
    (cur_R (n, 3, 3), cur_t (n, 3)): the ego's motion between the camera and the lidar is included."""
    T_s2e = make_transform(s2e_q, s2e_t)                        # (n, 4, 4) camera -> ego(t_cam)
    T_e2g_cam = make_transform(cam_ego_q, cam_ego_t)           # ego(t_cam) -> global
    T_g2e_cur = invert_transform(make_transform(cur_R, cur_t))  # global -> current ego
    return T_g2e_cur @ T_e2g_cam @ T_s2e


def cameras_table(db, smp: SampleOrder, sd: KeyframeSampleData, log: BuildLog):
    import pyarrow as pa

    cam_idx = {c: i for i, c in enumerate(CAMERAS)}
    sel = np.asarray([c in cam_idx for c in sd.channel], dtype=bool)
    j = np.flatnonzero(sel)
    ci = np.asarray([cam_idx[sd.channel[k]] for k in j], dtype=np.int64)
    key = sd.pos[j] * len(CAMERAS) + ci
    order = np.argsort(key, kind="stable")
    j, ci, key = j[order], ci[order], key[order]
    dup = np.flatnonzero(np.diff(key) == 0)
    if len(dup):
        r = sd.rows[j[dup[0]]]
        raise db.bad_field("sample_data", int(r), "is_key_frame",
                      f"a second {CAMERAS[ci[dup[0]]]} keyframe for its sample ({len(dup)} like this)")
    s = len(smp.rows)
    missing = s * len(CAMERAS) - len(j)
    if missing:
        log.warn(f"{missing} camera view(s) missing: {int((np.bincount(sd.pos[j], minlength=s) < 6).sum())} "
                 "samples have fewer than 6 camera keyframes")
    rows = sd.rows[j]
    cs = sd.cs_rows[j]
    s2e_t = db.floats("calibrated_sensor", "translation", 3, rows=cs)
    s2e_q = db.quats("calibrated_sensor", "rotation", rows=cs)
    intr = db.values("calibrated_sensor", "camera_intrinsic", rows=cs)
    try:
        K = np.asarray(intr, dtype=np.float64).reshape(len(cs), 9) if len(cs) else np.zeros((0, 9))
        bad = ~np.isfinite(K).all(axis=1)
    except ValueError:
        bad = None
    if bad is None or bad.any():
        k = next(i for i, v in enumerate(intr) if np.asarray(v, dtype=object).shape != (3, 3)
                 or not np.isfinite(np.asarray(v, dtype=np.float64)).all()) if bad is None else int(np.flatnonzero(bad)[0])
        raise db.bad_field("calibrated_sensor", int(cs[k]), "camera_intrinsic",
                      f"expected a finite 3x3 matrix for {CAMERAS[ci[k]]}, got {intr[k]!r}")
    p = sd.pos[j]
    cam2ego = cam2ego_transforms(s2e_q, s2e_t, sd.ego_q[j], sd.ego_t[j], smp.ego_R[p], smp.ego_t[p])  # (n, 4, 4)
    width = db.floats("sample_data", "width", rows=rows).astype(np.int32) if len(rows) else np.zeros(0, np.int32)
    height = db.floats("sample_data", "height", rows=rows).astype(np.int32) if len(rows) else np.zeros(0, np.int32)
    sdtok = db.strings("sample_data", "token")
    fname = db.values("sample_data", "filename", rows=rows)
    stok = db.strings("sample", "token")
    return pa.table({
        "sample_token": pa.array([stok[smp.rows[i]] for i in p], pa.string()),
        "channel": pa.array([CAMERAS[i] for i in ci], pa.string()),
        "sample_data_token": pa.array([sdtok[r] for r in rows], pa.string()),
        "filename": pa.array(fname, pa.string()),
        "timestamp": pa.array(db.floats("sample_data", "timestamp", rows=rows).astype(np.int64)
                              if len(rows) else np.zeros(0, np.int64)),
        "width": pa.array(width),
        "height": pa.array(height),
        "intrinsic": fixed_list_array(K.astype(np.float32), 9),
        "sensor2ego_translation": fixed_list_array(s2e_t.astype(np.float32), 3),
        "sensor2ego_rotation": fixed_list_array(s2e_q.astype(np.float32), 4),
        "cam2ego": fixed_list_array(cam2ego.reshape(-1, 16).astype(np.float32), 16),
    })
