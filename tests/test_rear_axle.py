"""The synthetic ego pose is the rear axle (nuScenes' convention), so the evaluation footprint sits on the body.

The simulator keeps the ego at its body centre (data/synth_sim.py); the writer (data/synth.py) puts the
ego pose `REAR_AXLE_M` (= vlp.core.contracts.EGO_CENTRE_X_M) behind it along the heading and writes the
sensors' calibrated_sensor translations that much further forward, so every sensor stays where it was.
"""
from __future__ import annotations

import math

import numpy as np
import pytest


@pytest.fixture(scope="module")
def db_noimg(synth_root_noimg):
    import json

    from conftest import SYNTH_VERSION
    from data.synth import TABLES

    return {t: json.loads((synth_root_noimg / SYNTH_VERSION / f"{t}.json").read_text()) for t in TABLES}


def _yaw(q) -> float:
    return 2 * math.atan2(q[3], q[0])


def test_the_written_pose_is_the_rear_axle_and_the_sensors_stay_on_the_body(synth_root_noimg, db_noimg):
    from data.synth import CAMERAS, LIDAR, REAR_AXLE_M
    from data.synth_map import build_city
    from data.synth_sim import SimConfig, simulate_scene
    from vlp.core.contracts import EGO_CENTRE_X_M

    assert REAR_AXLE_M == EGO_CENTRE_X_M
    db = db_noimg
    sim = simulate_scene(build_city("boston-seaport"), np.random.default_rng([0, 0, 0]), SimConfig())  # scene-0001
    scene = next(s for s in db["scene"] if s["name"] == "scene-0001")
    samples = sorted((s for s in db["sample"] if s["scene_token"] == scene["token"]), key=lambda s: s["timestamp"])
    cs = {c["token"]: c for c in db["calibrated_sensor"]}
    sensor = {s["token"]: s["channel"] for s in db["sensor"]}
    pose = {p["token"]: p for p in db["ego_pose"]}
    lidar = {sd["sample_token"]: sd for sd in db["sample_data"] if sd["fileformat"] == "pcd"}
    body = sim.ego_xy[sim.key_steps]  # (K, 2) the simulated body centre at the keyframes
    assert len(samples) == len(body)
    for k, s in enumerate(samples):
        sd = lidar[s["token"]]
        p = pose[sd["ego_pose_token"]]
        yaw = _yaw(p["rotation"])
        fwd = np.array([math.cos(yaw), math.sin(yaw)])
        # the footprint centre (EGO_CENTRE_X_M ahead of the pose) is the body centre, to the written rounding
        np.testing.assert_allclose(np.add(p["translation"][:2], EGO_CENTRE_X_M * fwd), body[k], atol=2e-4)
        # LIDAR_TOP sits where it sat on the body: 0.943713 m ahead of the body centre
        c = cs[sd["calibrated_sensor_token"]]
        assert sensor[c["sensor_token"]] == "LIDAR_TOP"
        assert c["translation"][0] == pytest.approx(LIDAR[0][0] + REAR_AXLE_M, abs=1e-6)
        world = np.add(p["translation"][:2], c["translation"][0] * fwd)
        np.testing.assert_allclose(world, body[k] + LIDAR[0][0] * fwd, atol=2e-4)
    cams = {sensor[c["sensor_token"]]: c for c in cs.values() if c["token"] in
            {sd["calibrated_sensor_token"] for sd in db["sample_data"] if sd["sample_token"] == samples[0]["token"]}}
    for ch, (t, *_rest) in CAMERAS.items():  # every camera REAR_AXLE_M further forward, nothing else moved
        np.testing.assert_allclose(cams[ch]["translation"], [t[0] + REAR_AXLE_M, t[1], t[2]], atol=1e-5)


def test_the_gt_trajectory_never_collides_with_the_footprint_on_the_body(synth_root_noimg, tmp_path):
    """With the pose at the rear axle and the footprint turned with the planned heading (the default rule) the
    GT never collides on this dataset; the old placement (the footprint 1.44 m ahead of the body centre,
    axis-aligned) does."""
    from conftest import SYNTH_VERSION
    from data.tables import build_tables
    from vlp.eval import evaluate as ev
    from vlp.eval.metrics import CollisionConfig, table_column, collisions, obstacles_from_agents

    build_tables(synth_root_noimg, SYNTH_VERSION, tmp_path, progress=False, jobs=1)
    S, A = ev.load_table(tmp_path, "samples"), ev.load_table(tmp_path, "agents")
    tok = table_column(S, "sample_token").astype(str).tolist()
    fut = table_column(S, "ego_fut_traj", (6, 2)).astype(np.float64)[slice(None)]
    mask = table_column(S, "ego_fut_mask", (6,)).astype(bool)[slice(None)] & np.isfinite(fut).all(-1)
    gt = np.where(mask[..., None], fut, 0.0)
    obs = obstacles_from_agents(A, tok)
    assert len(obs) > 1000
    assert not collisions(gt, obs, CollisionConfig(), step_mask=mask).any()
    old = CollisionConfig(rotate_footprint=False, ego_front_offset=2 * CollisionConfig().ego_front_offset)
    assert collisions(gt, obs, old, step_mask=mask)[mask.all(1)].sum() > 0
