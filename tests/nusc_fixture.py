"""A tiny hand-built nuScenes-format dataroot for tests whose expected values are computed by hand.

    fx = NuscFixture()
    toks = fx.add_scene("scene-0001", "boston-seaport", poses=[(0, 0, 0), (5, 0, 0)])
    fx.add_instance("vehicle.car", [(toks[0], (10, 0, 0), 0.0), (toks[1], (12, 0, 0), 0.0)])
    root = fx.write(tmp_path / "root")

Every table holds exactly what the test put in (plus the fixed sensors, calibration and
category/attribute/visibility tables). `fx.tables` can be edited before `write` to make
bad input. Maps: a straight road along x (road_segment -30..130 x -7..7 m, a lane divider
on y = 0, a ped crossing at x in [20, 24]) for every location used.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map",
          "sample", "sample_annotation", "sample_data", "scene", "sensor", "visibility")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAM_YAW_DEG = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_FRONT_LEFT": 55, "CAM_BACK": 180,
               "CAM_BACK_LEFT": 110, "CAM_BACK_RIGHT": -110}
CATEGORIES = ("vehicle.car", "vehicle.truck", "human.pedestrian.adult", "human.pedestrian.stroller",
              "animal", "movable_object.barrier", "vehicle.bus.rigid", "vehicle.emergency.police")


def yaw_quat(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by yaw about +z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def cam_quat(yaw_deg: float) -> list[float]:
    """Camera (x right, y down, z forward) -> ego, for a camera looking along ego yaw `yaw_deg`."""
    import numpy as np

    y = math.radians(yaw_deg)
    fwd = np.array([math.cos(y), math.sin(y), 0.0])
    right = np.array([math.sin(y), -math.cos(y), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    R = np.stack([right, down, fwd], axis=1)  # columns: camera axes in ego
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    if w > 1e-6:
        return [w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
    # 180-degree rotations: pick the largest diagonal
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(1 + R[i, i] - R[j, j] - R[k, k]) * 2
    q = [0.0, 0.0, 0.0, 0.0]
    q[0] = (R[k, j] - R[j, k]) / s
    q[1 + i] = s / 4
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + k] = (R[k, i] + R[i, k]) / s
    return q


class NuscFixture:
    def __init__(self, version: str = "v1.0-fixture", cam_dt_us: int = 0):
        self.version = version
        self.cam_dt_us = cam_dt_us  # camera timestamp offset from the lidar keyframe
        self.tables: dict[str, list[dict]] = {t: [] for t in TABLES}
        self._n = 0
        self.splits: dict[str, list[str]] | None = None
        self.locations: set[str] = set()
        t = self.tables
        t["visibility"] = [{"token": str(i), "level": lv, "description": lv}
                           for i, lv in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1)]
        t["attribute"] = [{"token": "attr-moving", "name": "vehicle.moving", "description": ""},
                          {"token": "attr-parked", "name": "vehicle.parked", "description": ""}]
        t["category"] = [{"token": f"cat-{c}", "name": c, "description": ""} for c in CATEGORIES]
        t["sensor"] = [{"token": "sensor-LIDAR_TOP", "channel": "LIDAR_TOP", "modality": "lidar"}] + [
            {"token": f"sensor-{c}", "channel": c, "modality": "camera"} for c in CAMERAS]
        t["calibrated_sensor"] = [{"token": "cs-LIDAR_TOP", "sensor_token": "sensor-LIDAR_TOP",
                                   "translation": [0.94, 0.0, 1.84], "rotation": yaw_quat(-math.pi / 2),
                                   "camera_intrinsic": []}]
        for c in CAMERAS:
            f = 800.0 if c == "CAM_BACK" else 1266.0
            t["calibrated_sensor"].append({
                "token": f"cs-{c}", "sensor_token": f"sensor-{c}", "translation": [1.0, 0.0, 1.5],
                "rotation": cam_quat(CAM_YAW_DEG[c]),
                "camera_intrinsic": [[f, 0.0, 816.0], [0.0, f, 491.0], [0.0, 0.0, 1.0]]})

    def tok(self, prefix: str) -> str:
        self._n += 1
        return f"{prefix}-{self._n:05d}"

    def add_scene(self, name: str, location: str, poses: list[tuple], t0_us: int = 1_500_000_000_000_000,
                  dt_us: int = 500_000, cam_poses: list[tuple] | None = None) -> list[str]:
        """Add a scene with one keyframe per pose (x, y, yaw) or (x, y, z, quat); -> sample tokens."""
        t = self.tables
        self.locations.add(location)
        log = {"token": self.tok("log"), "logfile": name, "vehicle": "n015", "date_captured": "2018-07-24",
               "location": location}
        t["log"].append(log)
        scene = {"token": self.tok("scene"), "name": name, "description": "", "log_token": log["token"],
                 "nbr_samples": len(poses), "first_sample_token": "", "last_sample_token": ""}
        t["scene"].append(scene)
        toks = [self.tok("sample") for _ in poses]
        for i, (tok, pose) in enumerate(zip(toks, poses)):
            ts = t0_us + i * dt_us
            t["sample"].append({"token": tok, "timestamp": ts, "scene_token": scene["token"],
                                "prev": toks[i - 1] if i else "", "next": toks[i + 1] if i + 1 < len(toks) else ""})
            ep = self._pose(pose, ts)
            self._sd(tok, "LIDAR_TOP", ts, ep, f"samples/LIDAR_TOP/{tok}.pcd.bin", 0, 0)
            cpose = cam_poses[i] if cam_poses is not None else pose
            for c in CAMERAS:
                cts = ts + self.cam_dt_us
                cep = ep if (cam_poses is None and self.cam_dt_us == 0) else self._pose(cpose, cts)
                self._sd(tok, c, cts, cep, f"samples/{c}/{tok}__{c}.jpg", 1600, 900)
        if toks:
            scene["first_sample_token"], scene["last_sample_token"] = toks[0], toks[-1]
        return toks

    def add_sweep(self, sample: str, ts: int, pose: tuple, channel: str = "LIDAR_TOP") -> str:
        """A non-keyframe sample_data record (a sweep) of `channel` at `ts` (us) with its own ego
        pose (x, y, yaw), associated with `sample`; -> the sample_data token."""
        ep = self._pose(pose, ts)
        ext = "pcd.bin" if channel == "LIDAR_TOP" else "jpg"
        self._sd(sample, channel, ts, ep, f"sweeps/{channel}/{sample}__{ts}.{ext}", 0 if ext != "jpg" else 1600,
                 0 if ext != "jpg" else 900, key=False)
        return self.tables["sample_data"][-1]["token"]

    def _pose(self, pose: tuple, ts: int) -> str:
        if len(pose) == 3:
            x, y, yaw = pose
            trans, rot = [float(x), float(y), 0.0], yaw_quat(float(yaw))
        else:
            x, y, z, rot = pose
            trans = [float(x), float(y), float(z)]
        ep = {"token": self.tok("ego"), "timestamp": ts, "translation": trans, "rotation": list(rot)}
        self.tables["ego_pose"].append(ep)
        return ep["token"]

    def _sd(self, sample: str, channel: str, ts: int, ego: str, filename: str, w: int, h: int,
            key: bool = True) -> None:
        self.tables["sample_data"].append({
            "token": self.tok("sd"), "sample_token": sample, "ego_pose_token": ego,
            "calibrated_sensor_token": f"cs-{channel}", "timestamp": ts,
            "fileformat": "jpg" if w else "pcd", "is_key_frame": key, "height": h, "width": w,
            "filename": filename, "prev": "", "next": ""})

    def add_instance(self, category: str, boxes: list[tuple], size=(2.0, 4.0, 1.5),
                     num_lidar_pts: int = 10, num_radar_pts: int = 0) -> list[str]:
        """One instance with one annotation per (sample_token, (x, y, z), yaw[, num_lidar_pts]); -> tokens."""
        t = self.tables
        inst = {"token": self.tok("inst"), "category_token": f"cat-{category}", "nbr_annotations": len(boxes),
                "first_annotation_token": "", "last_annotation_token": ""}
        t["instance"].append(inst)
        toks = [self.tok("ann") for _ in boxes]
        for i, (tok, box) in enumerate(zip(toks, boxes)):
            sample, xyz, yaw = box[:3]
            nl = box[3] if len(box) > 3 else num_lidar_pts
            t["sample_annotation"].append({
                "token": tok, "sample_token": sample, "instance_token": inst["token"],
                "visibility_token": "4", "attribute_tokens": ["attr-moving"],
                "translation": [float(v) for v in xyz], "size": list(size), "rotation": yaw_quat(yaw),
                "prev": toks[i - 1] if i else "", "next": toks[i + 1] if i + 1 < len(toks) else "",
                "num_lidar_pts": nl, "num_radar_pts": num_radar_pts})
        inst["first_annotation_token"], inst["last_annotation_token"] = toks[0], toks[-1]
        return toks

    def write(self, root: Path, skip: tuple[str, ...] = ()) -> Path:
        root = Path(root)
        vdir = root / self.version
        vdir.mkdir(parents=True, exist_ok=True)
        self.tables["map"] = [{"token": "map-0", "filename": "maps/semantic.png", "category": "semantic_prior",
                               "log_tokens": [r["token"] for r in self.tables["log"]]}]
        for name, recs in self.tables.items():
            if name not in skip:
                (vdir / f"{name}.json").write_text(json.dumps(recs, indent=1))
        if self.splits is not None:
            (vdir / "vlp_splits.json").write_text(json.dumps(self.splits))
        exp = root / "maps" / "expansion"
        exp.mkdir(parents=True, exist_ok=True)
        for loc in self.locations:
            (exp / f"{loc}.json").write_text(json.dumps(straight_road_map(loc)))
        return root


def straight_road_map(location: str) -> dict:
    """Road along x: road_segment [-30, 130] x [-7, 7], lane divider y = 0 from x = -30 to 130,
    a ped crossing polygon x in [20, 24], y in [-7, 7]."""
    nodes = {}

    def node(x, y):
        tok = f"n{len(nodes)}"
        nodes[tok] = {"token": tok, "x": float(x), "y": float(y)}
        return tok

    road = [node(-30, -7), node(130, -7), node(130, 7), node(-30, 7)]
    div = [node(-30, 0), node(50, 0), node(130, 0)]
    cross = [node(20, -7), node(24, -7), node(24, 7), node(20, 7)]
    return {
        "version": "1.3", "canvas_edge": [200.0, 200.0],
        "node": list(nodes.values()),
        "line": [{"token": "line-div", "node_tokens": div}],
        "polygon": [{"token": "poly-road", "exterior_node_tokens": road, "holes": []},
                    {"token": "poly-cross", "exterior_node_tokens": cross, "holes": []}],
        "road_segment": [{"token": "rs-0", "polygon_token": "poly-road", "is_intersection": False,
                          "drivable_area_token": ""}],
        "lane": [], "road_divider": [],
        "lane_divider": [{"token": "ld-0", "line_token": "line-div", "lane_divider_segments": []}],
        "ped_crossing": [{"token": "pc-0", "polygon_token": "poly-cross", "road_segment_token": "rs-0"}],
        "drivable_area": [], "road_block": [], "walkway": [], "stop_line": [], "carpark_area": [],
        "traffic_light": [], "arcline_path_3": {}, "connectivity": {}, "lane_connector": [],
    }


def parked_car_world(dst: Path) -> tuple[Path, Path]:
    """(dataroot, WORK with its tables built) of a two-scene hand-made dataroot under `dst`: train drives
    straight at 5 m/s; val moves at 5 m/s for one keyframe, then stops at x = 5, with a car parked at
    x = 15 (x in [13, 17]). No lanes or arclines: a road polygon only."""
    from data.tables import build_tables

    fx = NuscFixture()
    fx.add_scene("scene-0001", "boston-seaport", poses=[(2.5 * i, 0.0, 0.0) for i in range(10)])
    val = fx.add_scene("scene-0002", "boston-seaport", poses=[(0.0, 0, 0), (2.5, 0, 0)] + [(5.0, 0, 0)] * 6)
    fx.add_instance("vehicle.car", [(tok, (15.0, 0.0, 0.0), 0.0) for tok in val], size=(2.0, 4.0, 1.5))
    fx.splits = {"train": ["scene-0001"], "val": ["scene-0002"]}
    root, work = fx.write(Path(dst) / "root"), Path(dst) / "work"
    build_tables(root, None, work, progress=False)
    return root, work
