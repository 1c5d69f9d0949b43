"""The synthetic world in closed loop: one scene of the batch simulator, driven by a planner.

`World(cm, cfg).reset(seed)` draws the scene of `np.random.default_rng(seed)` exactly as
`data.synth_sim.simulate_scene` does (a `TrafficSim`), simulates it once to its end with the ego
driving by IDM (the log: it defines the route and, non-reactive, is what the others replay),
then starts a second copy and runs its warm-up, so that at t = 0 the driven ego is where the
log's ego is. `step(plan)` advances 0.5 s (one planning period, 2 Hz):

- the plan, waypoints (T, 2) of the ego pose at 0.5 s, 1.0 s, ... in the ego frame of the last
  `sensors()` keyframe (x forward, y left), is tracked at 10 Hz by a controller (pure pursuit for
  the steering, a speed loop on the plan's timing) on a kinematic bicycle model (rear axle,
  wheelbase 2.588 m, steering within +-0.55 rad, acceleration within [-8, 3] m/s^2);
- the other vehicles step their IDM at the world's 0.25 s: reactive (default), vehicle 0 is put
  where the driven ego is and the others react to it (`TrafficSim.step(ego=...)`); non-reactive,
  they replay the log (they follow the log's ego, not the driven one); pedestrians cross and
  walk on, lights cycle, by the clock;
- infractions are detected at every controller tick (`events`): collisions (the ego's box, the
  world's 4.08 x 1.85 m body, overlapping any object's box or a traffic-light pole), red lights
  (the front bumper passing a stop line of the route by more than `red_tol_m` while the light is
  red; amber is not red), off-road (a footprint corner, `offroad_tol_m` inside the box, outside
  the road and intersection polygons), route deviation (more than `deviation_m` from the route:
  the route ends), stuck (moved less than 1 m in `stuck_s`: ends), timeout (not done at
  `route_s + slack_s`: ends).

The route is the log's ego path over its first `route_s` seconds: its length is what route
completion divides by; reaching within `end_tol_m` of its end completes it (a route may end where the
log's driver stopped at a stop line). `sensors()` gives what the car's sensors see at the current keyframe: the
ego pose records (LIDAR_TOP keyframe and each camera at its own trigger offset, written by
data/synth.py's `ego_poses_at` / `ego_pose_record`, so a change of the world's pose convention
carries over) and, on request, the six camera images rendered (data/synth_render.py) from those
poses. LIDAR_TOP is not ray-cast: the driving model reads lidar only through the training-time
depth loss.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from data.geometry import obb_overlap, quat_to_matrix
from data.synth import CAMERAS, body_poses_at, camera_rig, ego_pose_record, ego_poses_at, quat_yaw
from data.synth_map import CityMap
from data.synth_render import SceneRenderer, light_boxes
from data.synth_sim import SimConfig, TrafficSim
from vlp.core.contracts import EGO_CENTRE_X_M

WHEELBASE_M = 2.588          # Renault Zoe
REAR_AXLE_BEHIND_CENTRE_M = EGO_CENTRE_X_M  # the body's centre is this far ahead of the rear axle
MAX_STEER = 0.55             # rad
ACC_RANGE = (-8.0, 3.0)      # m/s^2
PLAN_DT = 0.5                # s between waypoints and between planning steps
INFRACTIONS = ("collision_pedestrian", "collision_vehicle", "collision_static", "red_light", "off_road",
               "route_deviation", "stuck", "timeout")


@dataclass(frozen=True)
class WorldConfig:
    route_s: float = 20.0       # seconds of the log's drive that make the route
    slack_s: float = 10.0       # extra seconds allowed to finish it (then: timeout)
    reactive: bool = True       # other vehicles react to the driven ego (else they replay the log)
    ctrl_dt: float = 0.1        # controller / bicycle-model step (10 Hz)
    red_tol_m: float = 1.5      # front bumper this far past a red light's stop line = a red-light infraction
    offroad_tol_m: float = 0.3  # footprint corners this far inside the box are checked against the road
    deviation_m: float = 8.0    # this far from the route: route deviation (ends)
    stuck_s: float = 20.0       # moving less than 1 m in this long: stuck (ends)
    on_route_m: float = 2.5     # within this of the route centreline: the ego is on its lane (IDM leaders)
    end_tol_m: float = 0.5      # this close to the route's end is its end (a route may end at a stop line)


class _RoadMask:
    """The road and intersection polygons rasterised at 0.25 m (per city, built once)."""

    RES = 0.25
    _cache: dict = {}

    def __init__(self, cm: CityMap):
        from PIL import Image, ImageDraw

        W, H = int(math.ceil(cm.canvas[0] / self.RES)) + 1, int(math.ceil(cm.canvas[1] / self.RES)) + 1
        img = Image.new("1", (W, H), 0)
        dr = ImageDraw.Draw(img)
        for poly in [sg["polygon"] for sg in cm.segments] + [nd["polygon"] for nd in cm.nodes]:
            dr.polygon([(float(x / self.RES), float(y / self.RES)) for x, y in poly], fill=1)
        self.mask = np.asarray(img, bool)  # row = y / RES

    @classmethod
    def of(cls, cm: CityMap) -> "_RoadMask":
        key = cm.cfg.location
        if key not in cls._cache or cls._cache[key][0] is not cm:
            cls._cache[key] = (cm, cls(cm))
        return cls._cache[key][1]

    def on_road(self, xy: np.ndarray) -> np.ndarray:
        ij = np.round(np.asarray(xy) / self.RES).astype(int)
        H, W = self.mask.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        out = np.zeros(len(ij), bool)
        out[ok] = self.mask[ij[ok, 1], ij[ok, 0]]
        return out


@dataclass
class Event:
    kind: str      # one of INFRACTIONS, or "collision_not_at_fault"
    t: float       # seconds since the route's start
    what: str = ""  # the object's category, the light, ...

    def as_dict(self) -> dict:
        return {"kind": self.kind, "t": round(self.t, 2), "what": self.what}


@dataclass
class Keyframe:
    """What the sensors saw at one keyframe (2 Hz)."""
    t: float                 # seconds since the route's start
    timestamp: int           # microseconds
    lidar_pose: dict         # the LIDAR_TOP keyframe's ego_pose record (the sample's ego frame)
    camera_poses: dict       # channel -> ego_pose record at the camera's trigger time
    images: dict = field(default_factory=dict)  # channel -> PIL image (when rendered)


class World:
    """The closed-loop world of one city map (see the module docstring)."""

    def __init__(self, cm: CityMap, cfg: WorldConfig = WorldConfig(), image_size: tuple = (400, 225)):
        self.cm, self.cfg = cm, cfg
        self.image_size = tuple(image_size)
        self.rig = camera_rig(self.image_size)
        self.road = _RoadMask.of(cm)
        self._renderer = None
        c, s, y, _ = light_boxes(cm)
        poles = s[:, 2] < 2.8  # the poles (the housings hang above the car)
        self.poles = (c[poles, :2], s[poles, 1::-1] / 2 + 0.05, y[poles])  # centres, half (l, w), yaw
        # the ego pose the world writes, relative to the body centre (data/synth.py's convention)
        px, py, _ = ego_poses_at(np.array([0.0, 1.0]), np.zeros((2, 2)), np.zeros(2), np.array(0.0))
        self._pose_off = np.array([float(px), float(py)])

    # ------------------------------------------------------------------ setup
    def sim_config(self) -> SimConfig:
        return SimConfig(duration=self.cfg.route_s + self.cfg.slack_s + 1.0)

    def reset(self, seed) -> "World":
        """Start the scene of `np.random.default_rng(seed)`: the log first, then the live world at t = 0."""
        sc = self.sim_config()
        self.seed = seed
        log = TrafficSim(self.cm, np.random.default_rng(seed), sc)
        for _ in range(log.n_steps):
            log.step()
        self.log = log
        live = TrafficSim(self.cm, np.random.default_rng(seed), sc) if self.cfg.reactive else log
        self.live = live
        w = live.warm
        if self.cfg.reactive:
            for _ in range(w + 1):  # the warm-up: everyone (the ego too) by IDM, as the log
                live.step()
        self.k_sim = w + 1  # the next IDM step (the record w is the state at t = 0)
        self.dt_sim = sc.dt
        # the ego's route (vehicle 0's): dense centreline, arc length, heading, stop lines
        n0 = int(np.searchsorted(log.as_, 5000.0))  # route 0's vertices (route m lives at m * 10 km)
        rx, ry, rs, rh = log.ax[:n0], log.ay[:n0], log.as_[:n0], log.ah[:n0]
        q = np.arange(rs[0], rs[-1], 0.5)
        self.route_s_arr = q
        self.route_xy = np.stack([np.interp(q, rs, rx), np.interp(q, rs, ry)], 1)
        self.route_h = np.interp(q, rs, rh)
        self.s_log = log.S_rec[:, 0].copy()  # the log ego's arc length per step
        self.t_sim = log.t
        self.s_start = float(self.s_log[w])
        k_end = w + int(round(self.cfg.route_s / sc.dt))
        self.s_end = float(self.s_log[min(k_end, log.n_steps - 1)])
        self.length = self.s_end - self.s_start
        lights = (log.st_kind[0] == 0) & np.isfinite(log.st_s[0])
        self.stops = [(float(s_), int(n_), int(b_)) for s_, n_, b_ in
                      zip(log.st_s[0][lights], log.st_node[0][lights], log.st_b[0][lights])]
        # the ego: body centre, yaw, speed, steering; its track (for poses at any past time)
        self.body = log.size[0]  # w, l, h
        x0, y0, h0 = log.vehicle_poses(log.S_rec[w])
        self.x, self.y, self.yaw, self.v, self.steer = float(x0[0]), float(y0[0]), float(h0[0]), float(log.V_rec[w, 0]), 0.0
        X, Y, H = log.vehicle_poses(log.S_rec[:w + 1])
        self.track_t = list(log.t[:w + 1])
        self.track_xy = [np.array([a, b]) for a, b in zip(X[:, 0], Y[:, 0])]
        self.track_yaw = list(np.unwrap(H[:, 0]))
        self.t = 0.0
        self.s_ego = self.s_start
        self.progress = 0.0          # metres of route completed (on road)
        self.lateral = 0.0
        self.events: list[Event] = []
        self.hit: set = set()
        self.offroad = False
        self.offroad_m = 0.0
        self.done, self.ended_by = False, ""
        self.red_passed: set = set()
        self.moved = [(0.0, self.x, self.y)]
        self.plan_global = None
        self.frame = None  # the ego_pose record of the last keyframe's LIDAR_TOP (the plan's frame)
        self.timings = {"sim": 0.0, "render": 0.0}
        return self

    # ------------------------------------------------------------------ geometry
    def _project(self, x: float, y: float) -> tuple[float, float]:
        """(arc length along the route, distance from it) near the last known position."""
        q = self.route_s_arr
        lo = np.searchsorted(q, self.s_ego - 6.0)
        hi = np.searchsorted(q, self.s_ego + 25.0)
        seg = self.route_xy[lo:hi]
        if len(seg) == 0:
            return self.s_ego, 1e9
        d = np.hypot(seg[:, 0] - x, seg[:, 1] - y)
        i = int(np.argmin(d))
        return float(q[lo + i]), float(d[i])

    def _ego_dict(self, dt_ahead: float = 0.0) -> dict:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        x, y = self.x + c * self.v * dt_ahead, self.y + s * self.v * dt_ahead
        return {"s": self.s_ego + self.v * dt_ahead, "v": self.v, "xy": np.array([x, y]), "yaw": self.yaw,
                "on_route": self.lateral < self.cfg.on_route_m}

    def pose_xy(self, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Where the written ego pose is for a body centre at xy (..., 2) heading yaw (...,)."""
        c, s = np.cos(yaw), np.sin(yaw)
        ox, oy = self._pose_off
        return np.stack([xy[..., 0] + c * ox - s * oy, xy[..., 1] + s * ox + c * oy], -1)

    def route_point(self, arc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Route centreline points (..., 2) and headings at arc lengths (body centres on the route)."""
        q = self.route_s_arr
        return (np.stack([np.interp(arc, q, self.route_xy[:, 0]), np.interp(arc, q, self.route_xy[:, 1])], -1),
                np.interp(arc, q, self.route_h))

    # ------------------------------------------------------------------ the other objects
    def _vehicle_state(self, tau: float):
        """Arc lengths and speeds of the vehicles at time tau, linear between the recorded IDM steps."""
        sim, k = self.live, self.k_sim
        t = self.t_sim
        hi = int(np.clip(np.searchsorted(t[:k], tau), 1, k - 1))
        lo = hi - 1
        f = float(np.clip((tau - t[lo]) / (t[hi] - t[lo]), 0.0, 1.0))
        S = sim.S_rec[lo] + f * (sim.S_rec[hi] - sim.S_rec[lo])
        V = sim.V_rec[lo] + f * (sim.V_rec[hi] - sim.V_rec[lo])
        return S, V

    def objects(self, tau: float) -> tuple:
        """(xy (N, 2), yaw (N,), speed (N,), present (N,)) of the SceneSim's object columns at time tau."""
        S, V = self._vehicle_state(tau)
        return self.live.objects_at(tau, S, V)

    # ------------------------------------------------------------------ stepping
    def _set_plan(self, plan: np.ndarray, frame: dict) -> None:
        """The plan (T, 2) in the ego frame of `frame` (an ego_pose record) -> rear-axle targets (global)."""
        plan = np.asarray(plan, np.float64).reshape(-1, 2)
        R = quat_to_matrix(np.asarray(frame["rotation"], np.float64))[:2, :2]
        o = np.asarray(frame["translation"][:2], np.float64)
        pts = plan @ R.T + o  # global pose points
        cur_pose = self.pose_xy(np.array([self.x, self.y]), np.array(self.yaw))
        P = np.concatenate([cur_pose[None], pts])  # (T+1, 2), t = 0, 0.5, ...
        d = np.diff(P, axis=0)
        hd = np.where(np.hypot(d[:, 0], d[:, 1]) > 0.2, np.arctan2(d[:, 1], d[:, 0]), np.nan)
        h = np.concatenate([[self.yaw], hd])
        for i in range(1, len(h)):  # a waypoint that barely moves keeps the previous heading
            if not np.isfinite(h[i]):
                h[i] = h[i - 1]
        # pose point -> body centre -> rear axle, at each waypoint's heading
        c, s = np.cos(h), np.sin(h)
        ox, oy = self._pose_off
        bx = P[:, 0] - (c * ox - s * oy)
        by = P[:, 1] - (s * ox + c * oy)
        rear = np.stack([bx - c * REAR_AXLE_BEHIND_CENTRE_M, by - s * REAR_AXLE_BEHIND_CENTRE_M], 1)
        seg = np.hypot(*np.diff(rear, axis=0).T)
        self._plan = (rear, np.concatenate([[0.0], np.cumsum(seg)]), self.t)
        self.plan_global = pts

    def _control(self, tau: float) -> tuple[float, float]:
        """(acceleration, steering) at tau for the current plan."""
        rear_pts, cum, t0 = self._plan
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rx, ry = self.x - c * REAR_AXLE_BEHIND_CENTRE_M, self.y - s * REAR_AXLE_BEHIND_CENTRE_M
        times = PLAN_DT * np.arange(len(cum))
        # progress along the plan: the nearest point of its polyline
        a, b = rear_pts[:-1], rear_pts[1:]
        ab = b - a
        L2 = np.maximum((ab ** 2).sum(1), 1e-9)
        u = np.clip(((np.array([rx, ry]) - a) * ab).sum(1) / L2, 0, 1)
        near = a + u[:, None] * ab
        j = int(np.argmin(np.hypot(near[:, 0] - rx, near[:, 1] - ry)))
        s_e = cum[j] + u[j] * math.sqrt(L2[j])
        tt = tau - t0
        s_ref = float(np.interp(tt, times, cum))  # where the plan wants the ego now
        v_ff = float(np.interp(tt + self.cfg.ctrl_dt, times[:-1] + PLAN_DT / 2, np.diff(cum) / PLAN_DT)) if len(cum) > 1 else 0.0
        v_tgt = max(0.0, v_ff + 0.8 * (s_ref - s_e))
        if cum[-1] < 0.3:  # the plan stays put: stop
            v_tgt = 0.0
        acc = float(np.clip((v_tgt - self.v) / 0.3, *ACC_RANGE))
        # pure pursuit on the plan polyline (extended along its last heading)
        Ld = float(np.clip(2.0 + 0.5 * self.v, 3.0, 10.0))
        steer = self.steer
        if cum[-1] >= 0.5:
            target_s = s_e + Ld
            if target_s <= cum[-1]:
                px, py = np.interp(target_s, cum, rear_pts[:, 0]), np.interp(target_s, cum, rear_pts[:, 1])
            else:
                dd = rear_pts[-1] - rear_pts[-2] if np.hypot(*(rear_pts[-1] - rear_pts[-2])) > 1e-3 else np.array([c, s])
                dd = dd / np.hypot(*dd)
                px, py = rear_pts[-1] + (target_s - cum[-1]) * dd
            lx = c * (px - rx) + s * (py - ry)
            ly = -s * (px - rx) + c * (py - ry)
            alpha = math.atan2(ly, lx)
            dist = max(math.hypot(lx, ly), 1e-3)
            steer = math.atan2(2 * WHEELBASE_M * math.sin(alpha), dist) if lx > -0.5 else math.copysign(MAX_STEER, ly)
        steer = float(np.clip(steer, -MAX_STEER, MAX_STEER))
        return acc, steer

    def tick(self, acc: float, steer: float) -> None:
        dt = self.cfg.ctrl_dt
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rx, ry = self.x - c * REAR_AXLE_BEHIND_CENTRE_M, self.y - s * REAR_AXLE_BEHIND_CENTRE_M
        v = self.v
        rx += v * c * dt
        ry += v * s * dt
        self.yaw += v / WHEELBASE_M * math.tan(steer) * dt
        self.v = max(0.0, v + acc * dt)
        self.steer = steer
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        self.x, self.y = rx + c * REAR_AXLE_BEHIND_CENTRE_M, ry + s * REAR_AXLE_BEHIND_CENTRE_M
        self.t += dt
        self.t = round(self.t, 9)
        self.track_t.append(self.t)
        self.track_xy.append(np.array([self.x, self.y]))
        self.track_yaw.append(self.yaw)

    def _sim_step(self) -> None:
        if self.k_sim >= self.live.n_steps:
            return
        if self.cfg.reactive:
            dt_ahead = float(self.t_sim[self.k_sim - 1] - self.t)  # the step starts at the previous record's time
            self.live.step(ego=self._ego_dict(max(dt_ahead, 0.0)))
        self.k_sim += 1

    def step(self, plan: np.ndarray, frame: dict | None = None) -> list[Event]:
        """Track `plan` (T, 2), in the ego frame of `frame` (default: the last keyframe's LIDAR_TOP
        pose), for 0.5 s; -> the infractions that happened."""
        import time

        if self.done:
            return []
        frame = frame or self.frame
        self._set_plan(plan, frame)
        n0 = len(self.events)
        t_end = round(self.t + PLAN_DT, 9)
        t0 = time.perf_counter()
        while self.t < t_end - 1e-9 and not self.done:
            # the world's next 0.25 s, as soon as the coming tick ends past the last recorded step
            while self.k_sim < self.live.n_steps and self.t_sim[self.k_sim - 1] < self.t + self.cfg.ctrl_dt - 1e-9:
                self._sim_step()
            acc, steer = self._control(self.t)
            self.tick(acc, steer)
            self.check()
        self.timings["sim"] += time.perf_counter() - t0
        return self.events[n0:]

    # ------------------------------------------------------------------ infractions
    def _add(self, kind: str, what: str = "") -> None:
        self.events.append(Event(kind, self.t, what))

    def _end(self, why: str) -> None:
        self.done, self.ended_by = True, why

    def check(self) -> None:
        cfg = self.cfg
        s_prev = self.s_ego
        s_new, lat = self._project(self.x, self.y)
        self.s_ego, self.lateral = max(s_new, s_prev - 1.0), lat
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        w, l = float(self.body[0]), float(self.body[1])
        # off-road: the footprint's corners (offroad_tol_m inside) on the road polygons
        hl, hw = l / 2 - cfg.offroad_tol_m, w / 2 - cfg.offroad_tol_m
        corners = np.array([[self.x + c * a - s * b, self.y + s * a + c * b] for a in (hl, -hl) for b in (hw, -hw)])
        off = not self.road.on_road(corners).all()
        if off and not self.offroad:
            self._add("off_road")
        self.offroad = off
        # progress along the route (what is driven off-road does not count)
        gain = max(0.0, min(self.s_ego, self.s_end) - max(s_prev, self.s_start))
        if gain > 0 and lat < cfg.deviation_m:
            if off:
                self.offroad_m += gain
            else:
                self.progress += gain
        # red lights: the front bumper passing a stop line of the route (on the route) while red
        front_prev, front = s_prev + l / 2, self.s_ego + l / 2
        if lat < cfg.on_route_m:
            for i, (st, node, appr) in enumerate(self.stops):
                if i in self.red_passed:
                    continue
                line = st + cfg.red_tol_m
                if front_prev < line <= front:
                    self.red_passed.add(i)
                    if int(self.cm.light_state(np.array([node]), np.array([appr]), self.t)[0]) == self.cm.RED:
                        self._add("red_light", f"node {node} approach {appr}")
        # collisions: objects at this time, and the light poles
        xy, yaw, spd, pres = self.objects(self.t)
        centre = np.array([self.x, self.y])
        size = self.live.obj_size
        near = pres & (np.hypot(xy[:, 0] - self.x, xy[:, 1] - self.y) < 12.0)
        idx = np.flatnonzero(near)
        if len(idx):
            hit = obb_overlap(centre, np.array([l / 2, w / 2]), self.yaw, xy[idx], size[idx][:, [1, 0]] / 2, yaw[idx])
            for n in idx[hit]:
                if ("o", int(n)) in self.hit:
                    continue
                self.hit.add(("o", int(n)))
                cat = self.live.cat[n]
                kind = ("collision_pedestrian" if cat.startswith("human.") else
                        "collision_vehicle" if cat.startswith("vehicle.") else "collision_static")
                rel = xy[n] - centre
                behind = (c * rel[0] + s * rel[1]) < -l / 4 and kind != "collision_static"
                if self.v < 0.3 or behind:  # NAVSIM's rule: the ego at rest or hit from behind is not at fault
                    self._add("collision_not_at_fault", cat)
                else:
                    self._add(kind, cat)
        pc, ph, py = self.poles
        near = np.hypot(pc[:, 0] - self.x, pc[:, 1] - self.y) < 6.0
        if near.any():
            hit = obb_overlap(centre, np.array([l / 2, w / 2]), self.yaw, pc[near], ph[near], py[near])
            for n in np.flatnonzero(near)[hit]:
                if ("p", int(n)) not in self.hit:
                    self.hit.add(("p", int(n)))
                    self._add("collision_static", "traffic light pole")
        # the route's end, deviation, stuck, timeout
        if lat >= cfg.deviation_m:
            self._add("route_deviation")
            self._end("route_deviation")
        elif self.s_ego >= self.s_end - cfg.end_tol_m:
            self._end("completed")
        self.moved.append((self.t, self.x, self.y))
        while self.moved and self.moved[0][0] < self.t - cfg.stuck_s - 1e-9:
            self.moved.pop(0)
        if not self.done and self.t >= cfg.stuck_s - 1e-9:
            t_, x_, y_ = self.moved[0]
            if math.hypot(self.x - x_, self.y - y_) < 1.0:
                self._add("stuck")
                self._end("stuck")
        if not self.done and self.t >= cfg.route_s + cfg.slack_s - 1e-9:
            self._add("timeout")
            self._end("timeout")

    @property
    def completion(self) -> float:
        """Route completion in [0, 1]: metres of the route driven on the road / the route's length."""
        return 1.0 if self.ended_by == "completed" and self.offroad_m == 0 else min(1.0, self.progress / max(self.length, 1e-6))

    # ------------------------------------------------------------------ sensors
    def renderer(self):
        if self._renderer is None:
            key = (self.cm.cfg.location, self.image_size)
            cache = World._renderers
            if key not in cache or cache[key].cm is not self.cm:
                cache[key] = SceneRenderer(self.cm, self.rig, self.image_size)
            self._renderer = cache[key]
        return self._renderer

    _renderers: dict = {}

    def sensors(self, t: float | None = None, images: bool = True) -> Keyframe:
        """The keyframe at time t (default: now; a past time t <= now works too): the ego pose records
        (LIDAR_TOP at t, each camera at t + its trigger offset) and, with `images`, the six views
        rendered from those poses with the objects and lights at the camera's time."""
        import time

        t = self.t if t is None else float(t)
        tt, xy, yw = np.array(self.track_t), np.array(self.track_xy), np.array(self.track_yaw)
        if t >= tt[-1] - 1e-9:  # the cameras fire a few ms later: constant speed and yaw rate from now
            w_rate = (yw[-1] - yw[-2]) / max(tt[-1] - tt[-2], 1e-6) if len(tt) > 1 else 0.0
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            tt = np.append(tt, tt[-1] + 0.1)
            xy = np.vstack([xy, xy[-1] + 0.1 * self.v * np.array([c, s])])
            yw = np.append(yw, yw[-1] + 0.1 * w_rate)
        ts = int(round(t * 1e6))
        tsec = np.array([t] + [t + self.rig[ch]["offset_us"] / 1e6 for ch in CAMERAS])
        ex, ey, eyaw = ego_poses_at(tt, xy, yw, tsec)  # the poses as the world writes them
        # the body's own pose at those times: where the renderer puts the camera rig (synth renders
        # from the simulated body too, whatever reference point the written pose uses)
        bx, by, byaw = body_poses_at(tt, xy, yw, tsec)
        eq = quat_yaw(eyaw)
        recs = [ego_pose_record(f"ego-{ts}-{c}", ts + (0 if c == 0 else self.rig[list(CAMERAS)[c - 1]]["offset_us"]),
                                eq[c], ex[c], ey[c]) for c in range(len(tsec))]
        kf = Keyframe(t=t, timestamp=ts, lidar_pose=recs[0], camera_poses=dict(zip(CAMERAS, recs[1:])))
        if images:
            t0 = time.perf_counter()
            r = self.renderer()
            cols = getattr(self, "_cols", None)
            if cols is None:
                cols = self._cols = np.array([r.colour(c_, n) for n, c_ in enumerate(self.live.cat)], float).reshape(-1, 3)
            for c, ch in enumerate(CAMERAS, start=1):
                oxy, oyaw, _, pres = self.objects(float(tsec[c]))
                n = np.flatnonzero(pres)
                size = self.live.obj_size
                boxes = (np.concatenate([oxy[n], size[n, 2:3] / 2], 1), size[n], oyaw[n], cols[n])
                kf.images[ch] = r.render_view(ch, (float(bx[c]), float(by[c]), float(byaw[c])), boxes,
                                              lights_t=float(tsec[c]))
            self.timings["render"] += time.perf_counter() - t0
        if t >= self.t - 1e-9:
            self.frame = recs[0]
        return kf

    # ------------------------------------------------------------------ the privileged driver
    def expert_plan(self, frame: dict | None = None, n: int = 6) -> np.ndarray:
        """The simulator's own driver, privileged: IDM along the route (its leader, red lights,
        occupied crossings, curve speeds, from the world's state), rolled out for n x 0.5 s at 0.1 s
        with the leader at constant speed; -> waypoints (n, 2) in the ego frame of `frame`."""
        frame = frame or self.frame
        aux = self.live.probe(self._ego_dict(), self.k_sim)
        arcs = self._rollout(aux, n)
        gap = self._conflict_gap(arcs)  # yield to a vehicle or pedestrian whose path it would cross
        if gap is not None:
            arcs = self._rollout({**aux, "gap_stop": min(aux["gap_stop"], gap)}, n)
        arc = self.s_ego + arcs[4::5][:n]
        # from where the ego is (its offset from the centreline closes in along the plan)
        p, h = self.route_point(arc)
        p = self.pose_xy(p, h)
        R = quat_to_matrix(np.asarray(frame["rotation"], np.float64))[:2, :2]
        o = np.asarray(frame["translation"][:2], np.float64)
        return ((p - o) @ R).astype(np.float32)

    def _rollout(self, aux: dict, n: int) -> np.ndarray:
        """Arc lengths travelled (n x 5 steps of 0.1 s) by IDM with the leader at constant speed."""
        sim = self.live
        a_max, T = float(sim.a_max[0]), float(sim.T_gap[0])
        sab = 2 * math.sqrt(a_max * 2.5)
        v, s_ = self.v, 0.0
        gl, vl, go, vcap = aux["gap_lead"], aux["v_lead"], aux["gap_stop"], aux["v_cap"]
        dt, out = 0.1, []
        for _ in range(int(round(n * PLAN_DT / dt))):
            free = 1 - (v / max(vcap, 0.5)) ** 4
            sl = 2.0 + max(0.0, v * T + v * (v - vl) / sab)
            so = 0.5 + max(0.0, v * 0.8 + v * v / sab)
            al = a_max * (free - ((sl / max(gl, 0.1)) ** 2 if math.isfinite(gl) else 0.0))
            ao = a_max * (free - ((so / max(go, 0.05)) ** 2 if math.isfinite(go) else 0.0))
            acc = min(max(min(al, ao), -9.0), a_max)
            v_new = max(0.0, v + acc * dt)
            s_ += v_new * dt
            gl -= (v_new - vl) * dt
            go -= v_new * dt
            v = v_new
            out.append(s_)
        return np.array(out)

    def _conflict_gap(self, arcs: np.ndarray, horizon: float = 3.0) -> float | None:
        """The front-bumper gap to stop at when the rolled-out ego (arcs at 0.1 s steps) would overlap
        a moving vehicle or pedestrian ahead of it or beside it, both at constant velocity; None if none
        (or if the ego is already in the overlap: it goes on rather than stop in the other's path)."""
        xy, yaw, spd, pres = self.objects(self.t)
        cat = self.live.cat
        moving = pres & (spd > 0.3) & (np.hypot(xy[:, 0] - self.x, xy[:, 1] - self.y) < 45.0)
        idx = np.flatnonzero(moving)
        if not len(idx):
            return None
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rel = xy[idx] - [self.x, self.y]
        idx = idx[(c * rel[:, 0] + s * rel[:, 1]) > -self.body[1] / 2]  # not the ones behind
        if not len(idx):
            return None
        size = self.live.obj_size[idx][:, [1, 0]] / 2
        for j in range(1, int(round(horizon / 0.1)) + 1, 2):
            tau = 0.1 * j
            p, h = self.route_point(np.array(self.s_ego + arcs[j - 1]))
            oxy = xy[idx] + (spd[idx] * tau)[:, None] * np.stack([np.cos(yaw[idx]), np.sin(yaw[idx])], 1)
            hit = obb_overlap(p, np.array([self.body[1] / 2 + 0.8, self.body[0] / 2 + 0.3]), float(h), oxy, size, yaw[idx])
            if hit.any():
                gap = float(arcs[j - 1]) - 2.0
                if gap <= 0.0 and self.v > 0.5:
                    return None
                return max(gap, 0.0)
        return None

    def route_command_point(self, horizon_s: float = 3.0) -> np.ndarray:
        """The route's point (the written pose's) where the log's driver would be `horizon_s` after
        reaching the ego's current arc length: what the driving command is read from."""
        s_log, t = self.s_log, self.t_sim
        i = int(np.searchsorted(s_log, self.s_ego))
        if i >= len(s_log) - 1:
            d = horizon_s * max(float(self.live.v0[0]), 1.0)
        else:
            t_star = float(t[i])
            d = float(np.interp(t_star + horizon_s, t, s_log)) - float(s_log[i])
        p, h = self.route_point(np.array(self.s_ego + d))
        return self.pose_xy(p, h)

    def info(self) -> dict:
        """The route's features: its length, lights, crossings and a lead vehicle in the log."""
        log, w = self.log, self.log.warm
        k_end = w + int(round(self.cfg.route_s / self.dt_sim))
        st = [s_ for s_, _, _ in self.stops if self.s_start <= s_ <= self.s_end + 30.0]
        lead = False
        X, Y, H = log.vehicle_poses(log.S_rec[w:k_end:4])
        for j in range(len(X)):
            c, s = math.cos(H[j, 0]), math.sin(H[j, 0])
            lon = c * (X[j, 1:] - X[j, 0]) + s * (Y[j, 1:] - Y[j, 0])
            lat = -s * (X[j, 1:] - X[j, 0]) + c * (Y[j, 1:] - Y[j, 0])
            lead |= bool(((lon > 2) & (lon < 30) & (np.abs(lat) < 1.5)).any())
        cross = (log.st_kind[0] == 1) & (log.st_s[0] >= self.s_start) & (log.st_s[0] <= self.s_end + 5.0)
        occ_any = log.occ[w:k_end].any(0)
        busy = int(sum(bool(occ_any[a]) for a in log.st_a[0][cross]))
        stopped = bool((log.V_rec[w:k_end, 0] < 0.3).any())
        return {"length_m": round(self.length, 2), "lights": len(st), "lead": lead, "busy_crossings": busy,
                "log_stops": stopped}
