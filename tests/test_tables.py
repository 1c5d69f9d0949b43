"""Derived tables: frames, futures, commands, velocities, lanes, cameras, manifest and staleness."""
from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest

from vlp.core.errors import VLPError
from data.tables import TABLE_NAMES, build_tables, command_ids, ensure_tables, load_table
from nusc_fixture import NuscFixture


def build(fx, tmp_path):
    root = fx.write(tmp_path / "root")
    work = tmp_path / "work"
    build_tables(root, None, work, progress=False)
    return {n: load_table(work, n).to_pylist() for n in TABLE_NAMES}


def by(rows, key):
    return {r[key]: r for r in rows}


def test_box_ten_metres_ahead_of_an_ego_rotated_90_degrees(tmp_path):
    fx = NuscFixture()
    (s,) = fx.add_scene("scene-0001", "boston-seaport", poses=[(100.0, 50.0, math.pi / 2)])
    ahead, = fx.add_instance("vehicle.car", [(s, (100.0, 60.0, 1.0), math.pi / 2)])
    left, = fx.add_instance("vehicle.car", [(s, (90.0, 50.0, 0.0), math.pi)])
    t = build(fx, tmp_path)
    a = by(t["agents"], "token")
    assert (a[ahead]["x"], a[ahead]["y"], a[ahead]["z"]) == pytest.approx((10.0, 0.0, 1.0), abs=1e-5)
    assert a[ahead]["yaw"] == pytest.approx(0.0, abs=1e-6)
    assert (a[left]["x"], a[left]["y"]) == pytest.approx((0.0, 10.0), abs=1e-5)
    assert a[left]["yaw"] == pytest.approx(math.pi / 2, abs=1e-6)
    assert (a[ahead]["l"], a[ahead]["w"], a[ahead]["h"]) == (4.0, 2.0, 1.5)  # nuScenes size is (w, l, h)
    assert a[ahead]["label"] == "car" and a[ahead]["in_range"]


def test_ego_future_and_masks_at_the_scene_end(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(10.0 * i, 0.0, 0.0) for i in range(4)])
    s = by(build(fx, tmp_path)["samples"], "sample_token")
    first, last = s[toks[0]], s[toks[-1]]
    assert first["ego_fut_mask"] == [True, True, True, False, False, False]
    assert first["ego_fut_traj"] == [[10, 0], [20, 0], [30, 0], [0, 0], [0, 0], [0, 0]]
    assert not first["fut_valid"] and first["frame_idx"] == 0
    assert last["ego_fut_mask"] == [False] * 6 and last["command"] == "straight" and last["command_id"] == 2
    assert last["next_sample_token"] == "" and last["prev_sample_token"] == toks[-2]
    assert s[toks[1]]["frame_idx"] == 1


def test_ego_future_is_in_the_current_ego_frame_and_gives_the_command(tmp_path):
    fx = NuscFixture()
    # heading +y globally; the path bends to global -x, i.e. to the ego's left
    poses = [(0.0, 0.0, math.pi / 2)] + [(-0.5 * i * i, 5.0 * i, math.pi / 2) for i in range(1, 7)]
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=poses)
    s = by(build(fx, tmp_path)["samples"], "sample_token")[toks[0]]
    assert s["fut_valid"] and s["ego_fut_mask"] == [True] * 6
    np.testing.assert_allclose(s["ego_fut_traj"], [[5.0 * i, 0.5 * i * i] for i in range(1, 7)], atol=1e-4)
    assert s["command"] == "left" and s["command_id"] == 1


def test_command_rule_on_the_last_valid_point():
    # y >= 2 left (1), y <= -2 right (0), else straight (2): VAD's rule and order
    assert command_ids(np.array([2.0, 1.99, -2.0, -1.99, 0.0, 15.0, -7.0])).tolist() == [1, 2, 0, 2, 2, 1, 0]


def test_ego_status_from_past_keyframe_poses_only(tmp_path):
    fx = NuscFixture()
    # 10 m/s then accelerating by 2 m/s^2 along global +y while facing +y
    ys = [0.0, 5.0, 10.0, 15.5]  # velocities 10, 10, 11 m/s -> accelerations 0, 0, 2
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0.0, y, math.pi / 2) for y in ys])
    s = by(build(fx, tmp_path)["samples"], "sample_token")
    first = s[toks[0]]  # no earlier pose: zeros and invalid (was a forward difference: 0.5 s of future)
    assert first["ego_status"] == [0.0] * 6 and first["can_bus"] == [0.0] * 9 and not first["ego_status_valid"]
    np.testing.assert_allclose(s[toks[1]]["ego_status"], [10, 0, 0, 0, 0, 10], atol=1e-4)  # one past pose: a = 0
    np.testing.assert_allclose(s[toks[2]]["ego_status"], [10, 0, 0, 0, 0, 10], atol=1e-4)
    np.testing.assert_allclose(s[toks[3]]["ego_status"], [11, 0, 2, 0, 0, 11], atol=1e-4)
    # can_bus: speed, ax, ay, yaw_rate, dx, dy, dyaw (from the previous keyframe, in its frame), vx, vy
    np.testing.assert_allclose(s[toks[3]]["can_bus"], [11, 2, 0, 0, 5.5, 0, 0, 11, 0], atol=1e-4)
    assert all(s[t]["ego_status_valid"] for t in toks[1:])


def test_can_bus_pose_delta_is_in_the_previous_ego_frame(tmp_path):
    fx = NuscFixture()
    # facing +y, then 5 m further along +y and 1 m towards global -x (the previous ego's left), turned 0.2 rad left
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0.0, 0.0, math.pi / 2), (-1.0, 5.0, math.pi / 2 + 0.2)])
    cur = by(build(fx, tmp_path)["samples"], "sample_token")[toks[1]]
    speed, ax, ay, yaw_rate, dx, dy, dyaw, vx, vy = cur["can_bus"]
    assert (dx, dy, dyaw) == pytest.approx((5.0, 1.0, 0.2), abs=1e-5)
    assert yaw_rate == pytest.approx(0.4, abs=1e-5)  # 0.2 rad in 0.5 s
    # the velocity is in the *current* frame, rotated 0.2 rad left of the previous one
    c, s_ = math.cos(0.2), math.sin(0.2)
    assert (vx, vy) == pytest.approx((2 * (5 * c + 1 * s_), 2 * (1 * c - 5 * s_)), abs=1e-4)
    assert speed == pytest.approx(2 * math.hypot(5, 1), abs=1e-4) and (ax, ay) == (0.0, 0.0)
    assert cur["ego_status"] == pytest.approx([vx, vy, 0.0, 0.0, yaw_rate, speed], abs=1e-6)


def test_ego_history_holds_the_previous_four_keyframes_nearest_first(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(5.0 * i, 0.0, 0.0) for i in range(6)])
    s = by(build(fx, tmp_path)["samples"], "sample_token")
    assert s[toks[5]]["ego_hist_traj"] == [[-5, 0], [-10, 0], [-15, 0], [-20, 0]]
    assert s[toks[5]]["ego_hist_mask"] == [True] * 4
    assert s[toks[2]]["ego_hist_traj"] == [[-5, 0], [-10, 0], [0, 0], [0, 0]]
    assert s[toks[2]]["ego_hist_mask"] == [True, True, False, False]
    assert s[toks[0]]["ego_hist_mask"] == [False] * 4


def test_changing_the_next_keyframe_leaves_the_current_status_unchanged(tmp_path):
    t0 = 1_500_000_000_000_000

    def table(poses, sweeps, sub):
        fx = NuscFixture()
        toks = fx.add_scene("scene-0001", "boston-seaport", poses=poses, t0_us=t0)
        for i, pose in enumerate(sweeps):  # LIDAR_TOP sweeps 0.25 s after each keyframe (one before the first)
            fx.add_sweep(toks[max(i - 1, 0)], t0 + (i - 1) * 500_000 + 250_000, pose)
        rows = by(build(fx, tmp_path / sub)["samples"], "sample_token")
        return [rows[t] for t in toks]

    poses = [(0.0, 0.0, 0.0), (5.0, 0.2, 0.05), (10.5, 0.6, 0.1), (16.0, 1.5, 0.2), (22.0, 2.0, 0.25)]
    sweeps = [(-2.5, 0.0, 0.0), (2.5, 0.1, 0.02), (7.7, 0.4, 0.07), (13.2, 1.0, 0.15), (19.0, 1.7, 0.22)]
    base = table(poses, sweeps, "a")
    shift = lambda p: (p[0] + 3.0, p[1] - 2.0, p[2] + 0.5)  # noqa: E731
    for k in range(len(poses) - 1):  # move everything after keyframe k: samples 0..k must not change
        moved = poses[:k + 1] + [shift(p) for p in poses[k + 1:]]
        moved_sw = sweeps[:k + 1] + [shift(p) for p in sweeps[k + 1:]]  # sweeps[k + 1] lies 0.25 s after keyframe k
        other = table(moved, moved_sw, f"b{k}")
        for i in range(k + 1):
            for col in ("ego_status", "can_bus", "ego_status_valid", "ego_hist_traj", "ego_hist_mask"):
                assert other[i][col] == base[i][col], (k, i, col)
        assert other[k + 1]["can_bus"] != base[k + 1]["can_bus"]  # the test can fail: the moved one changed


def test_first_keyframe_uses_earlier_lidar_sweeps_and_ignores_camera_sweeps(tmp_path):
    fx = NuscFixture()
    t0 = 1_500_000_000_000_000
    x = lambda t: 10.0 * t + t * t  # noqa: E731  (m at t s: 10 m/s, 2 m/s^2)
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(x(0.0), 0.0, 0.0), (x(0.5), 0.0, 0.0)], t0_us=t0)
    for dt in (0.05, 0.1, 0.2):  # the velocity comes from the nearest pose >= 0.1 s back, the acceleration adds 0.2
        fx.add_sweep(toks[0], t0 - int(dt * 1e6), (x(-dt), 0.0, 0.0))
    fx.add_sweep(toks[0], t0 - 100_000, (50.0, 50.0, 1.0), channel="CAM_FRONT")  # not a LIDAR_TOP sweep
    first = by(build(fx, tmp_path)["samples"], "sample_token")[toks[0]]
    assert first["ego_status_valid"]
    # v = (0 - x(-0.1)) / 0.1 = 9.9; earlier interval 9.7; a = 0.2 / 0.1 = 2
    np.testing.assert_allclose(first["ego_status"], [9.9, 0, 2, 0, 0, 9.9], atol=1e-3)
    assert first["can_bus"][4:7] == [0.0, 0.0, 0.0]  # no previous keyframe: no pose delta
    assert first["ego_hist_mask"] == [False] * 4


def devkit_box_velocity(anns: dict, samples: dict, token: str, max_time_diff: float = 1.5) -> np.ndarray:
    """nuscenes-devkit NuScenes.box_velocity, written out independently (record by record)."""
    current = anns[token]
    has_prev, has_next = current["prev"] != "", current["next"] != ""
    if not has_prev and not has_next:
        return np.array([np.nan, np.nan, np.nan])
    first = anns[current["prev"]] if has_prev else current
    last = anns[current["next"]] if has_next else current
    pos_diff = np.array(last["translation"]) - np.array(first["translation"])
    time_diff = 1e-6 * (samples[last["sample_token"]]["timestamp"] - samples[first["sample_token"]]["timestamp"])
    if has_next and has_prev:
        max_time_diff *= 2
    if time_diff > max_time_diff:
        return np.array([np.nan, np.nan, np.nan])
    return pos_diff / time_diff


def test_velocity_follows_the_devkit_box_velocity(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0.0, 0.0, math.pi / 2)] * 5)
    for rec, t in zip(fx.tables["sample"], (0.0, 0.5, 1.0, 3.0, 3.5)):  # a 2 s gap before frame 3
        rec["timestamp"] = 1_500_000_000_000_000 + int(t * 1e6)
    moving = fx.add_instance("vehicle.car", [(tok, (1.0 * i, 2.0 * i * i, 0.0), 0.0) for i, tok in enumerate(toks)])
    gap = fx.add_instance("vehicle.car", [(toks[2], (0, 0, 0), 0.0), (toks[3], (4, 0, 0), 0.0)])  # one-sided 2 s
    wide = fx.add_instance("vehicle.car", [(toks[0], (0, 0, 0), 0.0), (toks[3], (3, 0, 0), 0.0),
                                           (toks[4], (5, 0, 0), 0.0)])  # centred 3.5 s
    edge = fx.add_instance("vehicle.car", [(toks[1], (0, 0, 0), 0.0), (toks[3], (3, 0, 0), 0.0),
                                           (toks[4], (6, 0, 0), 0.0)])  # centred exactly 3.0 s: allowed
    lone = fx.add_instance("animal", [(toks[0], (5, 5, 0), 0.0)])
    anns = {a["token"]: a for a in fx.tables["sample_annotation"]}
    samples = {s["token"]: s for s in fx.tables["sample"]}
    a = by(build(fx, tmp_path)["agents"], "token")
    n_nan = 0
    for tok in moving + gap + wide + edge + lone:
        vg = devkit_box_velocity(anns, samples, tok)
        # ego faces global +y: ego x = global y, ego y = -global x
        want = np.array([vg[1], -vg[0]])
        got = np.array([a[tok]["vx"], a[tok]["vy"]])
        if np.isnan(want).any():
            n_nan += 1
            assert np.isnan(got).all(), tok
        else:
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # gap: both one-sided 2 s; wide: first one-sided 3 s, centre 3.5 s; edge: first one-sided 2.5 s; lone
    assert n_nan == 6
    assert not np.isnan(a[edge[1]]["vx"]) and not np.isnan(a[wide[2]]["vx"])


def test_agent_future_follows_the_chain_and_stops_at_gaps(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0.0, 5.0 * i, math.pi / 2) for i in range(5)])
    # annotated on frames 0, 1, 3 (not 2): from frame 0 only one future step is on time
    ped = fx.add_instance("human.pedestrian.adult", [(toks[0], (1, 0, 0), 0.0), (toks[1], (2, 0, 0), math.pi / 2),
                                                       (toks[3], (3, 0, 0), 0.0)], num_lidar_pts=0)
    car = fx.add_instance("vehicle.car", [(t, (10.0, 5.0 * i + 10, 0), math.pi / 2) for i, t in enumerate(toks)])
    a = by(build(fx, tmp_path)["agents"], "token")
    p0 = a[ped[0]]
    assert p0["fut_mask"] == [True] + [False] * 5
    np.testing.assert_allclose(p0["fut_traj"][0], [0.0, -2.0], atol=1e-5)  # global (2, 0) in ego frame at (0, 0)
    assert p0["fut_yaw"][0] == pytest.approx(0.0, abs=1e-6)                # faces +y like the ego
    assert not p0["in_range"] and p0["label"] == "pedestrian"              # no lidar/radar points
    c0 = a[car[0]]
    assert c0["fut_mask"] == [True, True, True, True, False, False]        # scene ends after frame 4
    np.testing.assert_allclose(c0["fut_traj"][:4], [[10 + 5 * k, -10] for k in range(1, 5)], atol=1e-4)
    assert c0["fut_traj"][4:] == [[0, 0], [0, 0]]
    assert (c0["x"], c0["y"]) == pytest.approx((10.0, -10.0), abs=1e-5)


def test_in_range_is_vads_box_with_points(tmp_path):
    fx = NuscFixture()
    (s,) = fx.add_scene("scene-0001", "boston-seaport", poses=[(0.0, 0.0, 0.0)])
    inside = fx.add_instance("vehicle.car", [(s, (30.0, -15.0, 0), 0.0)], num_lidar_pts=0, num_radar_pts=1)
    outside_x = fx.add_instance("vehicle.car", [(s, (30.5, 0.0, 0), 0.0)])
    outside_y = fx.add_instance("vehicle.car", [(s, (0.0, 15.5, 0), 0.0)])
    a = by(build(fx, tmp_path)["agents"], "token")
    assert a[inside[0]]["in_range"] and not a[outside_x[0]]["in_range"] and not a[outside_y[0]]["in_range"]


def test_lanes_are_clipped_to_the_range_in_the_ego_frame(tmp_path):
    fx = NuscFixture()
    (s0,) = fx.add_scene("scene-0001", "boston-seaport", poses=[(50.0, 0.0, 0.0)])
    (s1,) = fx.add_scene("scene-0002", "boston-seaport", poses=[(22.0, 0.0, math.pi / 2)])
    lanes = build(fx, tmp_path)["lanes"]
    l0 = {r["element_token"]: r for r in lanes if r["sample_token"] == s0}
    assert set(l0) == {"ld-0", "pc-0", "boundary-0", "boundary-0#1"}
    assert l0["ld-0"]["kind"] == "lane_divider" and l0["ld-0"]["points"] == [[-30, 0], [0, 0], [30, 0]]
    assert l0["pc-0"]["kind"] == "ped_crossing"
    np.testing.assert_allclose(l0["pc-0"]["points"], [[-30, -7], [-26, -7], [-26, 7], [-30, 7], [-30, -7]])
    edges = sorted({p[1] for k in ("boundary-0", "boundary-0#1") for p in l0[k]["points"]})
    assert edges == [-7, 7] and all(l0[k]["kind"] == "boundary" for k in ("boundary-0", "boundary-0#1"))
    for k in ("boundary-0", "boundary-0#1"):
        assert sorted(p[0] for p in l0[k]["points"]) == [-30, 30]
    assert l0["ld-0"]["token"] == f"{s0}/ld-0"
    # rotated ego at x = 22 facing +y: the divider (global y = 0) runs along ego y at ego x = 0
    l1 = {r["element_token"]: r for r in lanes if r["sample_token"] == s1}
    # ...and keeps the map's direction: global +x is the ego's right (-y)
    np.testing.assert_allclose(l1["ld-0"]["points"], [[0, 15], [0, -15]], atol=1e-5)
    # the crossing x in [20, 24] globally is ego y in [-2, 2], clipped at ego x = -7 and 7 by the road
    pc = np.array(l1["pc-0"]["points"])
    assert pc[:, 1].min() == pytest.approx(-2) and pc[:, 1].max() == pytest.approx(2)
    assert pc[:, 0].min() == pytest.approx(-7) and pc[:, 0].max() == pytest.approx(7)


def test_cameras_map_into_the_current_ego_frame_with_ego_motion(tmp_path):
    fx = NuscFixture(cam_dt_us=25_000)
    # at the camera timestamps the ego is 1 m further along its heading (+y)
    (s,) = fx.add_scene("scene-0001", "boston-seaport", poses=[(0.0, 0.0, math.pi / 2)],
                        cam_poses=[(0.0, 1.0, math.pi / 2)])
    cams = build(fx, tmp_path)["cameras"]
    assert [c["channel"] for c in cams] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                                            "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    front = cams[0]
    M = np.array(front["cam2ego"]).reshape(4, 4)
    np.testing.assert_allclose(M[:3, 3], [2.0, 0.0, 1.5], atol=1e-5)          # mount (1, 0, 1.5) + 1 m of motion
    np.testing.assert_allclose(M[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-5)  # optical axis = ego forward
    np.testing.assert_allclose(front["intrinsic"], [1266, 0, 816, 0, 1266, 491, 0, 0, 1])
    assert front["sensor2ego_translation"] == [1.0, 0.0, 1.5]
    assert front["filename"] == f"samples/CAM_FRONT/{s}__CAM_FRONT.jpg" and front["width"] == 1600
    back = np.array(cams[3]["cam2ego"]).reshape(4, 4)
    np.testing.assert_allclose(back[:3, :3] @ [0, 0, 1], [-1, 0, 0], atol=1e-5)


def _fixture_root(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0, 0, 0), (5, 0, 0)])
    fx.add_instance("vehicle.car", [(toks[0], (10, 0, 0), 0.0)])
    return fx.write(tmp_path / "root")


def test_ensure_tables_is_a_no_op_until_the_content_changes(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="vlp")  # the build says what it did through vlp.core.log
    root, work = _fixture_root(tmp_path), tmp_path / "work"
    ensure_tables(root, None, work)
    man = json.loads((work / "tables" / "manifest.json").read_text())
    assert set(man["tables"]) == set(TABLE_NAMES) and man["tables"]["agents"]["rows"] == 1
    caplog.clear()
    ensure_tables(root, None, work)
    assert "up to date" in caplog.text
    caplog.clear()
    # same content, new file time: still up to date (no file times in the key)
    p = root / "v1.0-fixture" / "sample_annotation.json"
    p.write_bytes(p.read_bytes())
    ensure_tables(root, None, work)
    assert "up to date" in caplog.text
    caplog.clear()
    # new content: rebuilt
    anns = json.loads(p.read_text())
    anns[0]["translation"] = [11.0, 0.0, 0.0]
    p.write_text(json.dumps(anns))
    ensure_tables(root, None, work)
    assert "inputs changed" in caplog.text
    assert load_table(work, "agents", columns=["x"]).column("x").to_pylist() == [11.0]
    assert json.loads((work / "tables" / "manifest.json").read_text())["fingerprint"] != man["fingerprint"]


def test_load_table_names_the_file_and_the_command(tmp_path):
    with pytest.raises(VLPError, match=r"agents.parquet: table 'agents' not built; run `python cli.py build-tables"):
        load_table(tmp_path / "work", "agents")
    with pytest.raises(VLPError, match="unknown table"):
        load_table(tmp_path / "work", "nope")


def test_a_crash_midway_keeps_the_old_tables_committed(tmp_path, monkeypatch):
    """The new tables are staged beside the old ones: a crash while they are built leaves the old commit."""
    root, work = _fixture_root(tmp_path), tmp_path / "work"
    build_tables(root, None, work, progress=False)
    d = work / "tables"
    before = {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()}
    import data.tables.write

    real = data.tables.write.write_parquet_atomic

    def crash_on_lanes(path, table, **kw):
        if "lanes" in str(path):
            raise KeyboardInterrupt
        real(path, table, **kw)

    monkeypatch.setattr(data.tables.write, "write_parquet_atomic", crash_on_lanes)  # where the build looks it up
    with pytest.raises(KeyboardInterrupt):
        build_tables(root, None, work, progress=False)
    assert {p.name: p.read_bytes() for p in d.iterdir() if p.is_file()} == before  # untouched, still committed
    assert not [p for p in d.iterdir() if ".tmp-" in p.name or p.name.startswith(".build-")]
    assert load_table(work, "samples").num_rows > 0


def test_a_crash_while_swapping_leaves_no_manifest_and_readers_refuse(tmp_path, monkeypatch):
    """Swapping the staged tables in: the old manifest is withdrawn first, so a crash midway leaves no
    manifest pointing at a mix of old and new tables."""
    import os

    root, work = _fixture_root(tmp_path), tmp_path / "work"
    build_tables(root, None, work, progress=False)
    real = os.replace

    def crash_on_lanes(src, dst):
        if ".build-" in str(src) and str(src).endswith("lanes.parquet"):  # the swap, not the staged write
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(os, "replace", crash_on_lanes)
    with pytest.raises(KeyboardInterrupt):
        build_tables(root, None, work, progress=False)
    monkeypatch.undo()
    d = work / "tables"
    assert not (d / "manifest.json").exists()
    assert not [p for p in d.iterdir() if ".tmp-" in p.name or p.name.startswith(".build-")]
    with pytest.raises(VLPError, match="incomplete"):
        load_table(work, "samples")


def test_end_to_end_on_the_synthetic_dataset(tmp_path, request):
    pytest.importorskip("data.synth")
    try:
        root = request.getfixturevalue("synth_root_noimg")
    except pytest.FixtureLookupError:
        pytest.skip("synth_root_noimg fixture not available")
    work = tmp_path / "work"
    ensure_tables(root, None, work, progress=False)
    s = load_table(work, "samples")
    a = load_table(work, "agents")
    lanes = load_table(work, "lanes")
    cams = load_table(work, "cameras")
    assert s.num_rows > 0 and a.num_rows > 0 and lanes.num_rows > 0
    assert cams.num_rows == 6 * s.num_rows
    assert set(s.column("city").to_pylist()) <= {"boston", "singapore"}
    assert set(s.column("split").to_pylist()) <= {"train", "val"}
    assert set(lanes.column("kind").to_pylist()) >= {"lane_divider", "boundary"}
    labels = set(a.column("label").to_pylist())
    assert "car" in labels and labels <= {"", "car", "truck", "bus", "trailer", "construction_vehicle",
                                          "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier"}
    x = np.asarray(a.column("x")); y = np.asarray(a.column("y"))
    ir = np.asarray(a.column("in_range"))
    assert ir.any() and (np.abs(x[ir]) <= 30).all() and (np.abs(y[ir]) <= 15).all()
    pts = np.asarray(lanes.column("points").combine_chunks().flatten().flatten())
    assert np.abs(pts.reshape(-1, 2)).max(axis=0).tolist() <= [30.0 + 1e-4, 15.0 + 1e-4]
    assert len(set(lanes.column("token").to_pylist())) == lanes.num_rows
    assert len(set(a.column("token").to_pylist())) == a.num_rows


def test_the_agents_worker_process_builds_the_same_tables(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(2.0 * i, 0.1 * i * i, 0.05 * i) for i in range(8)])
    for k in range(3):
        fx.add_instance("vehicle.car", [(t, (5.0 * k + i, 3.0 - k, 0), 0.1 * i) for i, t in enumerate(toks[k:])])
    fx.add_instance("animal", [(toks[2], (1, 1, 0), 0.0)])
    root = fx.write(tmp_path / "root")
    m1 = build_tables(root, None, tmp_path / "w1", progress=False, jobs=1)
    m2 = build_tables(root, None, tmp_path / "w2", progress=False, jobs=2)
    assert m2["jobs"] == 2 and any(k.startswith("worker: ") for k in m2["timings_s"])
    assert m1["fingerprint"] == m2["fingerprint"] and m1["warnings"] == m2["warnings"]
    for n in TABLE_NAMES:
        a, b = load_table(tmp_path / "w1", n), load_table(tmp_path / "w2", n)
        if n == "agents":  # NaN != NaN: compare the velocities NaN-aware
            np.testing.assert_array_equal(np.asarray(a.column("vx")), np.asarray(b.column("vx")))
            a, b = a.drop_columns(["vx", "vy"]), b.drop_columns(["vx", "vy"])
        assert a.equals(b), n
        assert m1["tables"][n] == m2["tables"][n]  # byte-identical files


def test_an_error_in_the_agents_worker_is_the_same_one_line_error(tmp_path):
    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0, 0, 0), (5, 0, 0)])
    (tok,) = fx.add_instance("vehicle.car", [(toks[0], (10, 0, 0), 0.0)])
    fx.tables["sample_annotation"][0]["sample_token"] = "sample-gone"
    root = fx.write(tmp_path / "root")
    with pytest.raises(VLPError, match=f"token '{tok}' field 'sample_token': sample 'sample-gone' does not exist"):
        build_tables(root, None, tmp_path / "work", progress=False, jobs=2)
    assert not (tmp_path / "work" / "tables" / "manifest.json").exists()


def test_the_range_option_sets_in_range_and_the_lane_clip_and_the_manifest_records_it(tmp_path, capsys):
    from cli import main
    from data.tables import tables_range

    root = _fixture_root(tmp_path)  # one car 10 m ahead of the first keyframe
    wide, narrow = tmp_path / "wide", tmp_path / "narrow"
    assert main(["build-tables", "--dataroot", str(root), "--work", str(wide), "--quiet"]) == 0
    assert main(["build-tables", "--dataroot", str(root), "--work", str(narrow), "--quiet",
                 "--x-range=-8,8", "--y-range=-4,4"]) == 0
    assert tables_range(wide)[:2] == ((-30.0, 30.0), (-15.0, 15.0))
    assert tables_range(narrow)[:2] == ((-8.0, 8.0), (-4.0, 4.0))
    assert load_table(wide, "agents").column("in_range").to_pylist() == [True]
    assert load_table(narrow, "agents").column("in_range").to_pylist() == [False]
    for pts in load_table(narrow, "lanes").column("points").to_pylist():
        assert all(-8 <= x <= 8 and -4 <= y <= 4 for x, y in pts)
    capsys.readouterr()
    assert main(["build-tables", "--dataroot", str(root), "--work", str(narrow), "--x-range=8,-8"]) == 2
    assert "error: --x-range '8,-8': expected two finite, increasing numbers" in capsys.readouterr().err


def test_a_range_once_chosen_is_kept_by_later_builds_without_the_option(tmp_path, capsys):
    from cli import main
    from data.tables import tables_range

    root, work = _fixture_root(tmp_path), tmp_path / "work"
    assert main(["build-tables", "--dataroot", str(root), "--work", str(work), "--x-range=-8,8"]) == 0
    capsys.readouterr()
    assert main(["build-prompts", "--dataroot", str(root), "--work", str(work)]) == 0
    assert tables_range(work)[:2] == ((-8.0, 8.0), (-15.0, 15.0))  # not rebuilt at the default range
    err = capsys.readouterr().err  # the CLI logs to stderr (vlp.core.log.setup_logging)
    assert "are up to date" in err and "inputs changed" not in err
    assert main(["build-tables", "--dataroot", str(root), "--work", str(work), "--x-range=-30,30", "--quiet"]) == 0
    assert tables_range(work)[:2] == ((-30.0, 30.0), (-15.0, 15.0))
