"""Closed loop: the step-wise world (data/synth_sim.TrafficSim, data/synth_world.World), its
infractions in hand-built cases, the CARLA-style scores (vlp/eval/drive.py) and `cli.py drive`."""
from __future__ import annotations

import hashlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

import cli
from data.synth_map import build_city
from data.synth_sim import SimConfig, TrafficSim, simulate_scene
from data.synth_world import World, WorldConfig
from vlp.eval import drive as D

# Digests of the batch simulator's scenes and of a small dataset (rear-axle ego poses), as the right-of-way
# rule, the spawn check and the T-junctions' light phases (branch i20-sim) write them: the step-wise world
# and the functions factored out of generate() change no byte. A deliberate change of the world's output
# updates them (before: 77105d6c... / ec9a1fb6... and 237bc86e..., main at dc6758f).
SCENE_DIGESTS = {"boston-seaport": "180cf85ef044c42283132451a387950f9ccba83d831c3414603bbd434406a8a2",
                 "singapore-onenorth": "4d5ccd2e630b15975251c2a6ffcf6117b44da8f15eb06922b52b0c1763f35387"}
DATASET_DIGEST = "3c41440f4240000ebaa5e40a537b5421d79be5fee7f52944608f2e72d3f36d90"  # 2 scenes, seed 3, 64x36
# the same without vlp_stop_points.json, the one file added since (issue 19's stop target): the digest of before
DATASET_DIGEST_WITHOUT_STOP_POINTS = "a68f0eb38bd340134139eee78a97e295a0b74b52711c8964f1934eeaacdf8348"


def _sim_digest(sim) -> str:
    h = hashlib.sha256()
    for f in ("t", "ego_xy", "ego_yaw", "ego_v", "key_steps", "size", "xy", "yaw", "speed", "present", "role"):
        a = np.ascontiguousarray(getattr(sim, f))
        h.update(f.encode()); h.update(str(a.dtype).encode()); h.update(a.tobytes())
    h.update("|".join(sim.cat).encode()); h.update(repr(sorted(sim.events.items())).encode())
    return h.hexdigest()


@pytest.fixture(scope="module")
def boston():
    return build_city("boston-seaport")


def test_batch_simulator_unchanged():
    for loc, digest in SCENE_DIGESTS.items():
        assert _sim_digest(simulate_scene(build_city(loc), np.random.default_rng([0, 0, 0]), SimConfig())) == digest, loc


def test_dataset_synth_writes_unchanged(tmp_path):
    from data.synth import generate

    generate(tmp_path, scenes=2, seed=3, image_size=(64, 36), progress=False)
    lines = sorted(f"{hashlib.sha256(p.read_bytes()).hexdigest()}  ./{p.relative_to(tmp_path)}"
                   for p in tmp_path.rglob("*") if p.is_file())
    assert hashlib.sha256("\n".join(lines).encode()).hexdigest() == DATASET_DIGEST
    rest = [ln for ln in lines if not ln.endswith("/vlp_stop_points.json")]  # every other byte is as it was
    assert len(rest) == len(lines) - 1
    assert hashlib.sha256("\n".join(rest).encode()).hexdigest() == DATASET_DIGEST_WITHOUT_STOP_POINTS


def test_step_api_is_the_batch_simulator(boston):
    """Stepping a TrafficSim by hand gives simulate_scene's scene; objects_at(t) matches its keyframes."""
    cfg = SimConfig(duration=4.0)
    ref = simulate_scene(boston, np.random.default_rng([5, 1, 0]), cfg)
    sim = TrafficSim(boston, np.random.default_rng([5, 1, 0]), cfg)
    for _ in range(sim.n_steps):
        sim.step()
    got = sim.scene()
    assert _sim_digest(got) == _sim_digest(ref)
    k = 3
    xy, yaw, spd, pres = sim.objects_at(float(ref.t[ref.key_steps[k]]), sim.S_rec[ref.key_steps[k]], sim.V_rec[ref.key_steps[k]])
    np.testing.assert_array_equal(xy, ref.xy[k])
    np.testing.assert_array_equal(pres, ref.present[k])


def test_reactive_traffic_brakes_for_a_stopped_ego(boston):
    """A vehicle behind the ego on its lane follows the log's ego when non-reactive, the driven ego when reactive."""
    seed = (0, 0, 3, D.ROUTE_STREAM)
    never_moves = lambda w: np.zeros((6, 2))  # noqa: E731
    out = {}
    for reactive in (True, False):
        w = World(boston, WorldConfig(route_s=8.0, slack_s=0.0, stuck_s=100.0, reactive=reactive)).reset(seed)
        w.sensors(images=False)
        while not w.done:
            w.step(never_moves(w))
            w.sensors(images=False)
        out[reactive] = [e.kind for e in w.events]
    # reactive: nobody drives into the standing ego; non-reactive: the replayed follower does (not at fault)
    assert "collision_not_at_fault" not in out[True]
    assert "collision_vehicle" not in out[False]


# --------------------------------------------------------------------------- hand-built infractions


def _world(cm, **kw):
    cfg = dict(route_s=20.0, stuck_s=100.0)
    cfg.update(kw)
    w = World(cm, WorldConfig(**cfg)).reset((0, 0, 1, D.ROUTE_STREAM))
    w.sensors(images=False)
    return w


def _place(w, arc: float, v: float, t: float | None = None):
    """Put the ego on its route at arc length `arc` (absolute), speed v; optionally set the clock."""
    p, h = w.route_point(np.array(arc))
    w.x, w.y, w.yaw, w.v, w.s_ego = float(p[0]), float(p[1]), float(h), v, arc
    w.track_t, w.track_xy, w.track_yaw = [w.t - 0.1, w.t], [p.copy(), p.copy()], [float(h), float(h)]
    if t is not None:
        w.t = t
        w.track_t = [t - 0.1, t]
    w.moved = [(w.t, w.x, w.y)]
    w.events = []


def _no_objects(w, boxes=()):
    """Replace the world's objects by hand-built boxes [(category, xy, yaw, (w, l, h), speed)]."""
    cats = [b[0] for b in boxes]
    w.live.cat = cats
    w.live.obj_size = np.array([b[3] for b in boxes], float).reshape(-1, 3)
    xy = np.array([b[1] for b in boxes], float).reshape(-1, 2)
    yaw = np.array([b[2] for b in boxes], float)
    spd = np.array([b[4] for b in boxes], float)
    w.objects = lambda tau: (xy, yaw, spd, np.ones(len(boxes), bool))
    w.poles = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))


def _drive_straight(w, seconds: float, acc: float = 0.0):
    for _ in range(int(round(seconds / w.cfg.ctrl_dt))):
        w.tick(acc, 0.0)
        w.check()
        if w.done:
            break


def _light_at(w, red: bool) -> tuple:
    """A stop line of the route and a time (>= 0) when its light is red (or green)."""
    st, node, appr = w.stops[0]
    for t in np.arange(0.0, 40.0, 0.1):
        state = int(w.cm.light_state(np.array([node]), np.array([appr]), float(t))[0])
        if (state == w.cm.RED) == red and (red or state == w.cm.GREEN_STATE):
            return st, float(round(t, 1))
    raise AssertionError("no such time")


def test_red_light_run_detected_and_green_not(boston):
    for red in (True, False):
        w = _world(boston)
        _no_objects(w)
        st, t = _light_at(w, red)
        _place(w, st - w.body[1] / 2 + w.cfg.red_tol_m - 0.5, 10.0, t)  # the bumper 0.5 m before the line
        _drive_straight(w, 0.3)
        kinds = [e.kind for e in w.events]
        assert kinds.count("red_light") == (1 if red else 0), (red, kinds)


def test_rear_end_is_a_vehicle_collision_and_being_rear_ended_is_not(boston):
    w = _world(boston)
    _place(w, w.s_start + 5.0, 8.0)
    p, h = w.route_point(np.array(w.s_start + 5.0 + 7.0))
    _no_objects(w, [("vehicle.car", p, float(h), (1.9, 4.5, 1.7), 0.0)])  # a car standing 7 m ahead
    _drive_straight(w, 1.5)
    assert [e.kind for e in w.events if e.kind.startswith("collision")] == ["collision_vehicle"]
    # the ego at rest, a car runs into it from behind: recorded, not penalised
    w = _world(boston)
    _place(w, w.s_start + 5.0, 0.0)
    p, h = w.route_point(np.array(w.s_start + 5.0 - 3.0))
    _no_objects(w, [("vehicle.car", p, float(h), (1.9, 4.5, 1.7), 5.0)])
    _drive_straight(w, 0.2)
    assert [e.kind for e in w.events] == ["collision_not_at_fault"]
    # a pedestrian and a barrier ahead: each once, with its own kind
    w = _world(boston)
    _place(w, w.s_start + 5.0, 6.0)
    p1, h1 = w.route_point(np.array(w.s_start + 10.0))
    p2, h2 = w.route_point(np.array(w.s_start + 16.0))
    _no_objects(w, [("human.pedestrian.adult", p1, float(h1), (0.7, 0.7, 1.8), 0.0),
                    ("movable_object.barrier", p2, float(h2), (2.5, 0.5, 1.0), 0.0)])
    _drive_straight(w, 2.5)
    assert [e.kind for e in w.events if e.kind.startswith("collision")] == ["collision_pedestrian", "collision_static"]


def test_off_road_detected(boston):
    w = _world(boston)
    _no_objects(w)
    arc = w.s_start + 5.0
    p, h = w.route_point(np.array(arc))
    n = np.array([-math.sin(h), math.cos(h)])
    off = next(d for d in np.arange(3.0, 30.0, 0.5) if not w.road.on_road((p + d * n)[None])[0]
               and not w.road.on_road((p + (d - 2.5) * n)[None])[0])
    _place(w, arc, 0.0)
    w.x, w.y = float(p[0] + off * n[0]), float(p[1] + off * n[1])
    w.check()
    assert "off_road" in [e.kind for e in w.events]
    _place(w, arc, 0.0)  # back on the lane: no new event
    w.offroad = False
    w.check()
    assert "off_road" not in [e.kind for e in w.events]


def test_stuck_and_timeout_end_the_route(boston):
    w = World(boston, WorldConfig(route_s=6.0, slack_s=2.0, stuck_s=3.0)).reset((0, 0, 1, D.ROUTE_STREAM))
    w.sensors(images=False)
    while not w.done:
        w.step(np.zeros((6, 2)))
        w.sensors(images=False)
    # it brakes from its start speed to rest within a second, then 3 s without moving 1 m
    assert w.ended_by == "stuck" and 3.0 <= w.t <= 4.1 and w.completion < 0.5
    w = World(boston, WorldConfig(route_s=6.0, slack_s=2.0, stuck_s=100.0)).reset((0, 0, 1, D.ROUTE_STREAM))
    w.sensors(images=False)
    crawl = np.stack([0.5 * 0.5 * np.arange(1, 7), np.zeros(6)], 1)  # 0.5 m/s
    while not w.done:
        w.step(crawl)
        w.sensors(images=False)
    assert w.ended_by == "timeout" and abs(w.t - 8.0) < 0.15 and 0 < w.completion < 1


# --------------------------------------------------------------------------- scores


def test_penalty_arithmetic():
    assert D.driving_score(0.8, {"collision_pedestrian": 1, "red_light": 2}) == pytest.approx(100 * 0.8 * 0.5 * 0.7 * 0.7)
    assert D.driving_score(1.0, {"collision_vehicle": 1, "collision_static": 1}) == pytest.approx(100 * 0.6 * 0.65)
    assert D.driving_score(0.5, {"off_road": 3, "stuck": 1}) == pytest.approx(50.0)  # no factor: completion only
    assert D.is_success("completed", {"off_road": 0, "red_light": 0})
    assert not D.is_success("completed", {"off_road": 1})
    assert not D.is_success("timeout", {})
    rows = [{"driving_score": 42.0, "completion": 1.0, "success": False, "length_m": 100.0, "steps": 10,
             "collision_not_at_fault": 1, "render_s": 1.0, "model_s": 2.0, "sim_s": 0.5,
             **{k: (1 if k == "red_light" else 0) for k in D.INFRACTIONS}},
            {"driving_score": 100.0, "completion": 1.0, "success": True, "length_m": 100.0, "steps": 10,
             "collision_not_at_fault": 0, "render_s": 1.0, "model_s": 2.0, "sim_s": 0.5,
             **{k: 0 for k in D.INFRACTIONS}}]
    s = D.summarise(rows)
    assert s["driving_score"] == pytest.approx(71.0) and s["success_rate"] == pytest.approx(50.0)
    assert s["infractions"]["red_light"] == 1 and s["infractions_per_km"]["red_light"] == pytest.approx(5.0)
    assert s["ms_per_step"]["model"] == pytest.approx(1000.0 * (2.0 + 2.0) / 20)


def test_routes_are_held_out_and_deterministic():
    wcfg = WorldConfig(route_s=10.0)
    a = D.make_routes(2, 7, ("boston-seaport",), wcfg)
    b = D.make_routes(2, 7, ("boston-seaport",), wcfg)
    assert [r.seed for r in a] == [r.seed for r in b] and all(len(r.seed) == 4 for r in a)  # training scenes: 3
    assert all(r.info["lights"] >= 1 and r.info["length_m"] >= 15 for r in a)


def test_same_seed_same_driving_score_to_the_last_digit():
    wcfg = WorldConfig(route_s=8.0)
    rows = []
    for _ in range(2):
        routes = D.make_routes(1, 3, ("singapore-onenorth",), wcfg)
        rows.append(D.drive(D.ConstVelPlanner(), routes, wcfg, progress=False)["routes"][0])
    keep = lambda r: {k: v for k, v in r.items() if not k.endswith("_s")}  # noqa: E731  (timings differ)
    assert keep(rows[0]) == keep(rows[1])
    assert repr(rows[0]["driving_score"]) == repr(rows[1]["driving_score"])


def test_expert_completes_its_routes_without_running_lights():
    wcfg = WorldConfig(route_s=20.0)
    routes = D.make_routes(1, 0, D.CITIES, wcfg)
    res = D.drive(D.ExpertPlanner(), routes, wcfg, progress=False)
    for r in res["routes"]:
        assert r["ended_by"] == "completed" and r["completion"] == 1.0, r
        assert r["red_light"] == r["off_road"] == r["stuck"] == r["timeout"] == 0, r
    # a planner that cannot see does worse than the privileged driver on the same routes
    cv = D.drive(D.ConstVelPlanner(), routes, wcfg, progress=False)
    assert cv["summary"]["driving_score"] < res["summary"]["driving_score"]


# --------------------------------------------------------------------------- the model's inputs and the CLI


def test_closed_loop_sample_matches_the_tables_for_a_logged_drive(boston):
    """Replaying the log's ego, the in-memory sample's ego status, CAN bus and cam2ego equal what
    build-tables + DrivingDataset make of the same poses (the same code path)."""
    from vlp.model.config import Config

    cfg = Config()
    w = World(boston, WorldConfig(route_s=4.0)).reset((0, 0, 1, D.ROUTE_STREAM))
    b = D.SampleBuilder(cfg, w, with_images=False)
    for j in range(D.PREROLL, 0, -1):
        b.add(w.sensors(-0.5 * j, images=False))
    it = b.add(w.sensors(images=False))
    # the log's ego moved at its logged speed: ego_status speed ~ the finite difference of its positions
    tr = np.array([f.lidar_pose["translation"] for f in b.frames])
    v_fd = np.linalg.norm(tr[-1, :2] - tr[-2, :2]) / 0.5
    assert it.ego_status[5] == pytest.approx(v_fd, rel=1e-5) and it.ego_status[5] > 1.0
    assert it.intrinsics.shape == (6, 3, 3) and it.cam2ego.shape == (6, 4, 4)
    # CAM_FRONT sits ahead of the ego origin, looking forward (optical axis = ego x)
    assert it.cam2ego[0][0, 2] == pytest.approx(1.0, abs=0.02) and it.cam2ego[0][0, 3] > 1.0
    assert it.prev == b.items[-2].token and it.command in (0, 1, 2)


def test_drive_cli_end_to_end_on_a_tiny_run(tmp_path, synth_root, capsys):
    from data.tables import build_tables
    from vlp.model import config as C
    from vlp.train.train import train

    work = tmp_path / "work"
    build_tables(synth_root, None, work, progress=False)
    cfg = C.build("tiny", {"data": {"dataroot": str(synth_root), "work": str(work)}, "vlp": {"mode": "none"},
                           "train": {"epochs": 1, "max_steps": 1}})
    train(cfg, tmp_path / "run", progress=False)
    out = tmp_path / "drive"
    assert cli.main(["drive", "--run", str(tmp_path / "run"), "--work", str(work), "--dataroot", str(synth_root),
                     "--routes", "1", "--seconds", "3", "--slack-seconds", "1", "--cities", "singapore-onenorth",
                     "--out", str(out), "--gif", "0"]) == 0
    doc = json.loads((out / "drive.json").read_text())
    assert doc["routes"] == 1 and 0 <= doc["driving_score"] <= 100 and len(doc["per_route"]) == 1
    assert set(doc["infractions"]) == set(D.INFRACTIONS) and doc["ms_per_step"]["render"] > 0
    import pyarrow.parquet as pq

    t = pq.read_table(out / "drive.routes.parquet")
    assert t.num_rows == 1 and "driving_score" in t.column_names
    from PIL import Image

    with Image.open(out / "drive.route-0.gif") as im:
        assert im.n_frames == doc["per_route"][0]["steps"] >= 2
    printed = capsys.readouterr().out
    assert "driving score" in printed and "worst routes" in printed
    # bad input: one line, exit 2
    assert cli.main(["drive", "--baseline", "expert", "--work", str(work), "--dataroot", str(tmp_path),
                     "--routes", "1", "--out", str(out)]) == 2
    assert "map expansion" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cli.main(["drive", "--run", str(tmp_path / "run"), "--work", str(work), "--dataroot", str(synth_root),
                  "--routes", "1", "--threads", "0", "--out", str(out)])
    assert e.value.code == 2 and "--threads" in capsys.readouterr().err


def test_the_closed_loop_follows_the_written_pose_convention(monkeypatch):
    """The world writes the ego pose at the rear axle (data/synth.py: REAR_AXLE_M behind the body
    centre); the closed loop derives that offset from `ego_poses_at`, reads the plans in that frame, and
    would follow a change of it: with the pose at the body centre instead, the expert drives its route
    as before (same end, same infractions)."""
    import data.synth_world as SW
    from data.synth import REAR_AXLE_M, body_poses_at

    wcfg = WorldConfig(route_s=10.0)
    routes = D.make_routes(1, 2, ("boston-seaport",), wcfg)
    w = World(build_city("boston-seaport"), wcfg)
    np.testing.assert_allclose(w.pose_xy(np.zeros(2), np.array(0.0)), [-REAR_AXLE_M, 0.0], atol=1e-12)
    base = D.drive(D.ExpertPlanner(), routes, wcfg, progress=False)["routes"][0]
    monkeypatch.setattr(SW, "ego_poses_at", body_poses_at)
    w = World(build_city("boston-seaport"), wcfg)
    np.testing.assert_allclose(w.pose_xy(np.zeros(2), np.array(0.0)), [0.0, 0.0], atol=1e-12)
    moved = D.drive(D.ExpertPlanner(), routes, wcfg, progress=False)["routes"][0]
    assert moved["ended_by"] == base["ended_by"] == "completed"
    assert [e["kind"] for e in moved["events"]] == [e["kind"] for e in base["events"]]
    assert abs(moved["seconds"] - base["seconds"]) <= 0.5


# --------------------------------------------------------------------------- the camera planner's fast path


def _random_run(path: Path, overrides: dict) -> Path:
    """A run folder (config.json + checkpoints/last.pt) of a randomly initialised `tiny` model whose
    BatchNorm statistics are not the identity (so eval mode matters), no training needed."""
    import torch

    from vlp.core.fileio import write_json_atomic
    from vlp.model import config as C
    from vlp.model.model import DrivingModel
    from vlp.train.train import ckpt_dir, save_checkpoint

    cfg = C.build("tiny", overrides)
    torch.manual_seed(0)
    model = DrivingModel(cfg.model)
    g = torch.Generator().manual_seed(1)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)
    path.mkdir(parents=True)
    write_json_atomic(path / "config.json", cfg.to_dict())
    save_checkpoint(ckpt_dir(path) / "last.pt", {"model": model.state_dict()})
    return path


def _plans(planner, routes, wcfg, builders: list | None = None) -> list:
    """The plans `planner` makes driving `routes` (every planning step's waypoints); `builders` gets the
    SampleBuilder of each step."""
    got = []
    plan = planner.plan

    def spy(world, builder):
        if builders is not None:
            builders.append(builder)
        got.append(plan(world, builder))
        return got[-1]

    planner.plan = spy
    D.drive(planner, routes, wcfg, (160, 90), progress=False)
    return got


@pytest.mark.usefixtures("one_thread")
@pytest.mark.parametrize("regime,history", [("camera+ego", 1), ("camera-only", 1), ("camera+ego", 2)])
def test_reused_history_frames_give_the_plain_paths_plans_bit_for_bit(tmp_path, regime, history):
    """RunPlanner's fast path (a history frame that was an earlier step's current frame is not run
    through the cameras again: its image features, or in camera-only its BEV, are kept) plans exactly
    what recomputing every frame plans, and does skip the work."""
    from vlp.model.config import REGIMES

    run = _random_run(tmp_path / "run", {"model": {**REGIMES[regime], "history": history}})
    wcfg = WorldConfig(route_s=4.0, slack_s=0.0)
    routes = D.make_routes(1, 0, ("boston-seaport",), wcfg)
    fast, plain = D.RunPlanner(run), D.RunPlanner(run, reuse=False)
    calls = {}
    for name, pl in (("fast", fast), ("plain", plain)):
        calls[name] = {"image_features": 0, "history_bev": 0}
        for fn in calls[name]:
            real = getattr(pl.model, fn)
            setattr(pl.model, fn, lambda *a, _real=real, _fn=fn, _c=calls[name], **k: _c.__setitem__(_fn, _c[_fn] + 1) or _real(*a, **k))
    builders = []
    a, b = _plans(fast, routes, wcfg, builders), _plans(plain, routes, wcfg)
    steps = len(a)
    assert steps == len(b) >= 6
    for pa, pb in zip(a, b):
        np.testing.assert_array_equal(pa, pb)
    # the plain path runs the cameras of the current frame and of the history frames (one call) at each
    # step; the fast one only the current frame's once the history frames were current frames (from
    # step `history` on: before, the history holds the log's frames before t = 0)
    assert calls["plain"]["image_features"] == 2 * steps
    assert calls["fast"]["image_features"] == steps + history
    assert calls["plain"]["history_bev"] == steps
    assert calls["fast"]["history_bev"] == (history if regime == "camera-only" else steps)
    # not vacuous: the plans read the history frames' pixels (features of another frame would change them)
    import torch

    batch = builders[-1].batch()
    with torch.inference_mode():
        other = dict(batch, hist_images=batch["hist_images"].flip(-1))
        assert not torch.equal(plain.model(batch)["traj"], plain.model(other)["traj"])


@pytest.mark.usefixtures("one_thread")
def test_blind_twin_plans_the_same_without_rendering_the_cameras(tmp_path):
    """A model that reads no pixel gets blank images (no cameras rendered) and plans what it plans with them."""
    run = _random_run(tmp_path / "run", {"model": {"blind": True}})
    wcfg = WorldConfig(route_s=3.0, slack_s=0.0)
    routes = D.make_routes(1, 1, ("singapore-onenorth",), wcfg)
    blank = D.RunPlanner(run)
    assert not blank.needs_images
    seen = D.RunPlanner(run)
    seen.needs_images = True  # the cameras rendered, as open loop's images
    a, b = _plans(blank, routes, wcfg), _plans(seen, routes, wcfg)
    assert len(a) == len(b) >= 4
    for pa, pb in zip(a, b):
        np.testing.assert_array_equal(pa, pb)
    row = D.drive(blank, routes, wcfg, (160, 90), progress=False)["routes"][0]
    assert row["render_s"] == 0.0


@pytest.mark.usefixtures("one_thread")
def test_a_run_trained_with_the_depth_loss_drives(tmp_path):
    """The depth loss's target (from a lidar sweep the closed loop does not have) is no model input: a
    run trained with it (the small preset's `train.w_depth`) drives."""
    run = _random_run(tmp_path / "run", {"train": {"w_depth": 1.0}})
    wcfg = WorldConfig(route_s=2.0, slack_s=0.0)
    res = D.drive(D.RunPlanner(run), D.make_routes(1, 0, ("boston-seaport",), wcfg), wcfg, (160, 90), progress=False)
    assert res["summary"]["steps"] >= 3 and res["summary"]["cpu_ms_per_step"]["model"] > 0


@pytest.mark.usefixtures("one_thread")
def test_a_front_band_run_drives_on_the_band_the_dataset_would_cut(tmp_path):
    """model.front_band in the closed loop: each step's band is CAM_FRONT's rendered view, JPEG round trip
    and rows as DrivingDataset cuts them from the files; the images=false twin gets a blank band."""
    from data.synth import jpeg_bytes
    from vlp.model.band import decode_band

    run = _random_run(tmp_path / "run", {"model": {"front_band": True, "front_band_w": 160}})
    wcfg = WorldConfig(route_s=2.0, slack_s=0.0)
    routes = D.make_routes(1, 0, ("boston-seaport",), wcfg)
    builders = []
    plans = _plans(D.RunPlanner(run), routes, wcfg, builders)
    assert len(plans) >= 3 and all(np.isfinite(p).all() for p in plans)
    b = builders[-1]
    H, r0, r1 = b.band_geom
    assert (H, r1 - r0) == (90, b.items[-1].band.shape[1]) and r0 < 45 < r1  # the horizon is in the band
    kf = b.frames[-1]
    want = decode_band(io.BytesIO(jpeg_bytes(kf.images["CAM_FRONT"], b.quality)), 160, H, r0, r1)
    np.testing.assert_array_equal(b.items[-1].band, want)
    assert b.batch()["front_band"].shape == (1, 3, r1 - r0, 160) and want.any()
    zeroed = _random_run(tmp_path / "zeroed", {"model": {"front_band": True, "front_band_w": 160, "images": False}})
    builders = []
    _plans(D.RunPlanner(zeroed), routes, wcfg, builders)
    assert not builders[-1].items[-1].band.any()
