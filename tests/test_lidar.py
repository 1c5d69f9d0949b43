"""LIDAR_TOP point clouds: the nuScenes file format, the synthetic ray-cast lidar, the projection
into the cameras (depth along the optical axis) and the samples table's lidar columns."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vlp.core.errors import VLPError
from data.lidar import pcd_bin_bytes, points_to_ego, project_to_cameras, read_pcd_bin
from data.synth_lidar import LidarConfig, cast, ray_directions


def yaw_matrix(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def transform(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


# the synthetic rig at 400x225: LIDAR_TOP and CAM_FRONT in the ego frame (x forward, y left, z up)
LIDAR_T = np.array([0.943713, 0.0, 1.84023])
LIDAR_R = yaw_matrix(-math.pi / 2)  # lidar x = ego right, y = ego forward


def front_camera():
    from data.synth import camera_rig

    cam = camera_rig((400, 225))["CAM_FRONT"]
    return transform(cam["R"], cam["t"]), cam["K"], (225, 400)


def test_pcd_bin_round_trips_and_bad_files_name_themselves(tmp_path):
    pts = np.array([[1.0, 2.0, 3.0, 40.0, 7.0], [-1.5, 0.25, -1.84, 3.0, 0.0]], np.float32)
    p = tmp_path / "a.pcd.bin"
    p.write_bytes(pcd_bin_bytes(pts))
    assert p.stat().st_size == 2 * 5 * 4  # float32 x 5 per point, no header (the devkit's format)
    out = read_pcd_bin(p)
    assert out.dtype == np.float32 and out.shape == (2, 5) and (out == pts).all()
    p.write_bytes(pcd_bin_bytes(pts)[:-4])
    with pytest.raises(VLPError, match=r"a\.pcd\.bin: 36 bytes is not a whole number of 5-float32 points"):
        read_pcd_bin(p)
    with pytest.raises(VLPError, match=r"missing\.pcd\.bin: LIDAR_TOP point cloud missing"):
        read_pcd_bin(tmp_path / "missing.pcd.bin")
    (tmp_path / "empty.pcd.bin").write_bytes(b"")
    with pytest.raises(VLPError, match=r"empty\.pcd\.bin: LIDAR_TOP point cloud is empty \(0 bytes\)"):
        read_pcd_bin(tmp_path / "empty.pcd.bin")
    for bad in (np.nan, np.inf, -np.inf):
        pts = np.zeros((4, 5), np.float32)
        pts[2, 1] = bad
        (tmp_path / "bad.pcd.bin").write_bytes(pcd_bin_bytes(pts))
        with pytest.raises(VLPError, match=r"bad\.pcd\.bin: 1 of 4 LIDAR_TOP points hold NaN or infinity \(first: point 2\)"):
            read_pcd_bin(tmp_path / "bad.pcd.bin")


def test_projection_keeps_points_in_front_and_inside_the_image_with_optical_axis_depth():
    # the hand-built fixture's CAM_FRONT: at (1, 0, 1.5) looking along ego +x, f = 1266, c = (816, 491)
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: camera x, y, z in ego
    K = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])
    pts = np.array([[11.0, 0.0, 1.5],    # 10 m straight ahead: the principal point
                    [11.0, -1.0, 1.0],   # 1 m right, 0.5 m down
                    [-9.0, 0.0, 1.5],    # behind the camera
                    [11.0, 20.0, 1.5]])  # far outside the field of view
    ((u, v, depth),) = project_to_cameras(pts, transform(R, [1.0, 0.0, 1.5])[None], K[None], (900, 1600))
    assert u.dtype == v.dtype == depth.dtype == np.float32
    np.testing.assert_allclose(np.stack([u, v, depth], 1), [[816.0, 491.0, 10.0], [816.0 + 126.6, 491.0 + 63.3, 10.0]],
                               atol=1e-3)
    # the same points seen by a camera turned 90 degrees left: the "far left" point is now ahead
    R_left = yaw_matrix(math.pi / 2) @ R
    a, b = project_to_cameras(pts, np.stack([transform(R, [1, 0, 1.5]), transform(R_left, [1, 0, 1.5])]),
                              np.stack([K, K]), np.array([[900, 1600], [900, 1600]]))
    assert len(a[0]) == 2 and len(b[0]) == 1
    assert np.concatenate(b) == pytest.approx([816 + 1266 * 10 / 20, 491.0, 20.0], abs=1e-3)


def test_lidar_points_on_a_box_ahead_have_the_hand_computed_camera_depth():
    # a box 12 m ahead of the ego (rear face at x = 10), 2 m wide and 3 m high, on the ground
    box_c, box_wlh = np.array([[12.0, 0.0, 1.5]]), np.array([[2.0, 4.0, 3.0]])
    pts = cast(LIDAR_T, LIDAR_R, box_c, box_wlh, np.array([0.0]))        # ego pose = world here
    assert pts.dtype == np.float32 and pts.shape[1] == 5
    ego = points_to_ego(pts, transform(LIDAR_R, LIDAR_T))
    on_box = ego[:, 2] > 1e-3
    face = ego[on_box]
    assert len(face) > 50
    np.testing.assert_allclose(face[:, 0], 10.0, atol=1e-4)                 # all on the rear face (x = 10)
    assert np.abs(face[:, 1]).max() <= 1.0 + 1e-6 and face[:, 2].max() <= 3.0 + 1e-6
    assert set(np.unique(pts[on_box, 4]).astype(int)) <= set(range(32))      # ring index per point
    cam2ego, K, hw = front_camera()
    ((u, v, depth),) = project_to_cameras(face, cam2ego[None], K[None], hw)
    assert len(depth) == len(face)                                            # the face is in CAM_FRONT
    np.testing.assert_allclose(depth, 10.0 - cam2ego[0, 3], atol=1e-4)       # depth = 10 - camera x (1.70079)


def test_ground_points_depth_follows_the_plane_geometry():
    pts = cast(LIDAR_T, LIDAR_R, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    ego = points_to_ego(pts, transform(LIDAR_R, LIDAR_T))
    np.testing.assert_allclose(ego[:, 2], 0.0, atol=1e-4)                    # no objects: all on z = 0
    r = np.hypot(ego[:, 0] - LIDAR_T[0], ego[:, 1] - LIDAR_T[1])
    assert r.max() <= 70.0 and r.min() == pytest.approx(1.84023 / math.tan(math.radians(30)), rel=1e-4)
    cam2ego, K, hw = front_camera()
    ((u, v, depth),) = project_to_cameras(ego, cam2ego[None], K[None], hw)
    assert len(depth) > 500
    # a level camera h above the ground: the ray through row v meets z = 0 at depth h * fy / (v - cy)
    h, fy, cy = cam2ego[2, 3], K[1, 1], K[1, 2]
    np.testing.assert_allclose(depth, h * fy / (v - cy), rtol=1e-4)


def brute_force_cast(origin, R, centres, wlh, yaws, cfg=LidarConfig()):
    """Every ray against the ground and every box (no pruning), written out ray by ray."""
    d_l, ring = ray_directions(cfg)
    out = []
    for d, rg in zip(d_l.reshape(-1, 3), ring.reshape(-1)):
        dw = R @ d
        best = -origin[2] / dw[2] if dw[2] < 0 else np.inf
        for c, (w, l, h), yaw in zip(centres, wlh, yaws):
            Rb = yaw_matrix(yaw)
            o, db = Rb.T @ (origin - c), Rb.T @ dw
            half = np.array([l, w, h]) / 2
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (-half - o) / db, (half - o) / db
            near, far = np.minimum(t1, t2).max(), np.maximum(t1, t2).min()
            if near <= far and near > 0:
                best = min(best, near)
        if best <= cfg.max_range:
            out.append([*(d * best), rg])
    return np.array(out)


def test_the_pruned_ray_cast_equals_testing_every_ray_against_every_box():
    rng = np.random.default_rng(3)
    cfg = LidarConfig(azimuth_steps=90)
    n = 12
    centres = np.c_[rng.uniform(-40, 40, (n, 2)), np.zeros(n)]
    wlh = np.c_[rng.uniform(0.5, 3, n), rng.uniform(0.5, 12, n), rng.uniform(0.8, 4.5, n)]
    centres[:, 2] = wlh[:, 2] / 2
    centres[0, :2] = (5.0, 0.5)                                             # one close, one across the azimuth seam
    centres[1, :2] = (0.94 - 8.0, 0.0)
    yaws = rng.uniform(-math.pi, math.pi, n)
    origin, R = np.array([0.94, 0.0, 1.84]), yaw_matrix(0.3)
    fast = cast(origin, R, centres, wlh, yaws, cfg)
    slow = brute_force_cast(origin, R, centres, wlh, yaws, cfg)
    assert len(fast) == len(slow) and (fast[:, :3][:, 2] > -1.83).sum() > 20   # some box hits
    np.testing.assert_allclose(fast[:, [0, 1, 2, 4]], slow, atol=1e-4)


def test_synthetic_lidar_files_sit_in_the_ego_frame_of_the_samples_table(synth_root, tmp_path):
    import pyarrow.compute as pc

    from data.synth import sensor_to_rear_axle

    from data.tables import build_tables, load_table

    work = tmp_path / "work"
    build_tables(synth_root, None, work, progress=False)
    s = load_table(work, "samples", ["sample_token", "lidar_filename", "lidar2ego"])
    agents = load_table(work, "agents").to_pylist()
    assert all(f.startswith("samples/LIDAR_TOP/") and f.endswith(".pcd.bin") for f in s.column("lidar_filename").to_pylist())
    by_sample: dict = {}
    for a in agents:
        by_sample.setdefault(a["sample_token"], []).append(a)
    rows = s.to_pylist()
    checked = 0
    for r in rows[::23]:
        T = np.asarray(r["lidar2ego"], np.float64).reshape(4, 4)
        np.testing.assert_allclose(T[:3, 3], sensor_to_rear_axle(LIDAR_T), atol=1e-5)  # written from the rear axle
        pts = read_pcd_bin(synth_root / r["lidar_filename"])
        ego = points_to_ego(pts, T)
        assert ego[:, 2].min() > -1e-3 and (np.abs(ego[:, 2]) < 1e-3).sum() > 1000  # on or above the ground z = 0
        # every point off the ground lies on an object box or a traffic light: check the annotated boxes
        for a in by_sample.get(r["sample_token"], []):
            if not (4 < math.hypot(a["x"], a["y"]) < 30) or a["num_lidar_pts"] == 0:
                continue
            c, sn = math.cos(a["yaw"]), math.sin(a["yaw"])
            d = ego - [a["x"], a["y"], a["z"]]
            lx, ly = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
            inside = (np.abs(lx) <= a["l"] / 2 + 0.02) & (np.abs(ly) <= a["w"] / 2 + 0.02) & (np.abs(d[:, 2]) <= a["h"] / 2 + 0.02)
            if inside.sum() >= 3:
                checked += 1
                # the hits lie on the box's surface: on at least one face plane
                on_face = np.minimum.reduce([np.abs(np.abs(lx[inside]) - a["l"] / 2), np.abs(np.abs(ly[inside]) - a["w"] / 2),
                                             np.abs(np.abs(d[inside, 2]) - a["h"] / 2)])
                assert on_face.max() < 0.02
    assert checked > 5
    assert pc.count(s.column("lidar_filename")).as_py() == len(rows)
