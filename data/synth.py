"""The synthetic two-city world, written as a complete nuScenes-format dataroot.

`generate(out, scenes, seed, ...)` writes

    out/<version>/{attribute,calibrated_sensor,category,ego_pose,instance,log,map,sample,
                   sample_annotation,sample_data,scene,sensor,visibility}.json
    out/<version>/vlp_splits.json          {"train": [scene names], "val": [scene names]}
    out/<version>/vlp_route_commands.json  the route's command per sample (ROUTE_COMMAND_RULE)
    out/<version>/vlp_stop_points.json     the ego's gap to its stop point per sample (STOP_POINT_RULE)
    out/maps/expansion/<location>.json     map expansion v1.3 (see data/synth_map.py)
    out/maps/<token>.png                   map.json's semantic-prior masks (drivable area, 0.5 m/px)
    out/samples/CAM_*/<log>__<CAM>__<timestamp>.jpg   (unless images=False)
    out/samples/LIDAR_TOP/<log>__LIDAR_TOP__<timestamp>.pcd.bin   (unless lidar=False; default: as images)

Scene i uses city `cities[i % len(cities)]` and its own random streams seeded by
(seed, i), so a scene's content does not depend on how many scenes are written, and
the same seed gives the same bytes. Keyframes are at 2 Hz (40 per 20 s scene); each
keyframe has a LIDAR_TOP and six camera sample_data records, each with the ego pose at
its own timestamp (cameras fire a few ms after the lidar, as in nuScenes). Annotations
cover objects within `ann_range` metres of the ego; `num_lidar_pts` comes from a
32-beam visibility model (range, apparent size, occlusion by nearer objects); the LIDAR_TOP
files are a ray-cast 32-beam sweep per keyframe (data/synth_lidar.py) of the same world. An
instance is one object's contiguous run of annotated keyframes (prev/next chains never
skip a keyframe). The scene tables are written last: a crash leaves no tables.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlp.core.contracts import EGO_CENTRE_X_M
from vlp.core.errors import VLPError
from data.nuscenes import ROUTE_COMMANDS_FILE, STOP_POINTS_FILE
from data.io import atomic_path, write_bytes_atomic, write_json_atomic
from data.synth_map import build_city
from data.synth_sim import SimConfig, simulate_scene
from data.synth_render import SceneRenderer, light_boxes, sim_boxes
from vlp.core.log import progress as progress_bar
from data.lidar import pcd_bin_bytes
from data.synth_lidar import cast

TABLES = ("attribute", "calibrated_sensor", "category", "ego_pose", "instance", "log", "map", "sample",
          "sample_annotation", "sample_data", "scene", "sensor", "visibility")
KNOWN_CITIES = ("boston-seaport", "singapore-onenorth")

CATEGORIES = {  # nuScenes v1.0 category names and (shortened) descriptions
    "animal": "All animals, e.g. cats, rats, dogs, deer, birds.",
    "human.pedestrian.adult": "Adult subcategory.",
    "human.pedestrian.child": "Child subcategory.",
    "human.pedestrian.construction_worker": "Construction worker",
    "human.pedestrian.personal_mobility": "A small electric or self-propelled vehicle, e.g. skateboard, segway.",
    "human.pedestrian.police_officer": "Police officer.",
    "human.pedestrian.stroller": "Strollers.",
    "human.pedestrian.wheelchair": "Wheelchairs.",
    "movable_object.barrier": "Temporary road barrier placed in the scene in order to redirect traffic.",
    "movable_object.debris": "Movable object that is left on the driveable surface.",
    "movable_object.pushable_pullable": "Objects that a pedestrian may push or pull, e.g. dolleys, wheel barrows.",
    "movable_object.trafficcone": "All types of traffic cone.",
    "static_object.bicycle_rack": "Area or device intended to park or secure the bicycles in a row.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds.",
    "vehicle.bus.bendy": "Bendy bus subcategory. Annotate each section of the bendy bus individually.",
    "vehicle.bus.rigid": "Rigid bus subcategory.",
    "vehicle.car": "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, mini-vans.",
    "vehicle.construction": "Vehicles primarily designed for construction. Typically very slow moving or stationary.",
    "vehicle.emergency.ambulance": "All types of ambulances.",
    "vehicle.emergency.police": "All types of police vehicles including police bicycles and motorcycles.",
    "vehicle.motorcycle": "Gasoline or electric powered 2-wheeled vehicle designed to move rapidly.",
    "vehicle.trailer": "Any vehicle trailer, both for trucks, cars and bikes.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-tractors.",
}
ATTRIBUTES = {
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.moving": "The human is moving.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
}
VISIBILITY = [("1", "v0-40", "visibility of whole object is between 0 and 40%"),
              ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
              ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
              ("4", "v80-100", "visibility of whole object is between 80 and 100%")]
# the detection benchmark's mapping (for the summary only; the reader has its own)
DETECTION = {"vehicle.car": "car", "vehicle.truck": "truck", "vehicle.bus.rigid": "bus", "vehicle.bus.bendy": "bus",
             "vehicle.construction": "construction_vehicle", "vehicle.trailer": "trailer",
             "vehicle.motorcycle": "motorcycle", "vehicle.bicycle": "bicycle",
             "human.pedestrian.adult": "pedestrian", "human.pedestrian.child": "pedestrian",
             "human.pedestrian.construction_worker": "pedestrian", "human.pedestrian.police_officer": "pedestrian",
             "movable_object.barrier": "barrier", "movable_object.trafficcone": "traffic_cone"}
LONG_TAIL = ("construction_vehicle", "bus", "motorcycle", "bicycle", "trailer")

# sensors: channel -> (translation ego frame m, yaw deg, fx, fy, cx, cy at 1600x900, trigger offset ms)
CAMERAS = {
    "CAM_FRONT": ((1.70079, 0.01594, 1.51095), 0.0, 1266.42, 1266.42, 816.27, 491.51, 12.4),
    "CAM_FRONT_RIGHT": ((1.55085, -0.49340, 1.49575), -55.0, 1260.85, 1260.85, 807.97, 495.33, 20.4),
    "CAM_BACK_RIGHT": ((1.01490, -0.48028, 1.56239), -110.0, 1259.51, 1259.51, 807.25, 501.20, 27.9),
    "CAM_BACK": ((0.02832, 0.00345, 1.57910), 180.0, 809.22, 809.22, 829.22, 481.77, 37.4),
    "CAM_BACK_LEFT": ((1.03569, 0.48471, 1.59097), 110.0, 1256.75, 1256.75, 817.79, 451.95, -4.6),
    "CAM_FRONT_LEFT": ((1.52387, 0.49463, 1.50932), 55.0, 1272.60, 1272.60, 826.62, 479.75, 4.7),
}
LIDAR = ((0.943713, 0.0, 1.84023), -90.0)
# The sensor positions above (CAMERAS, LIDAR) are relative to the simulated body's centre, where the
# simulator keeps the ego (data/synth_sim.py: its gap and stop rules use half lengths) and where the
# renderer and the lidar ray-caster place the sensors. The *written* ego pose is the rear axle, as in
# nuScenes, REAR_AXLE_M behind the body centre along the heading, so the evaluation footprint
# (vlp.contracts: centred EGO_CENTRE_X_M ahead of the ego pose) covers the simulated body; the
# calibrated_sensor translations are written REAR_AXLE_M further forward (`sensor_to_rear_axle`), so
# every sensor stays where it is on the body and in the world (LIDAR_TOP 2.38 m ahead of the rear axle).
REAR_AXLE_M = EGO_CENTRE_X_M


# ROUTE_COMMANDS_FILE (data/nuscenes.py, the reader's name): {"rule": ..., "commands": {sample token: left|right|straight}}
ROUTE_COMMAND_RULE = ("the turn of the next junction connector on the ego's planned route that the body centre has "
                      "not yet left (known before the ego gets there); straight when no junction is left")
# STOP_POINTS_FILE: {"rule": ..., "gap_m": {sample token: metres, or null where the ego brakes for no stop point}}
STOP_POINT_RULE = ("the simulated ego's own IDM input at the keyframe: the distance (m) from its front bumper to the "
                   "nearest point it must stop at and can still stop for (a red light's stop line, a crossing a "
                   "pedestrian occupies, a vehicle it gives way to); null where there is none. A training-only target "
                   "the synthetic world knows and nuScenes does not annotate")


def sensor_to_rear_axle(t) -> list:
    """A body-centre sensor translation (x, y, z) as written in calibrated_sensor (rear-axle ego frame)."""
    return [float(t[0]) + REAR_AXLE_M, float(t[1]), float(t[2])]


@dataclass(frozen=True)
class SynthConfig:
    scenes: int = 20                      # total scenes; scene i is in city cities[i % len(cities)]
    seed: int = 0
    cities: tuple = KNOWN_CITIES
    images: bool = True                   # render the six camera JPEGs per keyframe
    lidar: bool = True                    # ray-cast the LIDAR_TOP point cloud per keyframe
    image_size: tuple = (400, 225)        # (W, H) pixels; intrinsics scale from nuScenes' 1600x900
    version: str = "v1.0-synth"
    ann_range: float = 50.0               # metres from the ego within which objects are annotated
    val_fraction: float = 0.2             # per city
    val_scenes: int | None = None         # total val scenes, shared evenly by the cities (overrides val_fraction)
    jpeg_quality: int = 88


def quat_yaw(yaw: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of rotations by `yaw` about z. (...,) -> (..., 4)."""
    yaw = np.asarray(yaw, float)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, z, np.sin(yaw / 2)], axis=-1)


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix (3,3), w >= 0."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        S = math.sqrt(tr + 1.0) * 2
        q = [0.25 * S, (m[2, 1] - m[1, 2]) / S, (m[0, 2] - m[2, 0]) / S, (m[1, 0] - m[0, 1]) / S]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        S = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / S, 0.25 * S, (m[0, 1] + m[1, 0]) / S, (m[0, 2] + m[2, 0]) / S]
    elif m[1, 1] > m[2, 2]:
        S = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / S, (m[0, 1] + m[1, 0]) / S, 0.25 * S, (m[1, 2] + m[2, 1]) / S]
    else:
        S = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / S, (m[0, 2] + m[2, 0]) / S, (m[1, 2] + m[2, 1]) / S, 0.25 * S]
    q = np.array(q)
    q = q / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def camera_rig(image_size: tuple) -> dict:
    """channel -> {"K" (3,3), "R" (3,3) camera->ego, "t" (3,), "offset_us"} at the given (W, H)."""
    W, H = image_size
    sx, sy = W / 1600.0, H / 900.0
    rig = {}
    for ch, (t, yaw, fx, fy, cx, cy, off) in CAMERAS.items():
        p = math.radians(yaw)
        x_c = [math.sin(p), -math.cos(p), 0.0]   # camera x (right) in the ego frame
        y_c = [0.0, 0.0, -1.0]                   # camera y (down)
        z_c = [math.cos(p), math.sin(p), 0.0]    # camera z (forward, the optical axis)
        R = np.array([x_c, y_c, z_c]).T
        K = np.array([[fx * sx, 0, cx * sx], [0, fy * sy, cy * sy], [0, 0, 1.0]])
        rig[ch] = {"K": K, "R": R, "t": np.array(t), "offset_us": int(round(off * 1000))}
    return rig


def camera_calibration(token: str, sensor_token: str, cam: dict) -> dict:
    """The calibrated_sensor record of one camera of `camera_rig` (as written, rounded)."""
    return {"token": token, "sensor_token": sensor_token, "translation": _r(sensor_to_rear_axle(cam["t"]), 5),
            "rotation": _r(quat_from_matrix(cam["R"]), 8), "camera_intrinsic": _r(cam["K"], 4)}


def body_poses_at(t: np.ndarray, ego_xy: np.ndarray, ego_yaw: np.ndarray, tsec: np.ndarray) -> tuple:
    """The simulated body's pose (centre x, y, yaw) at sensor times `tsec` (s, any shape), from its
    track: times t (S,), body-centre positions ego_xy (S, 2), headings ego_yaw (S,). The renderer and
    the lidar are placed on it (the sensor positions of CAMERAS / LIDAR are relative to it)."""
    yaw_u = np.unwrap(ego_yaw)
    ex = np.interp(tsec, t, ego_xy[:, 0])
    ey = np.interp(tsec, t, ego_xy[:, 1])
    eyaw = np.interp(tsec, t, yaw_u)
    return ex, ey, eyaw


def ego_poses_at(t: np.ndarray, ego_xy: np.ndarray, ego_yaw: np.ndarray, tsec: np.ndarray) -> tuple:
    """The ego pose the world writes at sensor times `tsec`: the rear axle, REAR_AXLE_M behind the
    body centre (`body_poses_at`) along the heading. -> (x, y, yaw) like tsec. The closed loop
    (data/synth_world.py) writes its poses with this too and derives the written pose's offset from
    the body from it; `camera_calibration` writes the sensors in the same frame."""
    ex, ey, eyaw = body_poses_at(t, ego_xy, ego_yaw, tsec)
    return ex - REAR_AXLE_M * np.cos(eyaw), ey - REAR_AXLE_M * np.sin(eyaw), eyaw


def ego_pose_record(token: str, timestamp: int, q: np.ndarray, x: float, y: float) -> dict:
    """One ego_pose record (rotation q (w, x, y, z), translation at z = 0, rounded as written)."""
    return {"token": token, "timestamp": int(timestamp), "rotation": _r(q, 8),
            "translation": [round(float(x), 4), round(float(y), 4), 0.0]}


def _fixed_token(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


class _TokenStream:
    """32-hex tokens from a seeded stream (unique with overwhelming probability)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def __call__(self, n: int) -> list:
        h = self.rng.bytes(16 * n).hex()
        return [h[32 * i: 32 * i + 32] for i in range(n)]


def lidar_visibility(origin: np.ndarray, xy: np.ndarray, yaw: np.ndarray, size: np.ndarray,
                     mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 32-beam lidar's view of boxes: visible fraction, lidar points, radar points.

    origin (K,2) lidar positions; xy (K,N,2), yaw (K,N) box centres/headings; size (N,3) w,l,h;
    mask (K,N) boxes that exist. Points: azimuth steps of 0.33 deg x elevation steps of 1.33 deg
    over the box's apparent extent, times the fraction not hidden behind a nearer, taller-than-0.5 m
    box (the largest single overlap of angular intervals).
    """
    rel = xy - origin[:, None, :]  # (K, N, 2)
    d = np.linalg.norm(rel, axis=2)
    ang = np.arctan2(rel[..., 1], rel[..., 0])
    w, l, h = size[:, 0], size[:, 1], size[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    corners = []
    for fx, fy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        cx = rel[..., 0] + fx * l / 2 * c - fy * w / 2 * s
        cy = rel[..., 1] + fx * l / 2 * s + fy * w / 2 * c
        da = (np.arctan2(cy, cx) - ang + np.pi) % (2 * np.pi) - np.pi
        corners.append(da)
    corners = np.stack(corners)  # (4, K, N)
    lo, hi = ang + corners.min(0), ang + corners.max(0)
    inside = d < np.maximum(l, w) / 2
    width = np.where(inside, np.pi, hi - lo)
    # occlusion: for each (target i, occluder j nearer than i), overlap of angular intervals
    ov = np.minimum(hi[:, :, None], hi[:, None, :]) - np.maximum(lo[:, :, None], lo[:, None, :])  # (K, N, N)
    nearer = (d[:, None, :] < d[:, :, None] - 0.5) & mask[:, None, :] & (h[None, None, :] > 0.5)
    frac = np.where(nearer, np.clip(ov, 0, None) / np.maximum(width[:, :, None], 1e-6), 0).max(2)
    vis = np.clip(1 - frac, 0, 1) * mask
    el = np.arctan2(h[None, :], np.maximum(d, 0.5))
    pts = np.floor(vis * (width / np.radians(0.33)) * np.minimum(el / np.radians(1.33), 32) * 0.9)
    pts = np.where(mask & (vis > 0.05), pts, 0).astype(np.int64)
    radar = np.where(pts > 0, np.floor(3 * vis * np.minimum(1, 30 / np.maximum(d, 1))), 0).astype(np.int64)
    return vis, pts, radar


def _commands(xy: np.ndarray, yaw: np.ndarray) -> list:
    """VAD's rule per keyframe (ego frame, y left): last valid of the next 6 keyframes, y >= 2 left."""
    K = len(xy)
    out = []
    for k in range(K - 1):
        last = min(k + 6, K - 1)
        d = xy[last] - xy[k]
        y = -math.sin(yaw[k]) * d[0] + math.cos(yaw[k]) * d[1]
        out.append("left" if y >= 2 else "right" if y <= -2 else "straight")
    return out


def route_commands(cm, route, xy: np.ndarray) -> list:
    """The route's command per keyframe: the turn (`left` / `right` / `straight`) of the next junction
    connector on the ego's planned route that the body centre has not yet left, known before the ego
    gets there (the route is planned when the scene starts); `straight` when the route has no junction
    left. `route` lane indices into `cm.lanes`, `xy (K, 2)` the body centre at the keyframes (the ego
    drives the route's centreline, so its arc position is the nearest point of the route polyline,
    taken monotone)."""
    if not len(route):
        raise ValueError("the simulated scene carries no ego route (SceneSim.ego_route): no route command")
    lanes = [cm.lanes[i] for i in route]
    pts = np.concatenate([ln.pts for ln in lanes])  # (P, 2) the route polyline
    owner = np.concatenate([np.full(len(ln.pts), j) for j, ln in enumerate(lanes)])  # route position of each vertex
    out, lo = [], 0
    for p in np.asarray(xy, dtype=np.float64):
        d = np.linalg.norm(pts[lo:] - p, axis=1)
        lo += int(np.argmin(d))
        j = int(owner[lo])
        nxt = next((ln for ln in lanes[j:] if ln.kind == "connector"), None)
        out.append(nxt.turn if nxt is not None else "straight")
    return out


def check_synth_config(cfg: SynthConfig):
    bad = [c for c in cfg.cities if c not in KNOWN_CITIES]
    if bad or not cfg.cities:
        raise VLPError(f"synth: unknown city {bad[0] if bad else '(none)'!r}; known: {', '.join(KNOWN_CITIES)}")
    if len(set(cfg.cities)) != len(cfg.cities):
        raise VLPError(f"synth: city listed twice in {','.join(cfg.cities)}")
    if not isinstance(cfg.scenes, int) or cfg.scenes < 1:
        raise VLPError(f"synth: --scenes must be >= 1, got {cfg.scenes!r}")
    if cfg.val_scenes is not None and not (0 <= cfg.val_scenes <= cfg.scenes - len(cfg.cities)):
        raise VLPError(f"synth: --val-scenes must be in [0, {cfg.scenes - len(cfg.cities)}] (every city keeps a "
                       f"train scene) with --scenes {cfg.scenes}, got {cfg.val_scenes}")
    W, H = cfg.image_size
    if not (isinstance(W, int) and isinstance(H, int)) or W < 16 or H < 16 or W > 4096 or H > 4096:
        raise VLPError(f"synth: --image-size must be WxH with 16 <= W, H <= 4096, got {W}x{H}")
    if not cfg.version or "/" in cfg.version:
        raise VLPError(f"synth: bad --version {cfg.version!r}")


class _ArrayWriter:
    """Streams a JSON array to `path` through an atomic temp file (committed by the ExitStack)."""

    def __init__(self, stack: contextlib.ExitStack, path: Path):
        tmp = stack.enter_context(atomic_path(path))
        self.f = stack.enter_context(open(tmp, "w"))
        self.f.write("[")
        self.first = True
        self.n = 0
        stack.callback(self._close)

    def extend(self, records: list):
        if not records:
            return
        body = json.dumps(records, separators=(",", ":"))[1:-1]
        self.f.write(body if self.first else "," + body)
        self.first = False
        self.n += len(records)

    def _close(self):
        if not self.f.closed:
            self.f.write("]\n")
            self.f.flush()
            self.f.close()


def generate(out, scenes: int = 20, seed: int = 0, cities=KNOWN_CITIES, images: bool = True,
             image_size=(400, 225), version: str = "v1.0-synth", progress: bool = True,
             val_scenes: int | None = None, lidar: bool | None = None) -> dict:
    """Write the synthetic dataset to `out` (a nuScenes dataroot); return a summary dict.
    `lidar` (default: `images`): write the LIDAR_TOP point clouds."""
    if isinstance(cities, str):
        cities = [c.strip() for c in cities.split(",") if c.strip()]
    cfg = SynthConfig(scenes=scenes, seed=seed, cities=tuple(cities), images=images,
                      lidar=images if lidar is None else bool(lidar),
                      image_size=tuple(image_size), version=version, val_scenes=val_scenes)
    check_synth_config(cfg)

    out = Path(out)
    vdir = out / cfg.version
    maps = {loc: build_city(loc) for loc in cfg.cities}
    for loc, cm in maps.items():
        write_bytes_atomic(out / "maps" / "expansion" / f"{loc}.json", cm.expansion_bytes())
    map_png = {loc: _write_map_png(out, cm) for loc, cm in maps.items()}

    rig = camera_rig(cfg.image_size)
    sim_cfg = SimConfig()
    renderers = {}
    if cfg.images:
        renderers = {loc: SceneRenderer(cm, rig, cfg.image_size) for loc, cm in maps.items()}
    sensor_tok = {ch: _fixed_token("sensor", ch) for ch in ["LIDAR_TOP", *CAMERAS]}
    cat_tok = {name: _fixed_token("category", name) for name in CATEGORIES}
    attr_tok = {name: _fixed_token("attribute", name) for name in ATTRIBUTES}
    map_tok = {loc: _fixed_token("map", loc) for loc in cfg.cities}
    map_logs = {loc: [] for loc in cfg.cities}
    logs, scenes_rec, calib = [], [], []
    names = {loc: [] for loc in cfg.cities}
    cmd_count = {maps[loc].cfg.city: {"left": 0, "right": 0, "straight": 0} for loc in cfg.cities}
    cat_count: dict = {}
    n_samples = n_anns = 0
    timings = {"sim": 0.0, "tables": 0.0, "render": 0.0, "lidar": 0.0}
    if cfg.lidar:
        solid = {loc: light_boxes(cm)[:3] for loc, cm in maps.items()}  # what the lidar sees besides the objects
    per_scene = []  # seconds per scene (sim + tables + images)
    route_cmds: dict = {}  # sample token -> the route's command at its next junction (vlp_route_commands.json)
    stop_gaps: dict = {}  # sample token -> the ego's gap to its stop point, m, or None (vlp_stop_points.json)

    it = progress_bar(range(cfg.scenes), desc="synth scenes", unit="scene", disable=not progress)
    import time

    with contextlib.ExitStack() as stack:
        w = {name: _ArrayWriter(stack, vdir / f"{name}.json")
             for name in ("sample", "sample_data", "ego_pose", "sample_annotation", "instance")}
        for i in it:
            loc = cfg.cities[i % len(cfg.cities)]
            cm = maps[loc]
            city = cm.cfg.city
            t0 = time.perf_counter()
            sim = simulate_scene(cm, np.random.default_rng([cfg.seed, i, 0]), sim_cfg)
            t1 = time.perf_counter()
            tok = _TokenStream(np.random.default_rng([cfg.seed, i, 1]))
            jit = np.random.default_rng([cfg.seed, i, 2])
            name = f"scene-{i + 1:04d}"
            names[loc].append(name)
            vehicle = "n008" if city == "boston" else "n015"
            base_ts = 1533000000000000 + i * 3_600_000_000 + int(jit.integers(0, 10**6))
            tz = "-0400" if city == "boston" else "+0800"
            date = _date(base_ts)
            logname = f"{vehicle}-{date}{tz}"
            log_t, scene_t = tok(2)
            logs.append({"token": log_t, "logfile": logname, "vehicle": vehicle,
                         "date_captured": date[:10], "location": loc})
            map_logs[loc].append(log_t)
            cs_tok = dict(zip(["LIDAR_TOP", *CAMERAS], tok(1 + len(CAMERAS))))
            lt, lyaw = LIDAR
            calib.append({"token": cs_tok["LIDAR_TOP"], "sensor_token": sensor_tok["LIDAR_TOP"],
                          "translation": _r(sensor_to_rear_axle(lt), 6), "rotation": _r(quat_yaw(math.radians(lyaw)), 8),
                          "camera_intrinsic": []})
            for ch, cam in rig.items():
                calib.append(camera_calibration(cs_tok[ch], sensor_tok[ch], cam))

            ks = sim.key_steps
            K = len(ks)
            key_ts = base_ts + np.arange(K, dtype=np.int64) * 500_000
            sample_t = tok(K)
            # ---- sample_data + ego poses (token shared, as in nuScenes) ----
            chans = ["LIDAR_TOP", *CAMERAS]
            sd_tok = np.array(tok(K * len(chans)), dtype=object).reshape(K, len(chans))
            sd_ts = np.zeros((K, len(chans)), np.int64)
            sd_ts[:, 0] = key_ts
            for c, ch in enumerate(CAMERAS, start=1):
                sd_ts[:, c] = key_ts + rig[ch]["offset_us"] + jit.integers(-800, 800, K)
            tsec = (sd_ts - base_ts) / 1e6  # seconds since the first keyframe
            ex, ey, eyaw = body_poses_at(sim.t, sim.ego_xy, sim.ego_yaw, tsec)  # the body (renderer, lidar)
            eq = quat_yaw(eyaw)
            rx, ry, _ = ego_poses_at(sim.t, sim.ego_xy, sim.ego_yaw, tsec)  # the written ego pose: the rear axle
            ego_recs, sd_recs = [], []
            W, H = cfg.image_size
            for c, ch in enumerate(chans):
                for k in range(K):
                    t_ = sd_tok[k, c]
                    ego_recs.append(ego_pose_record(t_, int(sd_ts[k, c]), eq[k, c], rx[k, c], ry[k, c]))
                    if ch == "LIDAR_TOP":
                        fn, fmt, hw = f"samples/LIDAR_TOP/{logname}__LIDAR_TOP__{sd_ts[k, c]}.pcd.bin", "pcd", (0, 0)
                    else:
                        fn, fmt, hw = f"samples/{ch}/{logname}__{ch}__{sd_ts[k, c]}.jpg", "jpg", (H, W)
                    sd_recs.append({"token": t_, "sample_token": sample_t[k], "ego_pose_token": t_,
                                    "calibrated_sensor_token": cs_tok[ch], "timestamp": int(sd_ts[k, c]),
                                    "fileformat": fmt, "is_key_frame": True, "height": hw[0], "width": hw[1],
                                    "filename": fn, "prev": sd_tok[k - 1, c] if k > 0 else "",
                                    "next": sd_tok[k + 1, c] if k + 1 < K else ""})
            samp = [{"token": sample_t[k], "timestamp": int(key_ts[k]), "prev": sample_t[k - 1] if k else "",
                     "next": sample_t[k + 1] if k + 1 < K else "", "scene_token": scene_t} for k in range(K)]

            # ---- annotations ----
            ego_xy = np.stack([ex[:, 0], ey[:, 0]], 1)
            lid = ego_xy + LIDAR[0][0] * np.stack([np.cos(eyaw[:, 0]), np.sin(eyaw[:, 0])], 1)
            dist = np.linalg.norm(sim.xy - ego_xy[:, None], axis=2)
            inr = sim.present & (dist < cfg.ann_range)
            cols = np.nonzero(inr.any(0))[0]  # only objects annotated at some keyframe
            vis = np.zeros(inr.shape)
            pts = np.zeros(inr.shape, np.int64)
            radar = np.zeros(inr.shape, np.int64)
            vis[:, cols], pts[:, cols], radar[:, cols] = lidar_visibility(
                lid, sim.xy[:, cols], sim.yaw[:, cols], sim.size[cols], inr[:, cols])
            ann_recs, inst_recs = _annotations(sim, inr, vis, pts, radar, sample_t, tok, cat_tok, attr_tok)
            cmds = _commands(np.stack([rx[:, 0], ry[:, 0]], 1), eyaw[:, 0])  # the rear axle's, as the tables'
            route_cmds.update(zip(sample_t, route_commands(cm, sim.ego_route, ego_xy)))
            stop_gaps.update(zip(sample_t, [round(float(g), 3) if math.isfinite(g) else None
                                            for g in sim.ego_stop_gap[ks]]))
            for c_ in cmds:
                cmd_count[city][c_] += 1
            for r in inst_recs:
                cn = sim.cat[r.pop("_obj")]
                cat_count[cn] = cat_count.get(cn, 0) + r["nbr_annotations"]
            w["sample"].extend(samp)
            w["sample_data"].extend(sd_recs)
            w["ego_pose"].extend(ego_recs)
            w["sample_annotation"].extend(ann_recs)
            w["instance"].extend(inst_recs)
            n_samples += K
            n_anns += len(ann_recs)
            desc = _describe(sim, cmds, city, inr)
            scenes_rec.append({"token": scene_t, "log_token": log_t, "nbr_samples": K,
                               "first_sample_token": sample_t[0], "last_sample_token": sample_t[-1],
                               "name": name, "description": desc})
            t2 = time.perf_counter()
            if renderers:
                r = renderers[loc]
                for c, ch in enumerate(CAMERAS, start=1):
                    for k in range(K):
                        pose = (float(ex[k, c]), float(ey[k, c]), float(eyaw[k, c]))
                        img = r.render(ch, pose, sim, k, t=float(tsec[k, c]))  # lights at the camera time
                        _write_image(out / sd_recs[c * K + k]["filename"], jpeg_bytes(img, cfg.jpeg_quality))
            t3 = time.perf_counter()
            if cfg.lidar:
                _write_lidar(out, sim, solid[loc], [sd_recs[k]["filename"] for k in range(K)],
                             [(round(float(ex[k, 0]), 4), round(float(ey[k, 0]), 4), float(eyaw[k, 0])) for k in range(K)])
            t4 = time.perf_counter()
            timings["lidar"] += t4 - t3
            timings["sim"] += t1 - t0
            timings["tables"] += t2 - t1
            timings["render"] += t3 - t2
            per_scene.append(t4 - t0)

        # ---- the small tables, then the streamed ones commit as the stack unwinds ----
        write_json_atomic(vdir / "category.json", [{"token": cat_tok[n], "name": n, "description": d, "index": i}
                                                   for i, (n, d) in enumerate(CATEGORIES.items())])
        write_json_atomic(vdir / "attribute.json", [{"token": attr_tok[n], "name": n, "description": d}
                                                    for n, d in ATTRIBUTES.items()])
        write_json_atomic(vdir / "visibility.json", [{"token": t, "level": lv, "description": d}
                                                     for t, lv, d in VISIBILITY])
        write_json_atomic(vdir / "sensor.json", [{"token": sensor_tok[ch], "channel": ch,
                                                  "modality": "lidar" if ch == "LIDAR_TOP" else "camera"}
                                                 for ch in sensor_tok])
        write_json_atomic(vdir / "calibrated_sensor.json", calib, indent=None)
        write_json_atomic(vdir / "log.json", logs)
        write_json_atomic(vdir / "map.json", [{"token": map_tok[loc], "log_tokens": map_logs[loc],
                                               "category": "semantic_prior", "filename": map_png[loc]}
                                              for loc in cfg.cities])
        splits = scene_splits(names, cfg)
        write_json_atomic(vdir / "vlp_splits.json", splits)
        write_json_atomic(vdir / ROUTE_COMMANDS_FILE, {"rule": ROUTE_COMMAND_RULE, "commands": route_cmds}, indent=None)
        write_json_atomic(vdir / STOP_POINTS_FILE, {"rule": STOP_POINT_RULE, "gap_m": stop_gaps}, indent=None)
        write_json_atomic(vdir / "scene.json", scenes_rec)

    total = sum(cat_count.values())
    label_count: dict = {}
    for c_, n in cat_count.items():
        lab = DETECTION.get(c_, "")
        label_count[lab] = label_count.get(lab, 0) + n
    summary = {
        "dataroot": str(out), "version": cfg.version, "scenes": cfg.scenes, "samples": n_samples,
        "annotations": n_anns, "annotations_per_sample": round(n_anns / max(n_samples, 1), 2),
        "splits": {k: len(v) for k, v in splits.items()},
        "command_shares": {c: {k: round(v / max(sum(d.values()), 1), 4) for k, v in d.items()}
                           for c, d in cmd_count.items()},
        "category_shares": {k: round(v / max(total, 1), 4) for k, v in sorted(cat_count.items(), key=lambda x: -x[1])},
        "class_shares": {(k or "(none)"): round(v / max(total, 1), 4)
                         for k, v in sorted(label_count.items(), key=lambda x: -x[1])},
        "long_tail_share": round(sum(label_count.get(k, 0) for k in LONG_TAIL) / max(total, 1), 4),
        "seconds": {k: round(v, 2) for k, v in timings.items()},
        "seconds_per_scene_median": round(float(np.median(per_scene)), 4),
    }
    return summary


def _write_lidar(out: Path, sim, solid: tuple, files: list, poses: list) -> None:
    """One ray-cast LIDAR_TOP sweep per keyframe: the objects present then and the static solids."""
    (lt, lyaw), (s_c, s_s, s_y) = LIDAR, solid
    for k, (fn, (x, y, yaw)) in enumerate(zip(files, poses)):
        c, s = math.cos(yaw), math.sin(yaw)
        origin = np.array([x + c * lt[0] - s * lt[1], y + s * lt[0] + c * lt[1], lt[2]])
        a = yaw + math.radians(lyaw)
        R = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
        _, centres, sizes, yaws = sim_boxes(sim, k)
        pts = cast(origin, R, np.concatenate([centres, s_c]), np.concatenate([sizes, s_s]), np.concatenate([yaws, s_y]))
        write_bytes_atomic(out / fn, pcd_bin_bytes(pts))


def _annotations(sim, inr, vis, pts, radar, sample_t, tok, cat_tok, attr_tok):
    """sample_annotation and instance records of one scene (instances = contiguous runs)."""
    K, N = inr.shape
    prev_in = np.zeros_like(inr)
    prev_in[1:] = inr[:-1]
    next_in = np.zeros_like(inr)
    next_in[:-1] = inr[1:]
    start = inr & ~prev_in
    end = inr & ~next_in
    ks, ns = np.nonzero(inr)  # keyframe-major: the record order
    n_ann = len(ks)
    atok = np.full((K, N), "", dtype=object)
    atok[ks, ns] = tok(n_ann)
    sk, sn = np.nonzero(start)
    n_inst = len(sk)
    itok = tok(n_inst)
    inst_at = np.full((K, N), -1)
    inst_at[sk, sn] = np.arange(n_inst)
    inst_at = np.maximum.accumulate(inst_at, axis=0)
    prev = np.full((K, N), "", dtype=object)
    prev[1:] = np.where(inr[:-1], atok[:-1], "")
    nxt = np.full((K, N), "", dtype=object)
    nxt[:-1] = np.where(inr[1:], atok[1:], "")
    z = sim.size[:, 2] / 2
    q = quat_yaw(sim.yaw)
    vis_tok = np.digitize(vis, [0.4, 0.6, 0.8]) + 1
    attr = _attributes(sim)
    recs = []
    xy = np.round(sim.xy, 3)
    qq = np.round(q, 6)
    size = np.round(sim.size, 3)
    for k, n in zip(ks.tolist(), ns.tolist()):
        a = attr[k, n]
        recs.append({
            "token": atok[k, n], "sample_token": sample_t[k], "instance_token": itok[inst_at[k, n]],
            "visibility_token": str(vis_tok[k, n]), "attribute_tokens": [attr_tok[a]] if a else [],
            "translation": [float(xy[k, n, 0]), float(xy[k, n, 1]), round(float(z[n]), 3)],
            "size": size[n].tolist(), "rotation": qq[k, n].tolist(),
            "prev": prev[k, n], "next": nxt[k, n],
            "num_lidar_pts": int(pts[k, n]), "num_radar_pts": int(radar[k, n]),
        })
    ek, en = np.nonzero(end)
    last = {int(inst_at[k, n]): atok[k, n] for k, n in zip(ek, en)}
    counts = np.bincount(inst_at[ks, ns], minlength=n_inst)
    inst = [{"token": itok[j], "category_token": cat_tok[sim.cat[sn[j]]], "nbr_annotations": int(counts[j]),
             "first_annotation_token": atok[sk[j], sn[j]], "last_annotation_token": last[j], "_obj": int(sn[j])}
            for j in range(n_inst)]
    return recs, inst


def _attributes(sim) -> np.ndarray:
    """(K, N) attribute names ('' = none) from category, role and speed."""
    K, N = sim.present.shape
    moving = sim.speed > 0.4
    cat = np.array(sim.cat, dtype=object)
    cycle = np.isin(cat, ["vehicle.bicycle", "vehicle.motorcycle"])
    vehicle = np.array([c.startswith("vehicle.") for c in sim.cat]) & ~cycle
    ped = np.array([c.startswith("human.pedestrian") for c in sim.cat])
    parked = sim.role == 1
    out = np.full((K, N), "", dtype=object)
    out[:, cycle & parked] = "cycle.without_rider"
    out[:, cycle & ~parked] = "cycle.with_rider"
    out[:, vehicle & parked] = "vehicle.parked"
    mv = np.where(moving, "vehicle.moving", "vehicle.stopped")
    out[:, vehicle & ~parked] = mv[:, vehicle & ~parked]
    pm = np.where(moving, "pedestrian.moving", "pedestrian.standing")
    out[:, ped] = pm[:, ped]
    return out


def _describe(sim, cmds, city, inr) -> str:
    parts = []
    if "left" in cmds:
        parts.append("turn left")
    if "right" in cmds:
        parts.append("turn right")
    if sim.events["stopped"]:
        parts.append("stop")
    n_ped = len({n for n in np.nonzero(inr)[1] if sim.cat[n].startswith("human")})
    if n_ped:
        parts.append(f"peds ({n_ped})")
    if any(sim.cat[n] in ("movable_object.trafficcone", "vehicle.construction") for n in np.nonzero(inr)[1]):
        parts.append("construction zone")
    parts.append("parked cars" if city == "boston" else "carpark")
    return ", ".join(p[0].upper() + p[1:] if i == 0 else p for i, p in enumerate(parts))


def scene_splits(names: dict, cfg: SynthConfig) -> dict:
    train, val = [], []
    for c, (loc, lst) in enumerate(names.items()):
        n = len(lst)
        if cfg.val_scenes is not None:  # shared evenly, the first cities take the remainder
            n_val = min(n - 1, cfg.val_scenes // len(names) + (c < cfg.val_scenes % len(names)))
        else:
            n_val = 0 if n < 2 else max(1, int(round(cfg.val_fraction * n)))
        perm = np.random.default_rng([cfg.seed, 7, KNOWN_CITIES.index(loc)]).permutation(n)
        vset = set(perm[:n_val].tolist())
        for i, nm in enumerate(lst):
            (val if i in vset else train).append(nm)
    return {"train": sorted(train), "val": sorted(val)}


def _write_map_png(out: Path, cm) -> str:
    """The drivable-area mask (0.5 m/px; row 0 = the canvas' top, max y) as nuScenes' map.json PNG."""
    from PIL import Image, ImageDraw

    res = 0.5
    Wp, Hp = int(math.ceil(cm.canvas[0] / res)), int(math.ceil(cm.canvas[1] / res))
    img = Image.new("L", (Wp, Hp), 0)
    dr = ImageDraw.Draw(img)
    for poly in [sg["polygon"] for sg in cm.segments] + [nd["polygon"] for nd in cm.nodes]:
        dr.polygon([(float(x / res), float(Hp - y / res)) for x, y in poly], fill=255)
    import io

    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=False)
    fn = f"maps/{_fixed_token('map-png', cm.cfg.location)}.png"
    write_bytes_atomic(out / fn, buf.getvalue())
    return fn


def _write_image(path: Path, data: bytes) -> None:
    """Temp file + os.replace, like data.io.write_bytes_atomic but without an fsync per image
    (an fsync per JPEG costs ~35 ms here, 240 per scene); the tables, written last and fsynced,
    are the dataset's commit marker."""
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def jpeg_bytes(img, quality: int) -> bytes:
    import io

    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _date(ts_us: int) -> str:
    import datetime

    d = datetime.datetime.fromtimestamp(ts_us / 1e6, tz=datetime.timezone.utc)
    return d.strftime("%Y-%m-%d-%H-%M-%S")


def _r(a, nd: int) -> list:
    return np.round(np.asarray(a, float), nd).tolist()
