"""Traffic simulation of one synthetic scene: the ego's route, lane-following traffic, parked
vehicles, pedestrians, cyclists and static objects.

Vehicles (the ego among them) follow lanes along routes through the intersection connectors
with the Intelligent Driver Model: they keep a time gap to their leader (same lane or the
next two lanes of their route, a vehicle already in the intersection that merges into the
lane they are heading for, or one that took the other branch of their lane's fork and is not
yet clear of it), slow down for curves (lateral acceleration limit), stop at red lights (two
phases: opposite approaches are green together) when they can do so comfortably, yield to
pedestrians on crossings, and give way in the intersections by a right-of-way rule with gap
acceptance (`TrafficSim._give_way`; the conflict zones of every pair of connectors are computed
once per city, `_CityIndex._conflicts`): the committed (past the stop line, or unable to stop
before it) go before the others, by when they committed; the others in the order straight,
kerb-side turn, turn across the traffic (a left turner in Boston waits for the oncoming
traffic). No two vehicles overlap at the first step (`TrafficSim._spawn_check`). Pedestrians walk
along sidewalks or cross at crossings; static objects (barriers, cones, construction zones, parked
cars and bicycles) stand still. Everything is vectorised over the scene's objects with numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.geometry import obb_overlap
from data.synth_map import LANE_W, CityMap, polyline_frame


@dataclass(frozen=True)
class SimConfig:
    duration: float = 20.0      # seconds recorded per scene (nuScenes scenes are ~20 s)
    warmup: float = 3.0         # seconds simulated before the first keyframe (a multiple of dt)
    dt: float = 0.25            # seconds per simulation step (IDM is stable at this step)
    key_every: int = 2          # simulation steps per keyframe (2 Hz)
    spawn_radius: float = 95.0  # metres around the ego's route where traffic starts
    near_radius: float = 60.0   # metres around the ego's route for pedestrians and static objects
    route_len: float = 430.0    # metres of route planned per vehicle


# (w, l, h) mean sizes in metres, nuScenes order (width, length, height)
SIZES = {
    "vehicle.car": (1.95, 4.62, 1.73), "vehicle.truck": (2.51, 6.93, 2.84),
    "vehicle.bus.rigid": (2.94, 11.19, 3.47), "vehicle.bus.bendy": (2.92, 16.9, 3.37),
    "vehicle.construction": (2.82, 6.37, 3.19), "vehicle.trailer": (2.9, 12.29, 3.87),
    "vehicle.motorcycle": (0.77, 2.11, 1.47), "vehicle.bicycle": (0.61, 1.7, 1.29),
    "vehicle.emergency.police": (2.0, 5.05, 1.78), "vehicle.emergency.ambulance": (2.3, 6.3, 2.6),
    "human.pedestrian.adult": (0.67, 0.73, 1.77), "human.pedestrian.child": (0.52, 0.5, 1.28),
    "human.pedestrian.construction_worker": (0.72, 0.72, 1.78),
    "human.pedestrian.police_officer": (0.73, 0.72, 1.79),
    "human.pedestrian.personal_mobility": (0.62, 1.2, 1.65), "human.pedestrian.stroller": (0.62, 0.95, 1.15),
    "human.pedestrian.wheelchair": (0.72, 1.15, 1.3),
    "movable_object.barrier": (2.5, 0.5, 0.98), "movable_object.trafficcone": (0.41, 0.41, 1.07),
    "movable_object.debris": (0.6, 0.6, 0.35), "movable_object.pushable_pullable": (0.62, 0.78, 1.1),
    "static_object.bicycle_rack": (0.9, 4.5, 1.1), "animal": (0.36, 0.78, 0.6),
}

# moving-vehicle mix per city (shares of lane traffic; cyclists ride at the kerb)
TRAFFIC_MIX = {
    "boston": {"vehicle.car": 0.80, "vehicle.truck": 0.115, "vehicle.bus.rigid": 0.022, "vehicle.bus.bendy": 0.004,
               "vehicle.construction": 0.008, "vehicle.motorcycle": 0.012, "vehicle.trailer": 0.006,
               "vehicle.emergency.police": 0.006, "vehicle.emergency.ambulance": 0.003, "vehicle.bicycle": 0.024},
    "singapore": {"vehicle.car": 0.74, "vehicle.truck": 0.08, "vehicle.bus.rigid": 0.05, "vehicle.construction": 0.008,
                  "vehicle.motorcycle": 0.06, "vehicle.trailer": 0.004, "vehicle.emergency.police": 0.004,
                  "vehicle.emergency.ambulance": 0.002, "vehicle.bicycle": 0.012},
}
PARKED_MIX = {
    "boston": {"vehicle.car": 0.87, "vehicle.truck": 0.08, "vehicle.trailer": 0.025,
               "vehicle.emergency.police": 0.01, "vehicle.construction": 0.005, "vehicle.motorcycle": 0.01},
    "singapore": {"vehicle.car": 0.9, "vehicle.truck": 0.04, "vehicle.motorcycle": 0.05, "vehicle.trailer": 0.01},
}
PED_MIX = {
    "human.pedestrian.adult": 0.88, "human.pedestrian.child": 0.05, "human.pedestrian.personal_mobility": 0.015,
    "human.pedestrian.stroller": 0.02, "human.pedestrian.wheelchair": 0.01, "human.pedestrian.police_officer": 0.025,
}


@dataclass(frozen=True)
class CityTraffic:
    v0: float             # m/s desired speed of cars
    lane_gap: float       # m mean spacing of traffic along a lane at the start
    n_walkers: float      # mean pedestrians on sidewalks near the route
    cross_rate: float     # mean pedestrians per crossing near the route per scene
    park_occupancy: float
    p_construction: float
    barrier_rows: float   # mean rows of barriers near the route


TRAFFIC = {
    "boston": CityTraffic(v0=11.0, lane_gap=23.0, n_walkers=21.0, cross_rate=0.45, park_occupancy=0.5,
                          p_construction=0.6, barrier_rows=3.4),
    "singapore": CityTraffic(v0=10.0, lane_gap=25.0, n_walkers=17.0, cross_rate=0.35, park_occupancy=0.6,
                             p_construction=0.5, barrier_rows=3.0),
}

# ego turn preferences at intersections (turns are what make left/right commands)
EGO_TURN_W = {"left": 0.42, "right": 0.42, "straight": 0.16}
TRAFFIC_TURN_W = {"left": 0.2, "right": 0.2, "straight": 0.6}

# right of way in the intersections (TrafficSim._accel): two connectors conflict where a CONFLICT_BOX_M box
# (length, width: a large car's) centred on one overlaps one centred on the other (on parallel lanes 3.5 m apart
# they never do); longer or wider vehicles widen the zone. A vehicle gives way while a vehicle with priority
# would be in their conflict zone within YIELD_MARGIN_S of when it would be
CONFLICT_BOX_M = (5.2, 2.3)
CONFLICT_BOX_LONG_M = (12.5, 3.1)  # for any pair with a vehicle longer or wider than CONFLICT_BOX_M
YIELD_MARGIN_S = 1.0


@dataclass
class SceneSim:
    """One simulated scene. K keyframes, N annotated-object candidates, S simulation steps."""
    t: np.ndarray          # (S,) seconds since the first keyframe (negative during warm-up)
    ego_xy: np.ndarray     # (S, 2) global
    ego_yaw: np.ndarray    # (S,)
    ego_v: np.ndarray      # (S,)
    key_steps: np.ndarray  # (K,) indices into the S steps
    cat: list              # (N,) category names
    size: np.ndarray       # (N, 3) w, l, h
    xy: np.ndarray         # (K, N, 2) global box centres
    yaw: np.ndarray        # (K, N)
    speed: np.ndarray      # (K, N)
    present: np.ndarray    # (K, N) bool: the object exists at that keyframe
    role: np.ndarray       # (N,) 0 moving vehicle, 1 parked, 2 walker, 3 static, 4 cyclist
    events: dict           # for the scene description: turns, stops
    ego_route: tuple = ()  # the ego's planned route: lane indices into the city map, in order
    ego_stop_gap: np.ndarray | None = None  # (S,) the ego IDM's gap (m) from its front to the stop point it brakes for (a red light's stop line, an occupied crossing, a vehicle it gives way to), inf where none; set by `simulate_scene`


def _pick(rng: np.random.Generator, mix: dict, n: int) -> list:
    names = list(mix)
    p = np.array([mix[k] for k in names], float)
    return [names[i] for i in rng.choice(len(names), size=n, p=p / p.sum())]


def _sizes(rng: np.random.Generator, cats: list) -> np.ndarray:
    base = np.array([SIZES[c] for c in cats], float).reshape(-1, 3)
    return base * rng.uniform(0.9, 1.1, size=base.shape)


class _CityIndex:
    """Per-city lookup arrays (built once): lane sample points, walkway paths, crossings."""

    def __init__(self, cm: CityMap):
        self.cm = cm
        pts, ids = [], []
        for ln in cm.lanes:
            if ln.kind == "road":
                s, _, _ = polyline_frame(ln.pts)
                q = np.linspace(0, s[-1], max(2, int(s[-1] // 10) + 1))
                pts.append(np.stack([np.interp(q, s, ln.pts[:, 0]), np.interp(q, s, ln.pts[:, 1])], 1))
                ids.append(np.full(len(q), ln.idx))
        self.lane_pts = np.concatenate(pts)
        self.lane_ids = np.concatenate(ids)
        self.walk = [(w["path"], polyline_frame(w["path"])) for w in cm.walkways]
        self.walk_mid = np.array([w["path"][len(w["path"]) // 2] for w in cm.walkways])
        self.cross_mid = np.array([c["path"].mean(0) for c in cm.crossings])
        self.seg_mid = np.array([sg["centre"][len(sg["centre"]) // 2] for sg in cm.segments])
        # per lane: vertices, arc length, unwrapped heading, curve speed limit (2.5 m/s^2 lateral)
        self.lane_len = np.array([ln.length for ln in cm.lanes])
        self.lane_pts_, self.lane_s, self.lane_h, self.lane_vlim = [], [], [], []
        for ln in cm.lanes:
            s, tng, _ = polyline_frame(ln.pts)
            head = np.unwrap(np.arctan2(tng[:, 1], tng[:, 0]))
            ds = np.maximum(np.gradient(s), 1e-3) if len(s) > 1 else np.ones(1)
            kappa = np.abs(np.gradient(head)) / ds if len(s) > 1 else np.zeros(1)
            kappa = np.convolve(kappa, np.ones(3) / 3, mode="same")
            self.lane_pts_.append(ln.pts)
            self.lane_s.append(s)
            self.lane_h.append(head)
            self.lane_vlim.append(np.sqrt(2.5 / np.maximum(kappa, 1e-4)))
        self._conflicts(cm)

    def _conflicts(self, cm: CityMap) -> None:
        """Right-of-way tables of the intersection connectors (built once per city).

        Per lane (-1 for road lanes): `conn_id` its row in the connector tables, `conn_in` the road lane
        it leaves, `conn_node` / `conn_appr` that lane's intersection and light approach, `conn_rank`
        0 straight, 1 the kerb-side turn, 2 the turn across the oncoming traffic. Per ordered pair of
        connectors (a, b) of one intersection, in two tables (`[0]` for a CONFLICT_BOX_M box, `[1]` for a
        CONFLICT_BOX_LONG_M one): `zone0[t][a, b]`, `zone1[t][a, b]` the arc lengths along a between which
        the box centred on a's centre line overlaps one somewhere on b's (inf where never), and
        `pair_kind[t][a, b]`: 0 none, 1 crossing, 2 merging (the same outgoing lane), 3 diverging (the same
        incoming lane)."""
        n = len(cm.lanes)
        conns = [ln for ln in cm.lanes if ln.kind == "connector"]
        self.conn_id = np.full(n, -1, int)
        self.conn_in = np.full(n, -1, int)
        self.conn_node = np.zeros(n, int)
        self.conn_appr = np.zeros(n, int)
        self.conn_rank = np.zeros(n, int)
        kerb_turn = "right" if cm.cfg.drive_side == "right" else "left"
        by_node: dict = {}
        for c, ln in enumerate(conns):
            src = cm.lanes[ln.incoming[0]]
            self.conn_id[ln.idx], self.conn_in[ln.idx] = c, src.idx
            self.conn_node[ln.idx], self.conn_appr[ln.idx] = src.node_end, src.approach
            self.conn_rank[ln.idx] = 0 if ln.turn == "straight" else (1 if ln.turn == kerb_turn else 2)
            by_node.setdefault(src.node_end, []).append(c)
        C = len(conns)
        inc = np.array([ln.incoming[0] for ln in conns])
        out = np.array([ln.outgoing[0] for ln in conns])
        kind = np.where(inc[:, None] == inc[None, :], 3, np.where(out[:, None] == out[None, :], 2, 1)).astype(np.int8)
        dense = []
        for c, ln in enumerate(conns):  # every connector's centre line at 0.5 m, with its heading
            q = np.linspace(0.0, ln.length, max(2, int(np.ceil(ln.length / 0.5)) + 1))
            ls, pts = self.lane_s[ln.idx], ln.pts
            dense.append((np.full(len(q), c), q, np.stack([np.interp(q, ls, pts[:, 0]), np.interp(q, ls, pts[:, 1])], 1),
                          np.interp(q, ls, self.lane_h[ln.idx])))
        # one table per reference box: cars (CONFLICT_BOX_M) and long vehicles (CONFLICT_BOX_LONG_M)
        self.zone0, self.zone1, self.pair_kind = [], [], []
        for box in (CONFLICT_BOX_M, CONFLICT_BOX_LONG_M):
            half = np.array(box) / 2
            z0, z1 = np.full((C, C), np.inf), np.full((C, C), -np.inf)
            for cs in by_node.values():  # all pairs of an intersection's connectors at once
                cid, q, p, h = (np.concatenate([dense[c][f] for c in cs]) for f in range(4))
                u = np.stack([np.cos(h), np.sin(h)], 1)
                ia, ib = np.nonzero((np.linalg.norm(p[:, None] - p[None], axis=2) < 2 * np.hypot(*half))
                                    & (cid[:, None] != cid[None, :]))
                hit = _boxes_overlap(p[ib] - p[ia], u[ia], u[ib], half)
                ia, ib = ia[hit], ib[hit]
                np.minimum.at(z0, (cid[ia], cid[ib]), q[ia])
                np.maximum.at(z1, (cid[ia], cid[ib]), q[ia])
            self.zone0.append(z0)
            self.zone1.append(z1)
            self.pair_kind.append(np.where(np.isfinite(z0), kind, 0).astype(np.int8))


def _boxes_overlap(d: np.ndarray, cs1: np.ndarray, cs2: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Pairwise separating-axis test of equal boxes (half sizes (2,): along, across): centre offsets d (N, 2)
    from box 1 to box 2, headings as (cos, sin) cs1, cs2 (N, 2) -> (N,) bool."""
    c = np.abs(cs1[:, 0] * cs2[:, 0] + cs1[:, 1] * cs2[:, 1])  # |cos| of the relative heading
    sn = np.abs(cs1[:, 0] * cs2[:, 1] - cs1[:, 1] * cs2[:, 0])
    r_along = half[0] * (1 + c) + half[1] * sn  # both boxes' extents along either box's own axis
    r_across = half[1] * (1 + c) + half[0] * sn
    sep = np.zeros(len(d), bool)
    for u in (cs1, cs2):
        sep |= np.abs(d[:, 0] * u[:, 0] + d[:, 1] * u[:, 1]) > r_along
        sep |= np.abs(-d[:, 0] * u[:, 1] + d[:, 1] * u[:, 0]) > r_across
    return ~sep


_INDEX: dict = {}


def city_index(cm: CityMap) -> _CityIndex:
    key = cm.cfg.location
    if key not in _INDEX or _INDEX[key].cm is not cm:
        _INDEX[key] = _CityIndex(cm)
    return _INDEX[key]


def _route(cm: CityMap, lane0: int, rng: np.random.Generator, min_len: float, turn_w: dict) -> list:
    route, total, cur = [lane0], cm.lanes[lane0].length, lane0
    while total < min_len:
        outs = cm.lanes[cur].outgoing
        if not outs:
            break
        w = np.array([turn_w[cm.lanes[c].turn] for c in outs])
        conn = outs[int(rng.choice(len(outs), p=w / w.sum()))]
        nxt = cm.lanes[conn].outgoing[0]
        route += [conn, nxt]
        total += cm.lanes[conn].length + cm.lanes[nxt].length
        cur = nxt
    return route


def _dist_to(points: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Min distance of each of points (P,2) to any of ref (R,2)."""
    d = np.linalg.norm(points[:, None, :] - ref[None, :, :], axis=2)  # (P, R)
    return d.min(1)


def _route_arrays(cm: CityMap, idx: _CityIndex, routes: list) -> tuple:
    """The vehicles' routes as arrays: per vehicle its lanes, their start arc lengths and lengths, the
    route's total length (n, Kmax); stop points (lights and crossings, (n, 2 Kmax)); the concatenated
    polylines (x, y, arc length offset by m * GAP, heading, curve speed limit)."""
    n_mov = len(routes)
    Kmax = max(len(r) for r in routes) + 2
    r_lanes = np.full((n_mov, Kmax), -1, int)
    r_start = np.full((n_mov, Kmax), np.inf)
    r_len = np.zeros((n_mov, Kmax))
    r_total = np.zeros(n_mov)
    P = 2 * Kmax
    st_s = np.full((n_mov, P), np.inf)  # route arc length of the stop point (front bumper)
    st_kind = np.zeros((n_mov, P), int)  # 0 light, 1 crossing
    st_a = np.zeros((n_mov, P), int)     # node | crossing
    st_b = np.zeros((n_mov, P), int)     # approach
    all_x, all_y, all_s, all_h, all_vlim = [], [], [], [], []
    for m, r in enumerate(routes):
        lens = idx.lane_len[r]
        starts = np.concatenate([[0.0], np.cumsum(lens)[:-1]])
        r_lanes[m, :len(r)] = r
        r_start[m, :len(r)] = starts
        r_len[m, :len(r)] = lens
        r_total[m] = starts[-1] + lens[-1]
        hs, h_prev = [], None
        for j, li in enumerate(r):
            h = idx.lane_h[li] if j == 0 else idx.lane_h[li][1:]
            if h_prev is not None:
                h = h + 2 * np.pi * np.round((h_prev - h[0]) / (2 * np.pi))
            hs.append(h)
            h_prev = h[-1]
        all_x.append(np.concatenate([idx.lane_pts_[r[0]][:, 0]] + [idx.lane_pts_[i][1:, 0] for i in r[1:]]))
        all_y.append(np.concatenate([idx.lane_pts_[r[0]][:, 1]] + [idx.lane_pts_[i][1:, 1] for i in r[1:]]))
        all_s.append(np.concatenate([idx.lane_s[r[0]]] + [idx.lane_s[i][1:] + st for i, st in zip(r[1:], starts[1:])])
                     + m * GAP)
        all_h.append(np.concatenate(hs))
        all_vlim.append(np.concatenate([idx.lane_vlim[r[0]]] + [idx.lane_vlim[i][1:] for i in r[1:]]))
        p = 0
        for j, li in enumerate(r):
            ln = cm.lanes[li]
            if ln.kind != "road":
                continue
            if j + 1 < len(r):  # stop line at the lane's end
                st_s[m, p], st_kind[m, p], st_a[m, p], st_b[m, p] = starts[j] + lens[j] - 5.5, 0, ln.node_end, ln.approach
                p += 1
                st_s[m, p], st_kind[m, p], st_a[m, p] = starts[j] + lens[j] - 5.5, 1, ln.cross_end
                p += 1
            if j > 0:  # the crossing just after the intersection
                st_s[m, p], st_kind[m, p], st_a[m, p] = starts[j] + 0.5, 1, ln.cross_start
                p += 1
    ax, ay, as_, ah, avl = map(np.concatenate, (all_x, all_y, all_s, all_h, all_vlim))
    st_node = np.where(st_kind == 0, st_a, 0)
    return (Kmax, r_lanes, r_start, r_len, r_total, st_s, st_kind, st_a, st_b, st_node, ax, ay, as_, ah, avl)


class TrafficSim:
    """One scene's world, step by step: `TrafficSim(cm, rng, cfg)` draws the scene (the ego's route,
    traffic, parked vehicles, pedestrians, static objects: every random number, in the batch
    simulator's order), then each `step()` advances the vehicles' IDM by `cfg.dt`; after all
    `n_steps`, `scene()` is the `SceneSim` (what `simulate_scene` returns).

    Vehicle 0 is the ego. `step()` alone simulates it as an IDM driver like the others (the batch
    world; in closed loop, the log a non-reactive run replays). `step(ego=...)` puts vehicle 0 where
    a driven ego is (its arc length along its route and speed, when it is near its route) and
    makes the others react to it: their leader search sees it in their lane, and any vehicle with
    the ego's box in its path corridor ahead follows it. Pedestrians and static objects do not
    depend on the vehicles: `objects_at(t)` gives them at any time."""

    def __init__(self, cm: CityMap, rng: np.random.Generator, cfg: SimConfig = SimConfig()):
        self.cm, self.cfg = cm, cfg
        city = cm.cfg.city
        tr = TRAFFIC[city]
        idx = city_index(cm)
        kerb = -1.0 if cm.cfg.drive_side == "right" else 1.0  # kerb side as a sign of the left normal
        n_steps = int(round((cfg.warmup + cfg.duration) / cfg.dt))
        warm = int(round(cfg.warmup / cfg.dt))
        K = int(round(cfg.duration / cfg.dt)) // cfg.key_every
        key_steps = warm + cfg.key_every * np.arange(K)
        t = (np.arange(n_steps) - warm) * cfg.dt
        self.n_steps, self.warm, self.K, self.key_steps, self.t = n_steps, warm, K, key_steps, t

        # ---- the ego: a random start on a road lane, a route that turns a lot ----
        long_lanes = [i for i in idx.cm.road_lanes if cm.lanes[i].length > 40]
        inner = [i for i in long_lanes if cm.lanes[i].k == 0]
        # half the scenes start in an innermost lane (the one that may turn across the traffic)
        lane0 = int(rng.choice(inner if rng.random() < 0.5 else long_lanes))
        L_0 = cm.lanes[lane0].length
        s0_ego = float(rng.uniform(max(5.0, L_0 - 75.0), L_0 - 15.0))  # an intersection comes soon
        routes = [_route(cm, lane0, rng, cfg.route_len + s0_ego, EGO_TURN_W)]
        s0 = [s0_ego]
        cats = ["ego"]
        ego_route_pts = np.concatenate([cm.lanes[i].pts for i in routes[0]])[::3]
        # the part of the route the ego can reach in the scene (for where traffic goes)
        reach = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ego_route_pts, axis=0), axis=1))])
        ego_route_pts = ego_route_pts[reach <= s0_ego + 320.0]

        # ---- traffic on lanes near the route ----
        near_lane = np.unique(idx.lane_ids[_dist_to(idx.lane_pts, ego_route_pts) < cfg.spawn_radius])
        for li in near_lane:
            L = cm.lanes[li].length
            pos = 4.0 + np.cumsum(rng.exponential(tr.lane_gap, size=int(L // 8) + 2) + 9.0)
            pos = pos[pos < L - 6.0]
            if li == lane0:
                pos = pos[np.abs(pos - s0_ego) > 14.0]
            for p in pos:
                routes.append(_route(cm, int(li), rng, cfg.route_len + p, TRAFFIC_TURN_W))
                s0.append(float(p))
        n_mov = len(routes)
        cats += _pick(rng, TRAFFIC_MIX[city], n_mov - 1)
        # ego: nuScenes' Renault Zoe as the world draws it (w, l, h; 4.08 m, the generator's bytes depend on it).
        # Deliberately not vlp.core.contracts' EGO_LENGTH_M (4.084 m, the evaluation footprint): a world body, not a metric.
        size = np.concatenate([[[1.85, 4.08, 1.56]], _sizes(rng, cats[1:])])
        is_cyc = np.array([c == "vehicle.bicycle" for c in cats])
        v0 = tr.v0 * rng.uniform(0.8, 1.15, n_mov)
        v0[0] = tr.v0 * rng.uniform(0.9, 1.2)
        for i, c in enumerate(cats):
            if c in ("vehicle.truck", "vehicle.trailer"):
                v0[i] *= 0.85
            elif c.startswith("vehicle.bus") or c == "vehicle.construction":
                v0[i] *= 0.7
            elif c == "vehicle.bicycle":
                v0[i] = rng.uniform(3.5, 5.5)
            elif c == "vehicle.motorcycle":
                v0[i] *= 1.1
        T_gap = rng.uniform(1.0, 1.6, n_mov)
        a_max = np.where(is_cyc, 1.0, rng.uniform(1.3, 2.0, n_mov))
        length = size[:, 1]

        # ---- route arrays: concatenated polylines, lanes, stop points ----
        (Kmax, r_lanes, r_start, r_len, r_total, st_s, st_kind, st_a, st_b, st_node,
         ax, ay, as_, ah, avl) = _route_arrays(cm, idx, routes)

        # ---- pedestrians crossing: start times, speeds (occupancy of crossings per step) ----
        near_cross = np.nonzero(_dist_to(idx.cross_mid, ego_route_pts) < cfg.near_radius + 20)[0]
        n_cp = rng.poisson(tr.cross_rate, size=len(near_cross))
        cp_cross = np.repeat(near_cross, n_cp)
        cp_t0 = rng.uniform(-cfg.warmup - 30.0, cfg.duration, len(cp_cross))
        # pedestrians step out when the road they cross gets red (plus a second), like a walk signal
        if len(cp_cross):
            nd = np.array([cm.segments[cm.crossings[c]["segment"]]["nodes"][cm.crossings[c]["end"]] for c in cp_cross])
            appr = np.array([cm.nodes[n]["approaches"].index((cm.crossings[c]["segment"], cm.crossings[c]["end"]))
                             for n, c in zip(nd, cp_cross)])
            cyc = 2 * (cm.GREEN + cm.CLEAR)
            red_on = (appr % 2) * (cm.GREEN + cm.CLEAR) + cm.GREEN
            cp_t0 = cp_t0 + np.mod(red_on - (cp_t0 + cm.node_offset[nd]), cyc) + 1.0 + rng.exponential(1.0, len(cp_cross))
        cp_v = rng.uniform(1.1, 1.6, len(cp_cross))
        cp_dir = rng.integers(0, 2, len(cp_cross))
        cp_w = np.array([cm.crossings[c]["width"] for c in cp_cross])
        sw = cm.cfg.sidewalk_w
        u_all = _cross_u(t, cp_t0, cp_v, cp_w)  # (S, C)
        on_road = (u_all > sw / 2 - 1.0) & (u_all < cp_w[None, :] - sw / 2 + 1.0)
        n_cross = len(cm.crossings)
        occ = np.zeros((n_steps, n_cross + 1), bool)
        if len(cp_cross):
            rows = np.nonzero(on_road)
            occ[rows[0], cp_cross[rows[1]]] = True

        # ---- IDM state over all vehicles ----
        self.s = np.array(s0, float)
        self.v = v0 * rng.uniform(0.3, 0.9, n_mov)
        self.S_rec = np.zeros((n_steps, n_mov))
        self.V_rec = np.zeros((n_steps, n_mov))
        self.k = 0  # the next step
        self.n_mov, self.routes, self.cats, self.size, self.is_cyc = n_mov, routes, cats, size, is_cyc
        self.v0, self.T_gap, self.a_max, self.length, self.kerb = v0, T_gap, a_max, length, kerb
        self.Kmax, self.r_lanes, self.r_start, self.r_len, self.r_total = Kmax, r_lanes, r_start, r_len, r_total
        self.st_s, self.st_kind, self.st_a, self.st_b, self.st_node = st_s, st_kind, st_a, st_b, st_node
        self.ax, self.ay, self.as_, self.ah, self.avl = ax, ay, as_, ah, avl
        self.occ, self.n_cross = occ, n_cross
        self.is_conn = np.array([ln.kind == "connector" for ln in cm.lanes])
        self.idx = idx
        # right of way: the connector each vehicle is committed to (-1: none) and the step it committed
        self.commit_conn = np.full(n_mov, -1, int)
        self.commit_k = np.full(n_mov, -1, int)
        self.ego_route_pts = ego_route_pts
        tk = t[key_steps]

        # ---- the other objects: groups in the order of the SceneSim's columns after the vehicles ----
        self._groups = []  # (cat list, sizes (n, 3), role (n,), f(times (T,)) -> xy (T,n,2), yaw (T,n), speed (T,n))

        def add_static(cat_list, xy, yaw, role, sizes=None):
            n = len(cat_list)
            if n == 0:
                return
            xy, yaw = np.asarray(xy, float), np.asarray(yaw, float)

            def at(tt, xy=xy, yaw=yaw, n=n):
                T = len(tt)
                return (np.broadcast_to(xy[None], (T, n, 2)).copy(), np.broadcast_to(yaw[None], (T, n)).copy(),
                        np.zeros((T, n)))
            self._groups.append((list(cat_list), _sizes(rng, cat_list) if sizes is None else sizes, np.full(n, role), at))

        # parked vehicles: kerbside strips (Boston) and carparks (Singapore)
        spots = [cm.parking_spots[:, :3]] + [cp["spots"][:, :3] for cp in cm.carparks]
        spots = np.concatenate(spots) if len(spots) else np.zeros((0, 3))
        if len(spots):
            near = _dist_to(spots[:, :2], ego_route_pts) < cfg.near_radius
            take = near & (rng.random(len(spots)) < tr.park_occupancy)
            sp = spots[take]
            pc = _pick(rng, PARKED_MIX[city], len(sp))
            sz = _sizes(rng, pc)
            jitter = rng.normal(0, 0.15, (len(sp), 2))
            # long vehicles take a double spot: keep them, drop a neighbour implicitly by spacing
            add_static(pc, sp[:, :2] + jitter, sp[:, 2] + rng.normal(0, 0.03, len(sp)), 1, sz)

        # walkers on sidewalks
        near_w = np.nonzero(_dist_to(idx.walk_mid, ego_route_pts) < cfg.near_radius)[0]
        n_w = rng.poisson(tr.n_walkers) if len(near_w) else 0
        if n_w:
            wk = rng.choice(near_w, n_w)
            wc = _pick(rng, PED_MIX, n_w)
            vw = np.where(rng.random(n_w) < 0.25, 0.0, rng.uniform(1.0, 1.7, n_w))
            d_w = rng.choice([-1.0, 1.0], n_w)
            lat = rng.uniform(-0.7, 0.7, n_w) * (sw / 2.5)
            u0 = [rng.uniform(0, idx.walk[w][1][0][-1]) for w in wk]

            def walkers_at(tt, wk=wk, vw=vw, d_w=d_w, lat=lat, u0=u0):
                T = len(tt)
                wxy = np.zeros((T, n_w, 2))
                wyaw = np.zeros((T, n_w))
                wsp = np.zeros((T, n_w))
                for i, w in enumerate(wk):
                    path, (ps, pt, pn) = idx.walk[w]
                    Lw = ps[-1]
                    u = u0[i] + d_w[i] * vw[i] * tt
                    period = 2 * Lw
                    uu = np.mod(u, period)
                    back = uu > Lw
                    su = np.where(back, period - uu, uu)
                    x = np.interp(su, ps, path[:, 0]) + lat[i] * np.interp(su, ps, pn[:, 0])
                    y = np.interp(su, ps, path[:, 1]) + lat[i] * np.interp(su, ps, pn[:, 1])
                    h = np.arctan2(np.interp(su, ps, pt[:, 1]), np.interp(su, ps, pt[:, 0]))
                    moving_fwd = (d_w[i] > 0) != back
                    h = np.where(moving_fwd, h, h + np.pi) if vw[i] > 0 else np.full(T, h[0] + (np.pi if d_w[i] < 0 else 0))
                    wxy[:, i] = np.stack([x, y], 1)
                    wyaw[:, i], wsp[:, i] = h, vw[i]
                return wxy, wyaw, wsp
            self._groups.append((wc, _sizes(rng, wc), np.full(n_w, 2), walkers_at))

        # walkers on crossings (they wait at the kerb, cross, then stand on the far side)
        n_c = len(cp_cross)
        if n_c:
            a = np.array([cm.crossings[c]["path"][0] for c in cp_cross])
            b = np.array([cm.crossings[c]["path"][1] for c in cp_cross])
            a2 = np.where(cp_dir[:, None] == 0, a, b)
            b2 = np.where(cp_dir[:, None] == 0, b, a)
            hd = np.arctan2(b2[:, 1] - a2[:, 1], b2[:, 0] - a2[:, 0])

            def crossers_at(tt):
                u = _cross_u(tt, cp_t0, cp_v, cp_w)  # (T, C)
                f = (u / cp_w[None, :])[..., None]
                cxy = a2[None] + f * (b2 - a2)[None]
                walking = (u > 0) & (u < cp_w[None, :])
                return cxy, np.broadcast_to(hd, (len(tt), n_c)).copy(), np.where(walking, cp_v[None, :], 0.0)
            cc = _pick(rng, PED_MIX, n_c)
            self._groups.append((cc, _sizes(rng, cc), np.full(n_c, 2), crossers_at))

        # static objects near the route: construction zones, barrier rows, racks, debris
        near_seg = np.nonzero(_dist_to(idx.seg_mid, ego_route_pts) < cfg.near_radius)[0]

        def along(si, a_s, b_s, o, step):
            c = cm.segments[si]["centre"]
            cs, ct, cn = polyline_frame(c)
            q = np.arange(a_s, min(b_s, cs[-1] - 6), step)
            x = np.interp(q, cs, c[:, 0]) + o * np.interp(q, cs, cn[:, 0])
            y = np.interp(q, cs, c[:, 1]) + o * np.interp(q, cs, cn[:, 1])
            h = np.arctan2(np.interp(q, cs, ct[:, 1]), np.interp(q, cs, ct[:, 0]))
            return np.stack([x, y], 1), h

        if len(near_seg):
            if rng.random() < tr.p_construction:
                si = int(rng.choice(near_seg))
                sg = cm.segments[si]
                sgn = rng.choice([-1.0, 1.0])
                a_s = rng.uniform(8, max(9, sg["length"] - 35))
                kind = "movable_object.trafficcone" if rng.random() < 0.55 else "movable_object.barrier"
                xy, h = along(si, a_s, a_s + rng.uniform(15, 30), sgn * (sg["hw"] - 0.4), 3.0 if kind.endswith("cone") else 2.6)
                add_static([kind] * len(xy), xy, h + (np.pi / 2 if kind.endswith("barrier") else 0), 3)
                if rng.random() < 0.5 and len(xy):
                    xy2, h2 = along(si, a_s + 4, a_s + 5, sgn * (sg["hw"] + 1.6), 5.0)
                    add_static(["vehicle.construction"] * len(xy2), xy2, h2, 1)
                nwk = int(rng.integers(1, 4))
                xy3, h3 = along(si, a_s, a_s + 15, sgn * (sg["hw"] + 0.9), 15.0 / nwk)
                add_static(["human.pedestrian.construction_worker"] * len(xy3), xy3 + rng.normal(0, 0.5, xy3.shape),
                           rng.uniform(-np.pi, np.pi, len(xy3)), 3)
            for _ in range(rng.poisson(tr.barrier_rows)):
                si = int(rng.choice(near_seg))
                sg = cm.segments[si]
                sgn = rng.choice([-1.0, 1.0])
                a_s = rng.uniform(6, max(7, sg["length"] - 30))
                xy, h = along(si, a_s, a_s + 2.6 * rng.integers(4, 12), sgn * (sg["hw"] + 0.35), 2.6)
                add_static(["movable_object.barrier"] * len(xy), xy, h + np.pi / 2, 3)
            for _ in range(rng.poisson(1.3)):  # small groups of cones at the kerb
                si = int(rng.choice(near_seg))
                sg = cm.segments[si]
                sgn = rng.choice([-1.0, 1.0])
                a_s = rng.uniform(6, max(7, sg["length"] - 20))
                xy, h = along(si, a_s, a_s + 1.5 * rng.integers(2, 7), sgn * (sg["hw"] - 0.3), 1.5)
                add_static(["movable_object.trafficcone"] * len(xy), xy, h, 3)
            if rng.random() < 0.35:
                si = int(rng.choice(near_seg))
                sg = cm.segments[si]
                sgn = rng.choice([-1.0, 1.0])
                a_s = rng.uniform(6, max(7, sg["length"] - 12))
                xy, h = along(si, a_s, a_s + 1, sgn * (sg["hw"] + sw - 0.6), 5.0)
                add_static(["static_object.bicycle_rack"] * len(xy), xy, h, 3)
                if len(xy):
                    nb = int(rng.integers(1, 5))
                    xb, hb = along(si, a_s - 1.6, a_s + 1.6, sgn * (sg["hw"] + sw - 0.6), 3.2 / nb)
                    add_static(["vehicle.bicycle"] * len(xb), xb, hb + np.pi / 2, 1)
            for cat, p, n_max in (("movable_object.pushable_pullable", 0.3, 3), ("movable_object.debris", 0.12, 2),
                                  ("animal", 0.06, 1)):
                if rng.random() < p:
                    n = int(rng.integers(1, n_max + 1))
                    si = rng.choice(near_seg, n)
                    xy = np.zeros((n, 2))
                    hh = np.zeros(n)
                    for i, sj in enumerate(si):
                        sg = cm.segments[sj]
                        o = rng.choice([-1.0, 1.0]) * (sg["hw"] + (0.3 if cat.endswith("debris") else sw / 2))
                        a_s = rng.uniform(6, max(7, sg["length"] - 7))
                        q, h = along(int(sj), a_s, a_s + 1, o, 5.0)
                        if len(q):
                            xy[i], hh[i] = q[0], h[0]
                    add_static([cat] * n, xy, hh + rng.uniform(-0.5, 0.5, n), 3)

        # the SceneSim's object columns: the vehicles but the ego, then each group
        self.cat = list(cats[1:]) + [c for g in self._groups for c in g[0]]
        self.obj_size = np.concatenate([size[1:]] + [g[1] for g in self._groups])
        self.obj_role = np.concatenate([np.where(is_cyc[1:], 4, 0)] + [g[2] for g in self._groups])
        self._tk = tk
        self._spawn_check()

    @classmethod
    def hand_built(cls, cm: CityMap, routes: list, s0, v, cfg: SimConfig = SimConfig(), t0: float = 0.0,
                   v0: float | None = None) -> "TrafficSim":
        """A world of only the given vehicles (hand-built cases): `routes` (lists of lane indices, road lane,
        connector, road lane, ...), start arc lengths `s0` and speeds `v` (n,); cars of 4.6 x 1.9 m with the
        desired speed `v0` (default the city's), a time gap of 1.3 s and a_max 1.6 m/s^2; no pedestrians and
        no objects; the lights at time t0 + t (t from -cfg.warmup). Vehicle 0 is the 'ego' as in any scene."""
        self = cls.__new__(cls)
        self.cm, self.cfg = cm, cfg
        idx = city_index(cm)
        n_steps = int(round((cfg.warmup + cfg.duration) / cfg.dt))
        warm = int(round(cfg.warmup / cfg.dt))
        K = int(round(cfg.duration / cfg.dt)) // cfg.key_every
        self.n_steps, self.warm, self.K = n_steps, warm, K
        self.key_steps = warm + cfg.key_every * np.arange(K)
        self.t = (np.arange(n_steps) - warm) * cfg.dt + t0
        n = len(routes)
        (self.Kmax, self.r_lanes, self.r_start, self.r_len, self.r_total, self.st_s, self.st_kind, self.st_a, self.st_b,
         self.st_node, self.ax, self.ay, self.as_, self.ah, self.avl) = _route_arrays(cm, idx, [list(r) for r in routes])
        self.s, self.v = np.array(s0, float), np.array(v, float)
        self.S_rec, self.V_rec, self.k = np.zeros((n_steps, n)), np.zeros((n_steps, n)), 0
        self.n_mov, self.routes, self.cats = n, [list(r) for r in routes], ["ego"] + ["vehicle.car"] * (n - 1)
        self.size = np.tile([[1.9, 4.6, 1.7]], (n, 1))
        self.is_cyc = np.zeros(n, bool)
        self.v0 = np.full(n, TRAFFIC[cm.cfg.city].v0 if v0 is None else v0)
        self.T_gap, self.a_max, self.length = np.full(n, 1.3), np.full(n, 1.6), self.size[:, 1].copy()
        self.kerb = -1.0 if cm.cfg.drive_side == "right" else 1.0
        self.n_cross = len(cm.crossings)
        self.occ = np.zeros((n_steps, self.n_cross + 1), bool)
        self.is_conn = np.array([ln.kind == "connector" for ln in cm.lanes])
        self.idx = idx
        self.commit_conn, self.commit_k = np.full(n, -1, int), np.full(n, -1, int)
        self.ego_route_pts = np.concatenate([cm.lanes[i].pts for i in routes[0]])
        self._groups, self._tk = [], self.t[self.key_steps]
        self.cat, self.obj_size, self.obj_role = self.cats[1:], self.size[1:], np.zeros(n - 1, int)
        self._spawn_check()
        return self

    # ------------------------------------------------------------------ the vehicles
    def _accel(self, s: np.ndarray, v: np.ndarray, k: int, ego: dict | None = None):
        """IDM accelerations of all vehicles at step k for arc lengths s and speeds v (nothing is
        changed); -> (acc, active, aux of vehicle 0: its leader gap and speed, stop-point gap, speed cap)."""
        cm, cfg = self.cm, self.cfg
        n_mov, Kmax, length = self.n_mov, self.Kmax, self.length
        r_lanes, r_start, r_len, r_total = self.r_lanes, self.r_start, self.r_len, self.r_total
        ar = np.arange(n_mov)
        b_cmf = 2.5
        s_min = 2.0
        active = s < r_total - 0.5
        j = (s[:, None] >= r_start).sum(1) - 1
        j = np.clip(j, 0, Kmax - 3)
        lane = np.where(active, r_lanes[ar, j], -2)
        if ego is not None and not ego["on_route"]:
            lane[0] = -4  # off its route: nobody's lane leader (the corridor check still sees it)
        s_in = s - r_start[ar, j]
        L0 = r_len[ar, j]
        lane1, lane2, L1 = r_lanes[ar, j + 1], r_lanes[ar, j + 2], r_len[ar, j + 1]
        g = np.where((lane[None, :] == lane[:, None]) & (s_in[None, :] > s_in[:, None]), s_in[None, :] - s_in[:, None], np.inf)
        g = np.minimum(g, np.where(lane[None, :] == lane1[:, None], (L0 - s_in)[:, None] + s_in[None, :], np.inf))
        g = np.minimum(g, np.where(lane[None, :] == lane2[:, None], (L0 - s_in + L1)[:, None] + s_in[None, :], np.inf))
        on_conn = self.is_conn[np.maximum(lane, 0)] & (lane >= 0)
        # right of way: the connector each vehicle is on (or has just left, its rear still on it) or heads for
        # next, where it starts along the route, and against each other vehicle's connector: the kind of
        # conflict and its zone for i's body centre along i's connector (arc lengths): the car table, or the
        # long one where either vehicle is larger, widened beyond its box
        idx = self.idx
        lane_p = r_lanes[ar, np.maximum(j - 1, 0)]
        tail = active & ~on_conn & (j > 0) & (lane >= 0) & self.is_conn[np.maximum(lane_p, 0)] & (s_in < length / 2)
        ahead = active & (lane >= 0) & (lane1 >= 0) & self.is_conn[np.maximum(lane1, 0)]
        nc = np.where(on_conn, lane, np.where(tail, lane_p, np.where(ahead, lane1, -1)))
        c0 = np.where(on_conn, r_start[ar, j], np.where(tail, r_start[ar, np.maximum(j - 1, 0)],
                                                        r_start[ar, np.minimum(j + 1, Kmax - 1)]))
        c0 = np.where(nc >= 0, c0, 0.0)
        cc = np.maximum(np.where(nc >= 0, idx.conn_id[np.maximum(nc, 0)], -1), 0)
        has = (nc >= 0)[:, None] & (nc >= 0)[None, :] & ~np.eye(n_mov, dtype=bool)
        big = (length > CONFLICT_BOX_M[0]) | (self.size[:, 0] > CONFLICT_BOX_M[1])
        pair, lng = (cc[:, None], cc[None, :]), big[:, None] | big[None, :]
        kind = np.where(has, np.where(lng, idx.pair_kind[1][pair], idx.pair_kind[0][pair]), 0)  # (n, n)
        ext = np.maximum(length - CONFLICT_BOX_LONG_M[0], 0) / 2 + np.maximum(self.size[:, 0] - CONFLICT_BOX_LONG_M[1], 0) / 2
        e = ext[:, None] + ext[None, :]
        z0 = np.where(lng, idx.zone0[1][pair], idx.zone0[0][pair]) - e  # (n, n)
        z1 = np.where(lng, idx.zone1[1][pair], idx.zone1[0][pair]) + e
        g_lane = np.where(np.eye(n_mov, dtype=bool), np.inf, g)
        first = (g_lane - (length[:, None] + length[None, :]) / 2).min(1)  # bumper gap to the lane leader
        committed, commit = self._commitment(s, v, k, nc, c0, first)
        # merges: vehicles heading for the same road lane from different lanes (e.g. a left turn and
        # the opposite right turn) queue by their distance to where the paths join; the leader must
        # already be on its connector: one still waiting at its own (red) light leads nobody, else
        # the ego would wait at a green light for a bus stopped at the cross street's red one. Two
        # committed vehicles take turns by the right of way instead (`_give_way`)
        ml = np.where(on_conn, lane1, r_lanes[ar, np.minimum(j + 2, Kmax - 1)])
        dm = np.where(on_conn, L0 - s_in, L0 - s_in + L1)
        ml = np.where(active & (dm < 40.0), ml, -3 - ar)
        merge = (ml[None, :] == ml[:, None]) & (lane[None, :] != lane[:, None]) & (dm[None, :] < dm[:, None])
        merge &= on_conn[None, :]  # a merge leader is already in the intersection (one waiting at its own light is not)
        merge &= ~(committed[:, None] & committed[None, :])
        g = np.minimum(g, np.where(merge, dm[:, None] - dm[None, :], np.inf))
        # diverging: a vehicle that took another connector from the same lane leads until it is clear of the fork
        p_rel = s - c0  # body centre relative to the connector's start
        div = (kind == 3) & on_conn[None, :] & (p_rel[None, :] > p_rel[:, None]) & (p_rel[None, :] < z1.T)
        g = np.minimum(g, np.where(div, p_rel[None, :] - p_rel[:, None], np.inf))
        g[np.eye(n_mov, dtype=bool)] = np.inf
        gap = g - (length[:, None] + length[None, :]) / 2
        lead = np.argmin(gap, axis=1)
        gap_l = gap[ar, lead]
        dv = v - v[lead]
        gap_y, give = self._give_way(s, v, k, nc, c0, kind, z0, z1, committed, commit[1], first,
                                     np.where(np.isfinite(gap_l), lead, -1), gap_l)
        if ego is not None:  # any vehicle with the driven ego's box in its path corridor ahead follows it
            X, Y, H = self.vehicle_poses(s)
            rx, ry = ego["xy"][0] - X, ego["xy"][1] - Y
            lon = rx * np.cos(H) + ry * np.sin(H)
            lat = -rx * np.sin(H) + ry * np.cos(H)
            dh = ego["yaw"] - H
            half_l = length[0] / 2 * np.abs(np.cos(dh)) + self.size[0, 0] / 2 * np.abs(np.sin(dh))
            half_w = length[0] / 2 * np.abs(np.sin(dh)) + self.size[0, 0] / 2 * np.abs(np.cos(dh))
            gc = np.where((lon > 0) & (lon < 40.0) & (np.abs(lat) < self.size[:, 0] / 2 + half_w + 0.4),
                          lon - length / 2 - half_l, np.inf)
            gc[0] = np.inf
            gc[give[0]] = np.inf  # but not one the ego gives way to (the ego is outside their conflict zone)
            use = gc < gap_l
            gap_l = np.where(use, gc, gap_l)
            dv = np.where(use, v - ego["v"] * np.cos(dh), dv)
        # stop points: red lights and occupied crossings ahead that can still be stopped for
        st_kind = self.st_kind
        red = cm.light_red(self.st_node, self.st_b, float(self.t[k])) & (st_kind == 0)
        busy = (st_kind == 1) & self.occ[k, np.where(st_kind == 1, self.st_a, self.n_cross)]
        dist = self.st_s - (s + length / 2)[:, None]
        can = (v[:, None] ** 2 <= 2 * 5.0 * np.maximum(dist, 0) + 0.5) & (dist > -0.5)
        dist = np.where((red | busy) & can, dist, np.inf)
        gap_o = dist.min(1)
        gap_o = np.minimum(gap_o, gap_y)
        # curve speed limit ahead (braking at b_cmf to the lowest limit within 30 m)
        q = (s + ar * GAP)[:, None] + _LOOK[None, :]
        vl = np.interp(q, self.as_, self.avl)
        vcap = np.sqrt(vl**2 + 2 * b_cmf * _LOOK[None, :]).min(1)
        v0e = np.minimum(self.v0, vcap)
        a_max, T_gap = self.a_max, self.T_gap
        sab = 2 * np.sqrt(a_max * b_cmf)
        free = 1 - (v / np.maximum(v0e, 0.5)) ** 4
        sl = s_min + np.maximum(0, v * T_gap + v * dv / sab)
        so = 0.5 + np.maximum(0, v * 0.8 + v * v / sab)
        acc_l = a_max * (free - np.where(np.isfinite(gap_l), (sl / np.maximum(gap_l, 0.1)) ** 2, 0))
        acc_o = a_max * (free - np.where(np.isfinite(gap_o), (so / np.maximum(gap_o, 0.05)) ** 2, 0))
        acc = np.clip(np.minimum(acc_l, acc_o), -9.0, a_max)
        aux = {"gap_lead": float(gap_l[0]), "v_lead": float(v[0] - dv[0]), "gap_stop": float(gap_o[0]),
               "v_cap": float(v0e[0]), "acc": float(acc[0]), "give_way": bool(np.isfinite(gap_y[0]))}
        return acc, active, aux, commit

    def _commitment(self, s, v, k, nc, c0, first):
        """-> (committed (n,) bool, the commitments after this step: (connector (n,), step (n,))). A vehicle
        is committed to its connector once its front is 0.5 m past the stop line, or once it can no longer
        stop there (5 m/s^2, the red-light rule) with no leader before the line; the step it committed
        orders the committed ones (`_give_way`)."""
        d_stop = c0 - STOP_LINE_M - (s + self.length / 2)
        committed = (nc >= 0) & ((d_stop < -0.5) | ((v**2 > 2 * 5.0 * np.maximum(d_stop, 0) + 0.5) & (first > d_stop)))
        ck = np.where(committed, np.where(committed & (self.commit_conn == nc), self.commit_k, k), -1)
        return committed, (np.where(committed, nc, -1), ck)

    def _give_way(self, s, v, k, nc, c0, kind, z0, z1, committed, ck, first, lead, gap_lead):
        """Right of way in the intersections: -> (the stop-point gap of each vehicle that gives way (n,), inf
        for the others; give (n, n): i gives way to j).

        Each vehicle on or heading for a connector gives way to another whose connector's path crosses or
        merges into its own (`_CityIndex._conflicts`: zones z0, z1 (n, n) along i's connector) when that one
        has priority and would be in their conflict zone within YIELD_MARGIN_S of the time it would be there
        (gap acceptance: the other's earliest arrival, accelerating, against its own exit; the other's exit
        at its present speed). Priority: committed (`_commitment`) before uncommitted; among the committed,
        the one in the zone, then the earlier commitment; among the uncommitted, straight before the
        kerb-side turn before the turn across the traffic, then the nearer to its stop line, then the lower
        index. A vehicle does not count while its leader is between it and the zone; an uncommitted one
        counts only while first in its lane, facing no red light and not surely waiting itself (for one
        that stays a threat); nobody gives way to its own follower. An uncommitted one waits at its stop line, a committed one 1 m before
        the zone. Each relation is a strict order, so no two vehicles wait for each other."""
        idx, n = self.idx, self.n_mov
        has = nc >= 0
        nc0 = np.maximum(nc, 0)
        d_stop = c0 - STOP_LINE_M - (s + self.length / 2)  # the front bumper to the stop line before the connector
        conflict = (kind == 1) | (kind == 2)
        if not conflict.any():
            return np.full(n, np.inf), np.zeros((n, n), bool)
        d_in = c0[:, None] + z0 - s[:, None]   # (n, n) i's body centre to its zone with j
        d_out = c0[:, None] + z1 - s[:, None]  # i's body centre to the zone's end
        t_in = _t_reach(d_in, v, self.a_max, self.v0)
        t_out = _t_reach(d_out, v, self.a_max, self.v0)
        t_out_now = np.maximum(d_out, 0) / np.maximum(v, 0.5)[:, None]
        red = idx.cm.light_red(idx.conn_node[nc0], idx.conn_appr[nc0], float(self.t[k]))
        threat = committed | (has & ~red & (first > d_stop))  # (n,) of j
        rank = idx.conn_rank[nc0]
        ar = np.arange(n)
        before = (rank[None, :] < rank[:, None]) | ((rank[None, :] == rank[:, None]) & (
            (d_stop[None, :] < d_stop[:, None]) | ((d_stop[None, :] == d_stop[:, None]) & (ar[None, :] < ar[:, None]))))
        j_in = (d_in.T <= 0) & (d_out.T > 0)
        earlier = (ck[None, :] < ck[:, None]) | ((ck[None, :] == ck[:, None]) & before)
        both = committed[:, None] & committed[None, :]
        prio = np.where(both, j_in | earlier, committed[None, :] | (~committed[:, None] & before))
        overlap = (t_in.T < t_out + YIELD_MARGIN_S) & (t_out_now.T > t_in - YIELD_MARGIN_S)
        could = conflict & prio & overlap & (d_out.T > 0) & (d_in > 0) & (lead[None, :] != ar[:, None])
        # j is no threat to i while its leader is between it and their zone (it cannot get there first)
        threat2 = threat[None, :] & ~(gap_lead[None, :] < d_in.T - 0.5)
        give = could & threat2
        # an uncommitted vehicle that surely waits this step (it gives way to one that is committed or does
        # not give way itself: that one stays a threat) is no threat to anyone
        sure = threat & (committed | ~give.any(1))
        waits = ~committed & (give & sure[None, :]).any(1)
        give = could & threat2 & ~waits[None, :]
        stop_at = np.where(committed[:, None], d_in - 1.0, d_stop[:, None])
        return np.where(give, stop_at, np.inf).min(1), give

    def step(self, ego: dict | None = None) -> dict:
        """Advance the vehicles one step (cfg.dt) and record them; -> vehicle 0's IDM inputs.
        `ego`: None (vehicle 0 drives itself by IDM) or the driven ego {"s": arc length along its
        route, "v": speed, "xy": (2,) box centre, "yaw", "on_route": bool}: vehicle 0 is set to it
        first, the others react to it, and its own IDM acceleration is not applied."""
        k = self.k
        if k >= self.n_steps:
            raise IndexError(f"the scene has {self.n_steps} steps")
        if ego is not None:
            self.s[0], self.v[0] = ego["s"], ego["v"]
        acc, active, aux, (self.commit_conn, self.commit_k) = self._accel(self.s, self.v, k, ego)
        v = np.maximum(0.0, self.v + acc * self.cfg.dt)
        s = np.where(active, self.s + v * self.cfg.dt, self.s)
        if ego is not None:
            v[0], s[0] = self.v[0], self.s[0]
        self.s, self.v = s, v
        self.S_rec[k], self.V_rec[k] = s, v
        self.k = k + 1
        return aux

    def probe(self, ego: dict, k: int) -> dict:
        """Vehicle 0's IDM inputs at step k (the others as recorded at step k - 1) were it where the
        driven `ego` is (nothing changes)."""
        k = min(k, self.n_steps - 1)
        s, v = self.S_rec[k - 1].copy(), self.V_rec[k - 1].copy()
        s[0], v[0] = ego["s"], ego["v"]
        return self._accel(s, v, k, ego)[2]

    def _spawn_check(self) -> None:
        """No overlap at the first step: a vehicle whose box overlaps one drawn before it (the ego first) or
        a parked vehicle or static object is dropped (set at its route's end: never present, nobody's leader);
        a vehicle's starting speed is capped to what it can stop from before its next stop line."""
        X, Y, H = self.vehicle_poses(self.s)
        half = np.stack([self.length / 2, self.size[:, 0] / 2], 1) + SPAWN_MARGIN_M
        sxy, syaw, shalf = [np.zeros((0, 2))], [np.zeros(0)], [np.zeros((0, 2))]
        for cats, sizes, role, at in self._groups:
            if role[0] in (1, 3):  # parked vehicles and static objects stand still
                gx, gy, _ = at(self.t[:1])
                sxy.append(gx[0]); syaw.append(gy[0]); shalf.append(sizes[:, [1, 0]] / 2)
        sxy, syaw, shalf = np.concatenate(sxy), np.concatenate(syaw), np.concatenate(shalf)
        keep = np.zeros(self.n_mov, bool)
        keep[0] = True
        for m in range(1, self.n_mov):
            c = np.array([X[m], Y[m]])
            prev = np.flatnonzero(keep[:m] & (np.hypot(X[:m] - X[m], Y[:m] - Y[m]) < 25.0))
            near = np.hypot(sxy[:, 0] - X[m], sxy[:, 1] - Y[m]) < 25.0
            hit = obb_overlap(c, half[m], H[m], np.stack([X[prev], Y[prev]], 1), half[prev], H[prev]).any() or \
                obb_overlap(c, half[m], H[m], sxy[near], shalf[near], syaw[near]).any()
            keep[m] = not hit
        self.s = np.where(keep, self.s, self.r_total)
        self.dropped = np.flatnonzero(~keep)
        # and nobody starts too fast to stop at the next stop line (4 m/s^2): none is committed to a connector
        # before the first step, when nobody could have given way to it
        ar = np.arange(self.n_mov)
        j = np.clip((self.s[:, None] >= self.r_start).sum(1) - 1, 0, self.Kmax - 2)
        nxt = self.r_lanes[ar, j + 1]
        d = self.r_start[ar, j + 1] - STOP_LINE_M - (self.s + self.length / 2)
        cap = keep & (nxt >= 0) & self.is_conn[np.maximum(nxt, 0)] & (d > 0)
        self.v = np.where(cap, np.minimum(self.v, np.sqrt(2 * 4.0 * np.maximum(d, 0.0))), self.v)

    def vehicle_poses(self, S: np.ndarray) -> tuple:
        """Box centres and headings of the vehicles at route arc lengths S (..., n_mov): X, Y, H."""
        ar = np.arange(self.n_mov)
        gs = S + ar * GAP
        X = np.interp(gs, self.as_, self.ax)
        Y = np.interp(gs, self.as_, self.ay)
        H = np.interp(gs, self.as_, self.ah)
        off = np.where(self.is_cyc, self.kerb * (LANE_W / 2 - 0.7), 0.0)
        X = X - np.sin(H) * off
        Y = Y + np.cos(H) * off
        return X, Y, H

    def objects_at(self, t: float, S: np.ndarray, V: np.ndarray) -> tuple:
        """Every object column of the SceneSim at time t (s), the vehicles at arc lengths S and speeds V
        (n_mov,): (xy (N, 2), yaw (N,), speed (N,), present (N,) bool)."""
        X, Y, H = self.vehicle_poses(S)
        xy, yaw, spd = [np.stack([X[1:], Y[1:]], 1)], [H[1:]], [V[1:]]
        pres = [S[1:] < self.r_total[1:] - 1.0]
        tt = np.array([float(t)])
        for cats, _, _, at in self._groups:
            gx, gy, gs = at(tt)
            xy.append(gx[0]); yaw.append(gy[0]); spd.append(gs[0]); pres.append(np.ones(len(cats), bool))
        return np.concatenate(xy), np.concatenate(yaw), np.concatenate(spd), np.concatenate(pres)

    def scene(self) -> SceneSim:
        """The recorded scene (after all n_steps steps)."""
        if self.k != self.n_steps:
            raise RuntimeError(f"scene(): {self.k} of {self.n_steps} steps simulated")
        S_rec, V_rec, ar = self.S_rec, self.V_rec, np.arange(self.n_mov)
        # positions along the routes (+ kerb offset for cyclists)
        gs = S_rec + ar[None, :] * GAP  # (S, M)
        X = np.interp(gs, self.as_, self.ax)
        Y = np.interp(gs, self.as_, self.ay)
        H = np.interp(gs, self.as_, self.ah)
        off = np.where(self.is_cyc, self.kerb * (LANE_W / 2 - 0.7), 0.0)
        X = X - np.sin(H) * off[None, :]
        Y = Y + np.cos(H) * off[None, :]
        present_m = S_rec < (self.r_total - 1.0)[None, :]
        ego_xy = np.stack([X[:, 0], Y[:, 0]], 1)
        ego_yaw = H[:, 0]
        ego_v = V_rec[:, 0]
        ks, K, tk = self.key_steps, self.K, self._tk
        obj_xy = [np.stack([X[ks, 1:], Y[ks, 1:]], 2)]
        obj_yaw = [H[ks, 1:]]
        obj_spd = [V_rec[ks, 1:]]
        obj_pres = [present_m[ks, 1:]]
        for cats, _, _, at in self._groups:
            gx, gy, gsp = at(tk)
            obj_xy.append(gx); obj_yaw.append(gy); obj_spd.append(gsp); obj_pres.append(np.ones((K, len(cats)), bool))
        cm = self.cm
        events = _ego_events(ego_xy[ks], ego_yaw[ks], ego_v[ks], [cm.lanes[i].turn for i in self.routes[0]
                                                                 if cm.lanes[i].kind == "connector"])
        return SceneSim(t=self.t, ego_xy=ego_xy, ego_yaw=ego_yaw, ego_v=ego_v, key_steps=ks, cat=list(self.cat),
                        size=self.obj_size, xy=np.concatenate(obj_xy, axis=1), yaw=np.concatenate(obj_yaw, axis=1),
                        speed=np.concatenate(obj_spd, axis=1), present=np.concatenate(obj_pres, axis=1),
                        role=self.obj_role, events=events, ego_route=tuple(int(i) for i in self.routes[0]))


STOP_LINE_M = 5.5  # the stop line lies this far before a road lane's end (where its connectors start)
SPAWN_MARGIN_M = 0.1  # metres added to each vehicle's half sizes in the spawn check


def _t_reach(d: np.ndarray, v: np.ndarray, a: np.ndarray, v_max: np.ndarray) -> np.ndarray:
    """Seconds to cover distances d (n, m) (0 where d <= 0) from speeds v (n,) accelerating at a (n,) up to
    v_max (n,) (at least v and 0.5 m/s)."""
    v, a = v[:, None], a[:, None]
    vm = np.maximum(np.maximum(v_max[:, None], v), 0.5)
    d = np.maximum(d, 0.0)
    d_acc = (vm**2 - v**2) / (2 * a)
    t_acc = (np.sqrt(v**2 + 2 * a * np.minimum(d, d_acc)) - v) / a
    return t_acc + np.maximum(d - d_acc, 0.0) / vm


GAP = 10000.0  # route arc lengths of vehicle m are offset by m * GAP (one np.interp over all routes)
_LOOK = np.array([0.0, 5.0, 10.0, 15.0, 20.0, 30.0])  # metres ahead where the curve speed limit is read


def _cross_u(t: np.ndarray, t0: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Distance walked along each crossing (T, C) at times t (T,): waiting, walking, then across."""
    return np.clip((t[:, None] - t0[None, :]) * v[None, :], 0.0, w[None, :])


def simulate_scene(cm: CityMap, rng: np.random.Generator, cfg: SimConfig = SimConfig()) -> SceneSim:
    """The batch world: a `TrafficSim` stepped to its end with vehicle 0 (the ego) driving by IDM."""
    sim = TrafficSim(cm, rng, cfg)
    gaps = np.array([sim.step()["gap_stop"] for _ in range(sim.n_steps)], dtype=np.float64)
    scene = sim.scene()
    scene.ego_stop_gap = gaps
    return scene


def _ego_events(xy, yaw, v, turns) -> dict:
    dyaw = float(np.degrees(np.unwrap(yaw)[-1] - np.unwrap(yaw)[0]))
    return {"heading_change_deg": dyaw, "stopped": bool((v < 0.3).any()), "max_speed": float(v.max()),
            "min_speed": float(v.min())}
