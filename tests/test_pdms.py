"""The PDM score (vlp/eval/pdms.py) on hand-built scenes: a straight two-lane road, the ego at its origin."""
from __future__ import annotations

import json

import numpy as np
import pytest

import cli
from data.nuscenes import MapData
from data.tables import build_tables, load_table
from nusc_fixture import parked_car_world
from vlp.eval import pdms
from vlp.eval.metrics import table_column

T = 0.5 * np.arange(1, 7)  # waypoint times, s
LANE_W = 3.5


def road_map(x0: float = -80.0, x1: float = 300.0) -> MapData:
    """Two lanes along +x: the ego's centred on y = 0 (y in [-1.75, 1.75]; the kerb at y = -1.75), a left
    lane y in [1.75, 5.25]; the drivable area is their union. Centrelines as one straight arcline each."""
    layers = {k: [] for k in ("node", "polygon", "drivable_area", "road_segment", "lane", "lane_connector")}
    layers["arcline_path_3"], layers["connectivity"] = {}, {}

    def polygon(tok, pts):
        toks = []
        for i, (x, y) in enumerate(pts):
            layers["node"].append({"token": f"{tok}-n{i}", "x": x, "y": y})
            toks.append(f"{tok}-n{i}")
        layers["polygon"].append({"token": tok, "exterior_node_tokens": toks, "holes": []})
        return tok

    def rect(tok, y0, y1):
        return polygon(tok, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])

    layers["drivable_area"].append({"token": "da", "polygon_tokens": [rect("p-da", -LANE_W / 2, 1.5 * LANE_W)]})
    for name, yc in (("lane-ego", 0.0), ("lane-left", LANE_W)):
        layers["lane"].append({"token": name, "polygon_token": rect(f"p-{name}", yc - LANE_W / 2, yc + LANE_W / 2)})
        layers["arcline_path_3"][name] = [{"start_pose": [x0, yc, 0.0], "end_pose": [x1, yc, 0.0], "shape": "LSR",
                                           "radius": 999.0, "segment_length": [0.0, x1 - x0, 0.0]}]
        layers["connectivity"][name] = {"incoming": [], "outgoing": []}
    return MapData(location="road", file="maps/expansion/road.json", sha256="", layers=layers)


def car(x, y, vx=0.0, vy=0.0, category="vehicle.car", path=None, l=4.3, w=1.9):
    """An object at (x, y) heading +x; its logged future: `path (6, 2)` or constant velocity."""
    fut = np.asarray(path, float) if path is not None else np.stack([x + vx * T, y + vy * T], -1)
    return {"category": category, "x": x, "y": y, "yaw": 0.0, "l": l, "w": w, "vx": vx, "vy": vy,
            "fut_traj": fut, "fut_yaw": np.zeros(6), "fut_mask": np.ones(6, bool)}


def scenes(plans, speeds, objects=(), accel=0.0, yaw_rate=0.0, route=None, cfg=pdms.PDMSConfig()):
    """Scenes of N samples at the map's origin: sample i has the ego at `speeds[i]` and the objects
    `objects[i]`; the GT future (the route) is `route` or the plan."""
    plans = np.asarray(plans, float)
    n = len(plans)
    objects = list(objects) or [[] for _ in range(n)]
    gt = plans[:, :6] if route is None else np.asarray(route, float)
    toks = [f"s{i}" for i in range(n)]
    samples = {"sample_token": np.array(toks), "location": np.array(["road"] * n), "ego_translation": np.zeros((n, 3)),
               "ego_yaw": np.zeros(n), "ego_status_valid": np.ones(n, bool), "ego_fut_traj": gt,
               "ego_fut_mask": np.ones((n, 6), bool),
               "ego_status": np.stack([np.asarray(speeds, float), np.zeros(n), np.full(n, accel), np.zeros(n),
                                       np.full(n, yaw_rate), np.asarray(speeds, float)], -1)}
    rows = [(toks[i], o) for i in range(n) for o in objects[i]]
    agents = {k: np.array([o[k] for _, o in rows]) if rows else np.zeros((0, 6, 2) if k == "fut_traj" else (0, 6) if k in ("fut_yaw", "fut_mask") else 0)
              for k in ("category", "x", "y", "yaw", "l", "w", "vx", "vy", "fut_traj", "fut_yaw", "fut_mask")}
    agents["sample_token"] = np.array([t for t, _ in rows]) if rows else np.zeros(0, str)
    if not rows:
        agents["category"] = np.zeros(0, object)
    maps = {"road": pdms.PDMMap(road_map(), cfg)}
    return pdms.build_scenes(samples, agents, toks, gt, maps, plans.shape[1], cfg)


def straight(v, n=6):
    t = 0.5 * np.arange(1, n + 1)
    return np.stack([v * t, np.zeros(n)], -1)


def score_plans(plans, speeds, objects=(), **kw):
    scn = scenes(plans, speeds, objects, **kw)
    return pdms.pdm_scores(np.asarray(plans, float), scn)


# --------------------------------------------------------------------------- the tracker


def test_the_tracker_follows_a_straight_plan_at_constant_speed():
    traj = straight(10.0)[None]
    st = pdms.track(pdms.plan_poses(traj), pdms.initial_states([10.0], [0.0], [0.0], [0.0]))
    assert st.shape == (1, 31, 11)
    assert np.abs(st[0, 5::5, :2] - traj[0]).max() < 0.02
    assert np.abs(st[0, :, pdms.VX] - 10.0).max() < 0.05


@pytest.mark.parametrize("v, radius", [(8.0, 25.0), (5.0, 12.0)])
def test_the_tracker_follows_a_curved_plan_within_tolerance(v, radius):
    th = v * T / radius
    traj = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)[None]
    w = v / radius
    st = pdms.track(pdms.plan_poses(traj), pdms.initial_states([v], [0.0], [v * w], [w]))
    err = np.hypot(*(st[0, 5::5, :2] - traj[0]).T)
    assert err.max() < 0.35, err
    assert st[0, -1, pdms.H] == pytest.approx(th[-1], abs=0.1)  # it turned with the plan


def test_plan_poses_start_at_the_ego_and_pass_through_the_waypoints():
    traj = np.array([[[1.0, 0.0], [2.0, 1.0], [3.0, 2.0], [4.0, 3.0], [5.0, 4.0], [6.0, 5.0]]])
    p = pdms.plan_poses(traj)
    assert p.shape == (1, 31, 3)
    assert np.allclose(p[0, 0], 0.0)
    assert np.allclose(p[0, 5::5, :2], traj[0])
    assert np.allclose(p[0, 10, 2], np.pi / 4)  # heading of travel through the waypoint
    assert pdms.plan_poses(np.zeros((2, 8, 2))).shape == (2, 41, 3)  # 8 waypoints: 4 s


# --------------------------------------------------------------------------- sub-scores


def test_a_car_cutting_in_ahead_is_an_at_fault_collision_and_a_ttc_infraction():
    cut_in = car(12.0, LANE_W, vx=5.0, path=[[14.5, 0.0], [17.0, 0.0], [19.5, 0.0], [22.0, 0.0], [24.5, 0.0], [27.0, 0.0]])
    r = score_plans([straight(10.0), straight(10.0)], [10.0, 10.0], [[cut_in], []])
    assert r["nc"].tolist() == [0.0, 1.0]
    assert r["ttc"].tolist() == [0.0, 1.0]
    assert r["pdms"][0] == 0.0 and r["pdms"][1] > 0.5


def test_a_trajectory_clipping_the_kerb_fails_drivable_area_compliance():
    kerb = np.stack([10.0 * T, -np.minimum(T, 1.5)], -1)  # drifts 1.5 m right: the right corners leave the road
    inside = np.stack([10.0 * T, -np.minimum(T, 1.5) * 0.4], -1)  # 0.6 m right: stays inside
    r = score_plans([kerb, inside, straight(10.0)], [10.0] * 3)
    assert r["dac"].tolist() == [0.0, 1.0, 1.0]
    assert r["pdms"][0] == 0.0


def test_a_harsh_brake_is_uncomfortable_a_steady_plan_is_not():
    x = np.where(T <= 1.5, 12.0 * T - 4.0 * T ** 2, 9.0)  # 12 m/s to a stop at 8 m/s^2
    brake = np.stack([x, np.zeros(6)], -1)
    gentle = np.stack([12.0 * T - 0.5 * T ** 2, np.zeros(6)], -1)  # 1 m/s^2
    r = score_plans([brake, gentle, straight(12.0)], [12.0] * 3)
    assert r["c"].tolist() == [0.0, 1.0, 1.0]
    scn = scenes([brake], [12.0])
    st = pdms.track(pdms.plan_poses(brake[None]), scn.init)
    assert pdms.comfort_values(st)["lon_accel"].min() < pdms.COMFORT_BOUNDS["lon_accel"][0]


def test_a_parked_ego_hit_from_behind_is_not_at_fault():
    behind = car(-15.0, 0.0, vx=8.0)  # runs into the ego's rear at about 1.5 s
    parked = np.zeros((6, 2))
    plans = [parked, straight(2.0)]
    scn = scenes(plans, [0.0, 2.0], [[behind], [behind]])
    r = pdms.pdm_scores(np.asarray(plans), scn)
    assert r["nc"].tolist() == [1.0, 1.0]  # stopped ego; moving ego hit from behind (rear collision)
    assert r["ttc"][0] == 1.0  # a stopped ego has no time-to-collision infraction
    cfg = pdms.PDMSConfig()
    st = pdms.track(pdms.plan_poses(np.asarray(plans)), scn.init)
    for i in range(2):  # the boxes do overlap: the collision is there and is judged not at fault
        c = np.stack([st[i, :, 0] + cfg.ego_centre_x, st[i, :, 1]], -1)
        o = np.stack([scn.ax[i, 0, :31], scn.ay[i, 0, :31]], -1)
        assert pdms.obb_overlap(c, st[i, :, pdms.H], cfg.ego_length, cfg.ego_width, o, 0.0, 4.3, 1.9).any()


def test_driving_into_a_parked_car_or_a_static_object():
    parked_car = car(9.0, 0.0)
    cone = car(9.0, 0.0, category="movable_object.trafficcone", l=0.4, w=0.4)
    r = score_plans([straight(5.0)] * 3, [5.0] * 3, [[parked_car], [cone], []])
    assert r["nc"].tolist() == [0.0, 0.5, 1.0]  # a vehicle 0, a static object 0.5
    assert r["ttc"][:2].tolist() == [0.0, 0.0]


def test_ep_is_progress_over_the_larger_progress_after_nc_and_dac():
    sub = {"nc": np.array([1.0, 1.0, 0.0, 1.0]), "dac": np.ones(4), "ttc": np.ones(4), "c": np.ones(4),
           "progress": np.array([20.0, 10.0, 40.0, 8.0])}
    groups = np.array([0, 0, 1, 1])
    r = pdms.aggregate(sub, groups)
    assert r["ep"].tolist() == [1.0, 0.5, 0.0, 1.0]  # group 1: the colliding one's progress counts 0
    assert r["pdms"].tolist() == pytest.approx([1.0, (5 + 2.5 + 2) / 12, 0.0, 1.0])


def test_ep_is_one_when_the_larger_progress_is_under_5_m():
    sub = {"nc": np.array([1.0, 1.0, 1.0, 0.5]), "dac": np.array([1.0, 1.0, 0.0, 1.0]), "ttc": np.ones(4),
           "c": np.ones(4), "progress": np.array([3.0, 1.0, 4.0, 0.5])}
    r = pdms.aggregate(sub, np.array([0, 0, 1, 1]))
    assert r["ep"].tolist() == [1.0, 1.0, 0.0, 1.0]  # multi = 0 keeps EP 0
    assert r["pdms"][3] == pytest.approx(0.5)


def test_ep_of_a_plan_is_normalised_by_the_reference_planners_progress():
    blocker = car(8.0, 0.0)  # parked 2.4 m ahead of the ego's front: nobody can progress 5 m
    r = score_plans([straight(10.0), straight(5.0), np.zeros((6, 2))], [10.0, 10.0, 0.0], [[], [], [blocker]])
    assert r["ep"][0] == pytest.approx(r["progress"][0] / max(r["progress"][0], r["ref_progress"][0]))
    assert r["ep"][1] == pytest.approx(r["progress"][1] / max(r["progress"][1], r["ref_progress"][1]))
    assert r["ref_progress"][1] > r["progress"][1] > 5.0  # the reference drives on at 10 m/s and more
    assert r["ep"][1] < r["ep"][0] <= 1.0
    assert max(r["progress"][2], r["ref_progress"][2]) < 5.0 and r["ep"][2] == 1.0


def test_pdms_combines_the_sub_scores_per_sample():
    r = score_plans([straight(10.0), straight(3.0)], [10.0, 8.0])
    expect = r["nc"] * r["dac"] * (5 * r["ttc"] + 5 * r["ep"] + 2 * r["c"]) / 12
    assert r["pdms"] == pytest.approx(expect)


# --------------------------------------------------------------------------- the reference planner


def test_the_reference_planner_stops_behind_a_stopped_car_and_speeds_up_on_a_free_road():
    scn = scenes([straight(10.0), straight(10.0)], [10.0, 10.0], [[car(30.0, 0.0)], []])
    states, ref = pdms.reference_planner(scn, 31)
    assert ref["nc"].tolist() == [1.0, 1.0]
    assert states[0, -1, pdms.X] + pdms.PDMSConfig().ego_centre_x + pdms.EGO_LENGTH_M / 2 < 30.0 - 4.3 / 2
    assert states[1, -1, pdms.VX] > 10.5  # IDM towards 15 m/s at 1.5 m/s^2
    assert np.abs(states[1, :, pdms.Y]).max() < 1.1  # on one of the offsets of the lane centreline


def test_the_route_follows_the_lane_the_gt_future_runs_along():
    lane_change = np.stack([10.0 * T, np.minimum(T, 1.5) / 1.5 * LANE_W], -1)  # into the left lane
    scn = scenes([lane_change], [10.0])
    cl = scn.centreline[0]
    assert cl[0, 1] == pytest.approx(0.0, abs=1e-6)  # behind: the ego's lane
    assert cl[-1, 1] == pytest.approx(LANE_W, abs=1e-6)  # ahead: the left lane's centreline
    assert cl[-1, 0] > 80.0


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def work(synth_root_noimg, tmp_path_factory):
    w = tmp_path_factory.mktemp("pdms_work")
    build_tables(synth_root_noimg, None, w, progress=False)
    return w


def test_evaluate_protocol_pdms_writes_per_sample_scores_and_means(work, capsys):
    import pyarrow.parquet as pq

    assert cli.main(["evaluate", "--baseline", "gt", "--work", str(work), "--split", "val", "--protocol", "pdms"]) == 0
    out = capsys.readouterr().out
    assert "PDMS" in out and "3.0 s" in out
    path = work / "baselines" / "gt" / "eval-val-pdms.json"
    res = json.loads(path.read_text())
    assert res["protocol"] == "pdms" and res["horizon_s"] == 3.0
    tab = pq.read_table(str(path).replace(".json", ".samples.parquet")).to_pydict()
    assert len(tab["sample_token"]) == res["n_samples"]
    ev = [i for i, e in enumerate(tab["evaluated"]) if e]
    assert len(ev) == res["n_evaluated"] > 0
    for k in ("pdms", "nc", "dac", "ttc", "ep", "c"):
        assert res["pdms"][k.upper() if k != "pdms" else "PDMS"] == pytest.approx(np.mean([tab[k][i] for i in ev]), abs=1e-5)
    for i in ev:
        p = tab["nc"][i] * tab["dac"][i] * (5 * tab["ttc"][i] + 5 * tab["ep"][i] + 2 * tab["c"][i]) / 12
        assert tab["pdms"][i] == pytest.approx(p, abs=1e-5)
    assert all(tab["pdms"][i] is None for i, e in enumerate(tab["evaluated"]) if not e)
    # the reference planner as a planner, compared side by side
    assert cli.main(["evaluate", "--baseline", "pdm-ref", "--work", str(work), "--split", "val", "--protocol", "pdms",
                     "--compare", str(path)]) == 0
    out = capsys.readouterr().out
    assert "pdm-ref" in out and "gt" in out


def test_pdms_needs_a_map_and_refuses_a_rotated_footprint(work, tmp_path, capsys):
    assert cli.main(["evaluate", "--baseline", "gt", "--work", str(work), "--split", "val", "--protocol", "pdms",
                     "--rotate-footprint"]) == 2
    assert "--rotate-footprint" in capsys.readouterr().err
    assert cli.main(["evaluate", "--baseline", "gt", "--work", str(work), "--split", "val", "--protocol", "pdms",
                     "--dataroot", str(tmp_path)]) == 2
    assert "map expansion" in capsys.readouterr().err
    assert cli.main(["evaluate", "--baseline", "gt", "--work", str(work), "--split", "val", "--ego-centre-x", "0"]) == 2


def test_arcline_paths_are_discretised_as_the_devkit_turns():
    """Real nuScenes centrelines are arcs: a quarter circle left of radius 10, then 5 m straight, then right."""
    arc = {"start_pose": [0.0, 0.0, 0.0], "shape": "LSR", "radius": 10.0,
           "segment_length": [np.pi / 2 * 10.0, 5.0, np.pi / 2 * 10.0]}
    pts = pdms.arcline_points([arc], 0.5)
    quarter = np.argmin(np.hypot(pts[:, 0] - 10.0, pts[:, 1] - 10.0))
    assert pts[quarter, :2] == pytest.approx([10.0, 10.0], abs=1e-6) and pts[quarter, 2] == pytest.approx(np.pi / 2)
    assert pts[-1] == pytest.approx([20.0, 25.0, 0.0], abs=1e-6)  # up 5 m, then a quarter circle right
    assert np.hypot(*np.diff(pts[:, :2], axis=0).T).max() <= 0.5 + 1e-9


def test_pdms_on_a_nuscenes_format_dataroot_without_lane_centrelines(tmp_path, capsys):
    """build-tables output of a hand-made nuScenes-format dataroot: a road polygon, no lanes or arclines
    (the route is the GT path itself), a car parked ahead of the ego."""
    import pyarrow.parquet as pq

    root, work = parked_car_world(tmp_path)
    scores = {}
    for b in ("gt", "const-vel"):
        assert cli.main(["evaluate", "--baseline", b, "--work", str(work), "--split", "val", "--protocol", "pdms"]) == 0
        tab = pq.read_table(work / "baselines" / b / "eval-val-pdms.samples.parquet").to_pydict()
        scores[b] = {k: [v for v, e in zip(tab[k], tab["evaluated"]) if e] for k in ("nc", "dac", "pdms")}
    assert len(scores["gt"]["nc"]) == 2  # the two keyframes with 6 future keyframes
    assert scores["gt"]["nc"] == [1.0, 1.0] and scores["gt"]["dac"] == [1.0, 1.0]
    # sample 1 moves at 5 m/s: constant velocity drives into the parked car (at fault); the GT stops short
    assert scores["const-vel"]["nc"][1] == 0.0 and scores["const-vel"]["pdms"][1] == 0.0


def test_eight_waypoints_are_scored_over_4_s(work):
    samples, agents = load_table(work, "samples"), load_table(work, "agents")
    toks = table_column(samples, "sample_token").astype(str)[:12].tolist()
    gt = np.nan_to_num(table_column(samples, "ego_fut_traj", (6, 2)).astype(np.float64)[:12])
    step = gt[:, 5] - gt[:, 4]
    traj8 = np.concatenate([gt, gt[:, 5:6] + step[:, None] * np.array([1.0, 2.0])[None, :, None]], axis=1)
    res8 = pdms.evaluate_pdms({"sample_token": toks, "traj": traj8}, samples, agents, pdms.dataroot_for(work), "x")
    res6 = pdms.evaluate_pdms({"sample_token": toks, "traj": gt}, samples, agents, pdms.dataroot_for(work), "x")
    assert (res8["horizon_s"], res8["n_waypoints"], res6["horizon_s"]) == (4.0, 8, 3.0)
    ok = res8["_arrays"]["evaluated"]
    assert ok.any() and (res8["_arrays"]["progress"][ok] >= res6["_arrays"]["progress"][ok] - 0.5).all()
    with pytest.raises(pdms.VLPError, match="6 or 8"):
        pdms.evaluate_pdms({"sample_token": toks, "traj": gt[:, :4]}, samples, agents, pdms.dataroot_for(work), "x")


def test_evaluate_run_protocol_pdms_takes_the_dataroot_from_the_runs_config(work, tmp_path, monkeypatch, capsys):
    samples = load_table(work, "samples")
    val = np.flatnonzero(np.array(samples.column("split").to_pylist()) == "val")
    toks = table_column(samples, "sample_token").astype(str)[val].tolist()
    gt = np.nan_to_num(table_column(samples, "ego_fut_traj", (6, 2)).astype(np.float32)[val])

    def predict(run_dir, split, dataroot=None, work=None, batch_size=8, checkpoint=None):
        return {"sample_token": toks, "traj": gt, "n_params": 7, "latency_ms": 1.0}

    monkeypatch.setattr("vlp.eval.evaluate.predict", predict)
    monkeypatch.setattr("vlp.eval.evaluate.reference_param_count", lambda config: 7)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"data": {"work": str(work), "dataroot": pdms.dataroot_for(work)},
                                                 "vlp": {"mode": "none"}}))
    assert cli.main(["evaluate", "--run", str(run), "--split", "val", "--protocol", "pdms"]) == 0
    res = json.loads((run / "eval-val-pdms.json").read_text())
    assert res["protocol"] == "pdms" and res["n_evaluated"] > 0 and res["pdms_setup"]["dataroot"] == pdms.dataroot_for(work)
    direct = pdms.evaluate_pdms({"sample_token": toks, "traj": gt}, samples, load_table(work, "agents"),
                                pdms.dataroot_for(work), "val")
    assert res["pdms"] == pytest.approx(direct["pdms"])  # the run's plans, scored as the API scores them
    # the reference rows beside it, through the same PDM score
    assert {"const-vel", "ego-mlp"} <= set(res["references"])
    assert 0.0 <= res["references"]["const-vel"]["pdms"]["PDMS"] <= 1.0 and "L2" not in res["references"]["const-vel"]
    out = capsys.readouterr().out
    assert "eval-val-pdms.json" in out and "const-vel" in out.split("protocol pdms")[0]
