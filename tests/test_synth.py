"""Spec of the synthetic two-city world (`data/synth*.py`, `vlp synth`).

The fixtures `synth_root` (4 scenes, 160x90 JPEGs) and `synth_root_noimg` come from conftest.py.
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest

from vlp.core.errors import VLPError

V = "v1.0-synth"
TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")


def load(root: Path) -> dict:
    return {t: json.loads((root / V / f"{t}.json").read_text()) for t in TABLES}


def by_token(rows):
    return {r["token"]: r for r in rows}


def quat_matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def db(synth_root):
    return load(synth_root)


@pytest.fixture(scope="module")
def world20(tmp_path_factory):
    """20 scenes without images: enough for command and class statistics."""
    from data.synth import generate

    root = tmp_path_factory.mktemp("synth20")
    summary = generate(root, scenes=20, seed=0, images=False, progress=False)
    return root, summary


# ----------------------------------------------------------------------------- determinism


def test_same_seed_gives_the_same_bytes_and_another_seed_does_not(tmp_path):
    from data.synth import generate

    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for root, seed in ((a, 3), (b, 3), (c, 4)):
        generate(root, scenes=1, seed=seed, cities=("singapore-onenorth",), image_size=(48, 27), images=root != c,
                 progress=False)
    da, db_, dc = tree_digest(a), tree_digest(b), tree_digest(c)
    assert len([k for k in da if k.endswith(".jpg")]) == 6 * 40
    assert da == db_
    assert da[f"{V}/sample_annotation.json"] != dc[f"{V}/sample_annotation.json"]


def test_a_scene_does_not_depend_on_how_many_scenes_are_written(tmp_path, synth_root_noimg):
    from data.synth import generate

    generate(tmp_path, scenes=1, seed=0, images=False, progress=False)
    one = json.loads((tmp_path / V / "sample_annotation.json").read_text())
    four = json.loads((synth_root_noimg / V / "sample_annotation.json").read_text())
    assert one == four[:len(one)]


# ----------------------------------------------------------------------------- layout and references


def test_all_tables_maps_and_images_exist(synth_root, db):
    for t in TABLES:
        assert db[t], f"{t}.json is empty"
    for m in db["map"]:
        assert (synth_root / m["filename"]).is_file()
        assert m["log_tokens"]
    for loc in ("boston-seaport", "singapore-onenorth"):
        assert (synth_root / "maps" / "expansion" / f"{loc}.json").is_file()
    cams = [sd for sd in db["sample_data"] if sd["fileformat"] == "jpg"]
    assert len(cams) == 6 * len(db["sample"])
    from PIL import Image

    for sd in cams[::37]:
        im = Image.open(synth_root / sd["filename"])
        assert im.size == (sd["width"], sd["height"]) == (160, 90)
    assert all((synth_root / sd["filename"]).is_file() for sd in cams)
    lidar = [sd for sd in db["sample_data"] if sd["fileformat"] == "pcd"]
    assert len(lidar) == len(db["sample"])
    sizes = [(synth_root / sd["filename"]).stat().st_size for sd in lidar]  # float32 x 5 per point
    assert all(n > 0 and n % 20 == 0 for n in sizes)


def test_every_token_resolves(db):
    idx = {t: by_token(db[t]) for t in TABLES}

    def ok(table, tok, allow_empty=False):
        assert (allow_empty and tok == "") or tok in idx[table], f"dangling {table} token {tok!r}"

    for r in db["scene"]:
        ok("log", r["log_token"]); ok("sample", r["first_sample_token"]); ok("sample", r["last_sample_token"])
    for r in db["sample"]:
        ok("scene", r["scene_token"]); ok("sample", r["prev"], True); ok("sample", r["next"], True)
    for r in db["sample_data"]:
        ok("sample", r["sample_token"]); ok("ego_pose", r["ego_pose_token"])
        ok("calibrated_sensor", r["calibrated_sensor_token"])
        ok("sample_data", r["prev"], True); ok("sample_data", r["next"], True)
    for r in db["calibrated_sensor"]:
        ok("sensor", r["sensor_token"])
    for r in db["sample_annotation"]:
        ok("sample", r["sample_token"]); ok("instance", r["instance_token"]); ok("visibility", r["visibility_token"])
        for a in r["attribute_tokens"]:
            ok("attribute", a)
        ok("sample_annotation", r["prev"], True); ok("sample_annotation", r["next"], True)
    for r in db["instance"]:
        ok("category", r["category_token"])
        ok("sample_annotation", r["first_annotation_token"]); ok("sample_annotation", r["last_annotation_token"])
    for r in db["map"]:
        for lt in r["log_tokens"]:
            ok("log", lt)
    for t in TABLES:
        assert len(idx[t]) == len(db[t]), f"duplicate tokens in {t}"


# ----------------------------------------------------------------------------- chains, keyframes, poses


def test_keyframes_at_2hz_40_per_scene_with_prev_next_chains(db):
    samples = by_token(db["sample"])
    for sc in db["scene"]:
        chain, tok = [], sc["first_sample_token"]
        while tok:
            chain.append(samples[tok])
            tok = samples[tok]["next"]
        assert len(chain) == sc["nbr_samples"] == 40
        assert chain[-1]["token"] == sc["last_sample_token"]
        assert all(b["prev"] == a["token"] for a, b in zip(chain, chain[1:]))
        assert np.all(np.diff([s["timestamp"] for s in chain]) == 500_000)


def test_each_keyframe_has_lidar_and_six_cameras_with_their_own_ego_pose(db):
    cs = by_token(db["calibrated_sensor"])
    sensors = by_token(db["sensor"])
    poses = by_token(db["ego_pose"])
    per_sample: dict = {}
    for sd in db["sample_data"]:
        ch = sensors[cs[sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]
        per_sample.setdefault(sd["sample_token"], {})[ch] = sd
        assert poses[sd["ego_pose_token"]]["timestamp"] == sd["timestamp"]
    for s in db["sample"]:
        chans = per_sample[s["token"]]
        assert set(chans) == {"LIDAR_TOP", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                              "CAM_BACK_LEFT", "CAM_BACK_RIGHT"}
        assert chans["LIDAR_TOP"]["timestamp"] == s["timestamp"]
        for ch, sd in chans.items():
            assert sd["is_key_frame"] and abs(sd["timestamp"] - s["timestamp"]) < 50_000
    # a moving ego: the camera's pose differs from the lidar's by its speed times the time offset
    s = db["sample"][20]
    lid, cam = per_sample[s["token"]]["LIDAR_TOP"], per_sample[s["token"]]["CAM_BACK"]
    d = np.linalg.norm(np.subtract(poses[cam["ego_pose_token"]]["translation"],
                                   poses[lid["ego_pose_token"]]["translation"]))
    assert d < 20.0 * (cam["timestamp"] - lid["timestamp"]) / 1e6 + 1e-3


def test_annotation_chains_follow_consecutive_keyframes_of_one_instance(db):
    anns = by_token(db["sample_annotation"])
    samples = by_token(db["sample"])
    for inst in db["instance"]:
        tok, n, last = inst["first_annotation_token"], 0, None
        assert anns[tok]["prev"] == ""
        while tok:
            a = anns[tok]
            assert a["instance_token"] == inst["token"]
            if last is not None:
                assert a["prev"] == last["token"]
                assert samples[last["sample_token"]]["next"] == a["sample_token"]
            last, tok, n = a, a["next"], n + 1
        assert last["token"] == inst["last_annotation_token"]
        assert n == inst["nbr_annotations"]
    assert sum(i["nbr_annotations"] for i in db["instance"]) == len(db["sample_annotation"])
    assert max(i["nbr_annotations"] for i in db["instance"]) == 40  # parked cars stay all scene


def test_boxes_are_well_formed_and_within_range_of_the_ego(db):
    from data.synth import REAR_AXLE_M

    poses = by_token(db["ego_pose"])
    lidar_pose = {sd["sample_token"]: poses[sd["ego_pose_token"]] for sd in db["sample_data"]
                  if sd["fileformat"] == "pcd"}

    def body_centre(pose):  # annotations are kept within 50 m of the simulated body's centre
        q = pose["rotation"]
        yaw = 2 * math.atan2(q[3], q[0])
        return np.add(pose["translation"][:2], REAR_AXLE_M * np.array([math.cos(yaw), math.sin(yaw)]))

    d, pts = [], []
    for a in db["sample_annotation"]:
        q = np.array(a["rotation"])
        assert abs(np.linalg.norm(q) - 1) < 1e-5
        w, l, h = a["size"]
        assert 0.1 < w < 4 and 0.2 < l < 20 and 0.2 < h < 5
        assert math.isclose(a["translation"][2], h / 2, abs_tol=2e-3)
        d.append(np.linalg.norm(np.subtract(a["translation"][:2], body_centre(lidar_pose[a["sample_token"]]))))
        pts.append(a["num_lidar_pts"])
    d, pts = np.array(d), np.array(pts)
    assert d.max() < 50.0
    # the visibility model: near boxes get many points, far or hidden ones few or none
    assert np.median(pts[d < 15]) > 5 * max(np.median(pts[d > 35]), 1)
    assert (pts == 0).mean() > 0.02
    assert {a["visibility_token"] for a in db["sample_annotation"]} >= {"1", "4"}


# ----------------------------------------------------------------------------- the two cities


def test_both_cities_with_their_traffic_side(synth_root, db):
    logs = by_token(db["log"])
    scenes = by_token(db["scene"])
    samples = by_token(db["sample"])
    inst = by_token(db["instance"])
    cats = by_token(db["category"])
    attrs = {a["token"]: a["name"] for a in db["attribute"]}
    assert {l["location"] for l in db["log"]} == {"boston-seaport", "singapore-onenorth"}
    side = {}
    for loc in ("boston-seaport", "singapore-onenorth"):
        m = json.loads((synth_root / "maps" / "expansion" / f"{loc}.json").read_text())
        nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
        lines = {l["token"]: np.array([nodes[t] for t in l["node_tokens"]]) for l in m["line"]}
        cl = [lines[r["line_token"]] for r in m["road_divider"]]  # road centrelines
        a_pts = np.concatenate([p[:-1] for p in cl])
        b_pts = np.concatenate([p[1:] for p in cl])
        right = left = 0
        for a in db["sample_annotation"]:
            if logs[scenes[samples[a["sample_token"]]["scene_token"]]["log_token"]]["location"] != loc:
                continue
            if cats[inst[a["instance_token"]]["category_token"]]["name"] != "vehicle.car":
                continue
            if [attrs[t] for t in a["attribute_tokens"]] != ["vehicle.moving"]:
                continue
            p = np.array(a["translation"][:2])
            w, x, y, z = a["rotation"]
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            hd = np.array([math.cos(yaw), math.sin(yaw)])
            ab = b_pts - a_pts
            t = np.clip(((p - a_pts) * ab).sum(1) / (ab * ab).sum(1), 0, 1)
            near = a_pts + t[:, None] * ab
            k = np.argmin(np.linalg.norm(near - p, axis=1))
            u = ab[k] / np.linalg.norm(ab[k])
            off = p - near[k]
            if np.linalg.norm(off) > 8 or abs(u @ hd) < 0.95:  # in an intersection or turning
                continue
            cross = hd[0] * off[1] - hd[1] * off[0]  # < 0: the car is right of the centreline
            right += cross < 0
            left += cross > 0
        side[loc] = (right, left)
    r, l = side["boston-seaport"]
    assert r > 20 and l <= 0.02 * r, f"boston drives on the right: {side}"
    r, l = side["singapore-onenorth"]
    assert l > 20 and r <= 0.02 * l, f"singapore drives on the left: {side}"


def test_all_three_commands_occur_in_both_cities(world20):
    root, summary = world20
    db = load(root)
    poses = by_token(db["ego_pose"])
    logs = by_token(db["log"])
    lidar = {sd["sample_token"]: poses[sd["ego_pose_token"]] for sd in db["sample_data"] if sd["fileformat"] == "pcd"}
    samples = by_token(db["sample"])
    seen = {"boston-seaport": set(), "singapore-onenorth": set()}
    for sc in db["scene"]:
        chain, tok = [], sc["first_sample_token"]
        while tok:
            chain.append(lidar[tok])
            tok = samples[tok]["next"]
        for k in range(len(chain) - 1):
            last = chain[min(k + 6, len(chain) - 1)]
            R = quat_matrix(chain[k]["rotation"])
            y = (R.T @ np.subtract(last["translation"], chain[k]["translation"]))[1]
            seen[logs[sc["log_token"]]["location"]].add("left" if y >= 2 else "right" if y <= -2 else "straight")
    assert seen == {"boston-seaport": {"left", "right", "straight"},
                    "singapore-onenorth": {"left", "right", "straight"}}
    for city in ("boston", "singapore"):
        sh = summary["command_shares"][city]
        assert math.isclose(sum(sh.values()), 1, abs_tol=1e-3)
        # a turn across the traffic waits for a gap (right of way), so fewer of its samples see the turn within
        # 3 s: Boston's left share on these 10 scenes is 1.0 % (4.1 % on the 44-scene benchmark)
        assert 0.005 < sh["left"] < 0.3 and 0.005 < sh["right"] < 0.3 and sh["straight"] > 0.5


def test_the_ego_speeds_up_slows_down_and_stops_in_both_cities(world20):
    root, _ = world20
    db = load(root)
    poses = by_token(db["ego_pose"])
    logs = by_token(db["log"])
    samples = by_token(db["sample"])
    lidar = {sd["sample_token"]: poses[sd["ego_pose_token"]] for sd in db["sample_data"] if sd["fileformat"] == "pcd"}
    stats = {}
    for sc in db["scene"]:
        xy, tok = [], sc["first_sample_token"]
        while tok:
            xy.append(lidar[tok]["translation"][:2])
            tok = samples[tok]["next"]
        v = np.linalg.norm(np.diff(xy, axis=0), axis=1) / 0.5  # m/s between keyframes
        a = np.diff(v) / 0.5
        st = stats.setdefault(logs[sc["log_token"]]["location"], {"vmin": [], "vmax": [], "amin": [], "amax": []})
        st["vmin"].append(v.min()); st["vmax"].append(v.max()); st["amin"].append(a.min()); st["amax"].append(a.max())
    for loc, st in stats.items():
        assert min(st["vmin"]) < 0.3, f"{loc}: the ego never stops"
        assert 8.0 < max(st["vmax"]) < 16.0, loc
        assert min(st["amin"]) < -1.0 and max(st["amax"]) > 1.0, loc
        assert max(st["amax"]) < 4.0 and min(st["amin"]) > -9.5, f"{loc}: implausible accelerations"


def test_traffic_keeps_its_distance_and_waits_at_lights(world20):
    root, _ = world20
    db = load(root)
    inst = by_token(db["instance"])
    cats = {c["token"]: c["name"] for c in db["category"]}
    attrs = {a["token"]: a["name"] for a in db["attribute"]}
    per_sample: dict = {}
    n_stopped = 0
    for a in db["sample_annotation"]:
        names = [attrs[t] for t in a["attribute_tokens"]]
        if cats[inst[a["instance_token"]]["category_token"]] == "vehicle.car" and (
                "vehicle.moving" in names or "vehicle.stopped" in names):
            per_sample.setdefault(a["sample_token"], []).append(a["translation"][:2])
            n_stopped += "vehicle.stopped" in names
    close = total = 0
    for pts in per_sample.values():
        p = np.array(pts)
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        close += int((d[np.triu_indices(len(p), 1)] < 2.0).sum())
        total += len(p)
    assert total > 1000
    assert close <= 0.002 * total, f"{close} pairs of driving cars closer than 2 m"
    assert n_stopped > 0.05 * total  # queues at red lights and behind leaders


def test_class_mix_has_a_plausible_long_tail(world20):
    _, s = world20
    cls = s["class_shares"]
    assert max(cls, key=cls.get) == "car"
    assert {"car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle",
            "traffic_cone", "barrier"} <= set(cls)
    assert cls.get("(none)", 0) > 0  # animals, police cars, strollers, ...: no detection class
    assert 0.03 <= s["long_tail_share"] <= 0.10
    assert 20 <= s["annotations_per_sample"] <= 50


def test_the_cities_look_different(synth_root, db):
    from PIL import Image

    logs = by_token(db["log"])
    scenes = by_token(db["scene"])
    samples = by_token(db["sample"])
    sky = {}
    for sd in db["sample_data"]:
        if "CAM_FRONT__" not in sd["filename"]:
            continue
        loc = logs[scenes[samples[sd["sample_token"]]["scene_token"]]["log_token"]]["location"]
        top = np.asarray(Image.open(synth_root / sd["filename"]).convert("RGB"))[:8].reshape(-1, 3).mean(0)
        sky.setdefault(loc, []).append(top)
    b, s = np.mean(sky["boston-seaport"], 0), np.mean(sky["singapore-onenorth"], 0)
    assert s[2] - s[0] > b[2] - b[0] + 40  # Singapore's sky is a much deeper blue


# ----------------------------------------------------------------------------- map expansion


def test_map_expansion_has_the_devkit_layers_and_3_5_m_lanes(synth_root):
    m = json.loads((synth_root / "maps" / "expansion" / "boston-seaport.json").read_text())
    for layer in ("node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane", "ped_crossing",
                  "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider", "traffic_light",
                  "lane_connector", "arcline_path_3", "connectivity"):
        assert layer in m, layer
    assert m["version"] == "1.3" and len(m["canvas_edge"]) == 2
    nodes = {n["token"]: (n["x"], n["y"]) for n in m["node"]}
    polys = {p["token"]: np.array([nodes[t] for t in p["exterior_node_tokens"]]) for p in m["polygon"]}
    lanes = {l["token"] for l in m["lane"]} | {l["token"] for l in m["lane_connector"]}
    for l in m["lane"]:
        p = polys[l["polygon_token"]]
        left, right = p[len(p) // 2:][::-1], p[:len(p) // 2]
        assert np.allclose(np.linalg.norm(left - right, axis=1), 3.5, atol=0.02)
        assert l["token"] in m["arcline_path_3"] and m["connectivity"][l["token"]]["outgoing"]
    for tok, c in m["connectivity"].items():
        assert set(c["incoming"]) | set(c["outgoing"]) <= lanes
    assert any(r["is_intersection"] for r in m["road_segment"])


def test_official_nuscenes_split_lists_are_shipped():
    s = json.loads((Path(__file__).parents[1] / "data" / "nuscenes_splits.json").read_text())
    assert len(s["train"]) == 700 and len(s["val"]) == 150 and len(s["test"]) == 150
    assert not set(s["train"]) & set(s["val"])
    assert set(s["mini_train"]) | set(s["mini_val"]) <= set(s["train"]) | set(s["val"])
    assert "scene-0001" in s["train"] + s["val"]


def test_vlp_splits_cover_every_scene_once_per_city(db, synth_root):
    sp = json.loads((synth_root / V / "vlp_splits.json").read_text())
    names = {s["name"] for s in db["scene"]}
    assert set(sp) == {"train", "val"}
    assert set(sp["train"]) | set(sp["val"]) == names and not set(sp["train"]) & set(sp["val"])
    logs = by_token(db["log"])
    loc = {s["name"]: logs[s["log_token"]]["location"] for s in db["scene"]}
    assert {loc[n] for n in sp["val"]} == {loc[n] for n in sp["train"]} == {"boston-seaport", "singapore-onenorth"}


def test_val_scenes_sets_the_split_sizes_of_the_default_benchmark():
    """`synth --scenes 44 --val-scenes 16`: 16 val scenes (8 a city) and the 28 train scenes of `--scenes 36`."""
    from data.synth import SynthConfig, check_synth_config, scene_splits

    names = {loc: [f"{loc}-{i}" for i in range(22)] for loc in ("boston-seaport", "singapore-onenorth")}
    sp = scene_splits(names, SynthConfig(scenes=44, val_scenes=16))
    assert len(sp["val"]) == 16 and len(sp["train"]) == 28
    assert sum(n.startswith("boston") for n in sp["val"]) == 8
    old = scene_splits({loc: v[:18] for loc, v in names.items()}, SynthConfig(scenes=36))  # the former default
    assert (len(old["train"]), len(old["val"])) == (28, 8)
    for bad in (-1, 43):
        with pytest.raises(VLPError, match="--val-scenes"):
            check_synth_config(SynthConfig(scenes=44, val_scenes=bad))


# ----------------------------------------------------------------------------- cameras and rendering


def test_camera_rig_follows_the_nuscenes_conventions(db):
    from data.synth import camera_rig, sensor_to_rear_axle

    rig = camera_rig((400, 225))
    assert np.allclose(rig["CAM_FRONT"]["R"] @ [0, 0, 1], [1, 0, 0])      # optical axis = ego forward
    assert np.allclose(rig["CAM_FRONT"]["R"] @ [1, 0, 0], [0, -1, 0])     # image right = ego right
    assert np.allclose(rig["CAM_FRONT"]["R"] @ [0, 1, 0], [0, 0, -1])     # image down = ego down
    fl = rig["CAM_FRONT_LEFT"]["R"] @ [0, 0, 1]
    assert math.isclose(math.degrees(math.atan2(fl[1], fl[0])), 55, abs_tol=1e-6)
    assert np.allclose(rig["CAM_BACK"]["R"] @ [0, 0, 1], [-1, 0, 0], atol=1e-9)
    assert math.isclose(rig["CAM_FRONT"]["K"][0, 0], 1266.42 / 4) and rig["CAM_BACK"]["K"][0, 0] < 250
    # the tables hold the same calibration (at the fixture's 160x90)
    small = camera_rig((160, 90))
    sensors = by_token(db["sensor"])
    for c in db["calibrated_sensor"]:
        ch = sensors[c["sensor_token"]]["channel"]
        if ch == "LIDAR_TOP":
            assert np.allclose(quat_matrix(c["rotation"]) @ [1, 0, 0], [0, -1, 0], atol=1e-6)  # lidar x = ego right
            continue
        assert np.allclose(quat_matrix(c["rotation"]), small[ch]["R"], atol=1e-6)
        assert np.allclose(c["camera_intrinsic"], small[ch]["K"], atol=1e-3)
        # the rig is placed on the body; calibrated_sensor is relative to the rear axle, REAR_AXLE_M behind it
        assert np.allclose(c["translation"], sensor_to_rear_axle(small[ch]["t"]), atol=1e-4)


def test_a_box_lands_where_the_calibration_says(tmp_path):
    """Render one magenta box 12 m ahead and 1 m left of the ego; compare with K @ R^T (P - t)."""
    from data.synth import camera_rig
    from data.synth_map import build_city
    from data.synth_render import SceneRenderer, box_corners

    W, H = 400, 225
    rig = camera_rig((W, H))
    r = SceneRenderer(build_city("boston-seaport"), rig, (W, H))
    ego = (500.0, 400.0, math.radians(30))  # world pose of the ego: x, y, yaw
    size = np.array([2.0, 4.0, 1.6])        # w, l, h
    c_ego = np.array([12.0, 1.0, 0.8])      # box centre in the ego frame
    cy, sy = math.cos(ego[2]), math.sin(ego[2])
    Rwe = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    c_world = Rwe @ c_ego + [ego[0], ego[1], 0]
    img = np.asarray(r.render_view("CAM_FRONT", ego, [(c_world, size, ego[2] + 0.3, (255, 0, 255))]).convert("RGB"))
    mask = (img[..., 0] > 120) & (img[..., 2] > 120) & (img[..., 1] < 70)
    assert mask.sum() > 100
    cam = rig["CAM_FRONT"]
    corners_ego = box_corners(c_ego, size, 0.3)
    P = (corners_ego - cam["t"]) @ cam["R"]  # camera frame: R^T (p - t)
    uv = (P @ cam["K"].T)[:, :2] / P[:, 2:3]
    rows, cols = np.nonzero(mask)
    assert abs(cols.min() - uv[:, 0].min()) < 1.5 and abs(cols.max() + 1 - uv[:, 0].max()) < 1.5
    assert abs(rows.min() - uv[:, 1].min()) < 1.5 and abs(rows.max() + 1 - uv[:, 1].max()) < 1.5
    # the same box behind the ego is in CAM_BACK, not in CAM_FRONT
    back = Rwe @ (c_ego * [-1, 1, 1]) + [ego[0], ego[1], 0]
    img = np.asarray(r.render_view("CAM_FRONT", ego, [(back, size, ego[2], (255, 0, 255))]).convert("RGB"))
    assert not ((img[..., 0] > 120) & (img[..., 2] > 120) & (img[..., 1] < 70)).any()
    img = np.asarray(r.render_view("CAM_BACK", ego, [(back, size, ego[2], (255, 0, 255))]).convert("RGB"))
    assert ((img[..., 0] > 120) & (img[..., 2] > 120) & (img[..., 1] < 70)).sum() > 100


def _ego_stops(n_scenes: int):
    """Seed 0's scenes' keyframes where the ego stands still: yields (city map, sim, keyframe k, step st,
    ego xy, unit forward u, unit left n) for the first `n_scenes` scenes."""
    from data.synth_map import build_city
    from data.synth_sim import SimConfig, simulate_scene

    maps = {}
    for i in range(n_scenes):
        loc = ("boston-seaport", "singapore-onenorth")[i % 2]
        cm = maps.setdefault(loc, build_city(loc))
        sim = simulate_scene(cm, np.random.default_rng([0, i, 0]), SimConfig())
        for k, st in enumerate(sim.key_steps):
            if sim.ego_v[st] > 0.1:
                continue
            xy, yaw = sim.ego_xy[st], sim.ego_yaw[st]
            yield cm, sim, k, st, xy, np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])


def _waiting_at_a_red_light(max_scenes: int = 16):
    """The first keyframe (of seed 0's scenes) where the ego stands still, first in line, with the
    nearest traffic light ahead of its approach red: -> (city map, sim, keyframe, light index)."""
    for cm, sim, k, st, xy, u, n in _ego_stops(max_scenes):
        lt = cm.traffic_lights()
        yaw = sim.ego_yaw[st]
        fwd, lat = (lt["xy"] - xy) @ u, (lt["xy"] - xy) @ n
        facing = np.abs((lt["heading"] - yaw + np.pi) % (2 * np.pi) - np.pi) < 0.35  # lamps face the ego
        ahead = np.nonzero(facing & (fwd > 3) & (fwd < 45) & (np.abs(lat) < 15))[0]
        if not len(ahead):
            continue
        j = ahead[np.argmin(fwd[ahead])]
        red = cm.light_state(lt["node"][j:j + 1], lt["approach"][j:j + 1], float(sim.t[st]))[0] == cm.RED
        o = sim.xy[k][sim.present[k]] - xy
        first_in_line = not ((o @ u > 0) & (o @ u < fwd[j]) & (np.abs(o @ n) < 2.5)).any()
        if red and first_in_line:
            return cm, sim, k, j
    pytest.fail(f"no keyframe in {max_scenes} scenes where the ego waits first in line at a red light")


def test_an_ego_stopped_at_a_red_light_sees_the_red_lamp_in_cam_front():
    from data.synth import camera_rig
    from data.synth_render import SceneRenderer

    W, H = 400, 225
    cm, sim, k, j = _waiting_at_a_red_light()
    r = SceneRenderer(cm, camera_rig((W, H)), (W, H))
    st = sim.key_steps[k]
    pose = (float(sim.ego_xy[st, 0]), float(sim.ego_xy[st, 1]), float(sim.ego_yaw[st]))

    def lamp_pixels(t):
        img = np.asarray(r.render(channel="CAM_FRONT", pose=pose, sim=sim, k=k, t=t).convert("RGB")).astype(int)
        centres, *_, state = r.light_lamps(t)
        u, v, depth = r.project("CAM_FRONT", pose, centres[j:j + 1])[0]
        assert depth > 0 and 0 <= u < W and 0 <= v < H, "the light the ego waits at is in CAM_FRONT"
        win = img[int(v) - 2:int(v) + 3, int(u) - 2:int(u) + 3].reshape(-1, 3)
        return win, int(state[j])

    win, state = lamp_pixels(float(sim.t[st]))
    assert state == cm.RED
    red = (win[:, 0] > 180) & (win[:, 1] < 90) & (win[:, 2] < 90)
    assert red.sum() >= 4, win
    # the same view while that light is green: the lit lamp is green, drawn lower (no red there)
    t_green = next(t for t in float(sim.t[st]) + np.arange(0.0, 40.0, 0.5)
                   if cm.light_state(cm.traffic_lights()["node"][j:j + 1], cm.traffic_lights()["approach"][j:j + 1],
                                     t)[0] == cm.GREEN_STATE)
    win, state = lamp_pixels(t_green)
    assert state == cm.GREEN_STATE
    assert ((win[:, 1] > 180) & (win[:, 0] < 120)).sum() >= 4 and not ((win[:, 0] > 180) & (win[:, 1] < 90)).any()


def _stop_causes(n_scenes: int) -> dict:
    """Every keyframe where the ego stands still, by what the cameras show ahead of it: a vehicle or
    object in its lane within 15 m, a pedestrian on a crossing within 25 m, a red or amber lamp
    facing it within 45 m, a moving vehicle within 30 m ahead (one it gives way to); else "none"."""
    import collections

    import shapely

    out, trees = collections.Counter(), {}
    for cm, sim, k, st, xy, u, n in _ego_stops(n_scenes):
        if id(cm) not in trees:
            trees[id(cm)] = shapely.STRtree(shapely.buffer(shapely.polygons([c["polygon"] for c in cm.crossings]), 1.0))
        crossings, lt, yaw = trees[id(cm)], cm.traffic_lights(), sim.ego_yaw[st]
        f, lat = (sim.xy[k] - xy) @ u, (sim.xy[k] - xy) @ n
        here = sim.present[k] & (f > 0)
        walker = here & (sim.role == 2) & (f < 25)
        on_crossing = len(crossings.query(shapely.points(sim.xy[k, walker]), predicate="intersects")[0]) > 0
        fw, la = (lt["xy"] - xy) @ u, (lt["xy"] - xy) @ n
        facing = np.abs((lt["heading"] - yaw + np.pi) % (2 * np.pi) - np.pi) < 0.6
        ahead = np.nonzero(facing & (fw > 3) & (fw < 45) & (np.abs(la) < 15))[0]
        j = ahead[np.argmin(fw[ahead])] if len(ahead) else None
        if (here & (sim.role != 2) & (f < 15) & (np.abs(lat) < 2.0)).any():
            out["lead object"] += 1
        elif on_crossing:
            out["pedestrian on a crossing"] += 1
        elif j is not None and cm.light_state(lt["node"][j:j + 1], lt["approach"][j:j + 1],
                                              float(sim.t[st]))[0] != cm.GREEN_STATE:
            out["red or amber light"] += 1
        elif (here & np.isin(sim.role, (0, 4)) & (f < 30) & (np.abs(lat) < 30) & (sim.speed[k] > 0.5)).any():
            out["a moving vehicle ahead it gives way to"] += 1  # the right of way (data/synth_sim.py)
        else:
            out["none"] += 1
    return dict(out)


def test_every_stop_of_the_ego_has_a_cause_drawn_in_front_of_it():
    causes = _stop_causes(16)
    assert sum(causes.values()) > 50 and causes.get("red or amber light", 0) > 10, causes
    assert causes.get("none", 0) == 0, causes


def test_light_states_follow_the_signal_plan_the_drivers_obey():
    from data.synth_map import build_city

    cm = build_city("boston-seaport")
    lt = cm.traffic_lights()
    assert len(lt["node"]) == len({(sl["node"], sl["approach"]) for sl in cm.stop_lines})  # one per approach
    cycle = 2 * (cm.GREEN + cm.CLEAR)
    t = np.arange(0.0, 2 * cycle, 0.25)  # two whole cycles
    for nd, ap in list(zip(lt["node"], lt["approach"]))[:8]:
        s_ = np.array([cm.light_state(np.array([nd]), np.array([ap]), float(x))[0] for x in t])
        stop = np.array([cm.light_red(np.array([nd]), np.array([ap]), float(x))[0] for x in t])
        assert ((s_ != cm.GREEN_STATE) == stop).all()  # amber and red: the simulated drivers stop
        share = np.bincount(s_, minlength=3) / len(t)
        # per 28 s cycle: 12 s green, 2 s amber (this approach's clearance), 14 s red
        assert share == pytest.approx([14 / 28, 2 / 28, 12 / 28], abs=0.01)


def test_near_plane_clipping_keeps_the_visible_part():
    from data.synth_render import NEAR, clip_near

    quad = np.array([[-1.0, 1.0, -2.0], [1.0, 1.0, -2.0], [1.0, 1.0, 4.0], [-1.0, 1.0, 4.0]])
    out = clip_near(quad)
    assert len(out) == 4 and np.isclose(out[:, 2].min(), NEAR) and out[:, 2].max() == 4.0
    behind = quad.copy()
    behind[:, 2] = [-4.0, -4.0, -1.0, -1.0]
    assert len(clip_near(behind)) == 0


# ----------------------------------------------------------------------------- options and bad input


def test_no_images_writes_tables_and_maps_only(synth_root_noimg):
    assert not (synth_root_noimg / "samples").exists()
    db = load(synth_root_noimg)
    assert len(db["sample"]) == 160 and len(db["scene"]) == 4
    assert any(sd["filename"].endswith(".jpg") for sd in db["sample_data"])  # records as nuScenes has them


@pytest.mark.parametrize("argv, msg", [
    (["--cities", "boston-seaport,atlantis"], "unknown city 'atlantis'"),
    (["--image-size", "400"], "--image-size must look like"),
    (["--image-size", "8x8"], "--image-size must be WxH"),
])
def test_bad_input_is_a_one_line_error(tmp_path, capsys, argv, msg):
    """(`--scenes 0` is refused as the option is parsed: tests/test_integrity.py, every numeric option.)"""
    import cli

    rc = cli.main(["synth", "--out", str(tmp_path / "x"), "--quiet", *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: synth: ") and msg in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()
    with pytest.raises(VLPError):
        from data.synth import generate

        generate(tmp_path / "y", scenes=-1, progress=False)


def test_the_synth_command_writes_a_dataroot_and_prints_its_summary(tmp_path, capsys):
    import cli

    rc = cli.main(["synth", "--out", str(tmp_path), "--scenes", "1", "--no-images", "--quiet",
                   "--cities", "boston-seaport", "--version", "v1.0-mini-synth", "--seed", "2"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["scenes"] == 1 and s["samples"] == 40 and s["annotations"] > 0 and set(s["command_shares"]) == {"boston"}
    assert sorted(p.name for p in (tmp_path / "v1.0-mini-synth").glob("*.json")) == sorted(
        [f"{t}.json" for t in TABLES] + ["vlp_splits.json", "vlp_route_commands.json", "vlp_stop_points.json"])
    assert not (tmp_path / "maps" / "expansion" / "singapore-onenorth.json").exists()


def test_a_renderer_paints_each_scene_in_its_own_colours_after_another_scene():
    """A renderer that drew one scene draws the next one as a fresh renderer would. The colour cache
    once keyed on id(sim): CPython hands a freed scene's id to the next SceneSim, so the next scene was
    painted in the freed scene's colours (an IndexError where it had more objects)."""
    import dataclasses

    from data.synth import camera_rig
    from data.synth_map import build_city
    from data.synth_render import SceneRenderer
    from data.synth_sim import SceneSim, SimConfig, simulate_scene

    W, H = 200, 112
    cm = build_city("boston-seaport")
    sim = simulate_scene(cm, np.random.default_rng([0, 2, 0]), SimConfig())
    fields = {f.name: getattr(sim, f.name) for f in dataclasses.fields(SceneSim)}
    st = sim.key_steps[0]
    pose = (float(sim.ego_xy[st, 0]), float(sim.ego_xy[st, 1]), float(sim.ego_yaw[st]))
    cams = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")

    def views(r, s):
        return [np.asarray(r.render(ch, pose, s, 0).convert("RGB")) for ch in cams]

    fresh = views(SceneRenderer(cm, camera_rig((W, H)), (W, H)), sim)
    r = SceneRenderer(cm, camera_rig((W, H)), (W, H))
    grey = SceneSim(**{**fields, "cat": ["unknown"] * len(sim.cat)})  # the same boxes, other colours
    before = views(r, grey)
    assert any((a != b).any() for a, b in zip(before, fresh)), "the two scenes must look different"
    freed = id(grey)
    del grey
    again = SceneSim(**fields)  # in CPython this one usually takes the freed scene's id
    reused = id(again) == freed
    after = views(r, again)
    for ch, a, b in zip(cams, after, fresh):
        assert (a == b).all(), f"{ch}: the second scene is not drawn as a fresh renderer draws it (id reused: {reused})"
