"""Road networks of the synthetic cities and their nuScenes map-expansion (v1.3) export.

A city is a grid of two-way roads. Road centrelines are straight (Boston) or
warped by a smooth displacement field (Singapore: curved roads, irregular block
sizes); every cross-section (lanes, dividers, parking strips, sidewalks,
crossings) is built by offsetting the *warped* centreline by exact metres, so a
lane is 3.5 m wide whatever the warp. Traffic drives on the right in Boston and
on the left in Singapore: the forward lanes of a road lie on the driving side
of its centreline, and the lane that turns towards the kerb is the outermost.

Everything is plain numpy; `CityMap.expansion_json()` writes the layers that
the devkit's `NuScenesMap` reads (node, line, polygon, drivable_area,
road_segment, road_block, lane, ped_crossing, walkway, stop_line,
carpark_area, road_divider, lane_divider, traffic_light, lane_connector,
arcline_path_3, connectivity, canvas_edge, version).
"""
from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

LANE_W = 3.5  # metres, every lane


@dataclass(frozen=True)
class CityConfig:
    location: str           # nuScenes location name
    city: str               # boston | singapore
    drive_side: str         # "right" | "left" (which side of the road traffic keeps to)
    n_cols: int             # roads running along y (north-south)
    n_rows: int             # roads running along x (east-west)
    spacing: tuple          # (min, max) metres between parallel roads (equal -> regular grid)
    lanes_choices: tuple    # lanes per direction to draw from, with `lanes_p`
    lanes_p: tuple
    parking_w: float        # metres of kerbside parking strip on each side (0 = none)
    sidewalk_w: float       # metres
    warp_amp: float         # metres of centreline displacement (0 = straight grid)
    warp_wavelength: tuple  # metres, (along x, along y)
    carpark_p: float        # probability that a road side has an off-street carpark
    origin: tuple = (300.0, 300.0)  # map coordinates of the grid's first intersection
    densify: float = 2.5    # metres between centreline vertices
    map_seed: int = 0       # the map is fixed per city (like nuScenes): independent of --seed


CITIES: dict[str, CityConfig] = {
    "boston-seaport": CityConfig(
        location="boston-seaport", city="boston", drive_side="right",
        n_cols=9, n_rows=7, spacing=(105.0, 105.0), lanes_choices=(1, 2), lanes_p=(0.5, 0.5),
        parking_w=2.5, sidewalk_w=3.0, warp_amp=0.0, warp_wavelength=(1.0, 1.0),
        carpark_p=0.0, densify=5.0, map_seed=11),
    "singapore-onenorth": CityConfig(
        location="singapore-onenorth", city="singapore", drive_side="left",
        n_cols=8, n_rows=8, spacing=(70.0, 150.0), lanes_choices=(1, 2), lanes_p=(0.65, 0.35),
        parking_w=0.0, sidewalk_w=2.5, warp_amp=22.0, warp_wavelength=(560.0, 470.0),
        carpark_p=0.25, densify=2.5, map_seed=23),
}


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def polyline_frame(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cumulative arc length (M,), unit tangents (M,2) and left normals (M,2) of a polyline (M,2)."""
    d = np.diff(p, axis=0)  # (M-1, 2)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(d, axis=1))])
    seg_t = _unit(d)
    t = np.empty_like(p)
    t[0], t[-1] = seg_t[0], seg_t[-1]
    t[1:-1] = _unit(seg_t[:-1] + seg_t[1:])
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    return s, t, n


def resample(p: np.ndarray, a: float, b: float, step: float) -> np.ndarray:
    """Sub-polyline of p (M,2) between arc lengths a < b, vertices about `step` apart."""
    s, _, _ = polyline_frame(p)
    k = max(2, int(np.ceil((b - a) / step)) + 1)
    q = np.linspace(a, b, k)
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=1)


def offset(p: np.ndarray, o: float) -> np.ndarray:
    """Polyline p (M,2) shifted by `o` metres along its left normal."""
    _, _, n = polyline_frame(p)
    return p + o * n


def strip(p: np.ndarray, o_left: float, o_right: float) -> np.ndarray:
    """Closed outline (counter-clockwise for o_left > o_right) of the band between two offsets."""
    return np.concatenate([offset(p, o_right), offset(p, o_left)[::-1]], axis=0)


def convex_hull(pts: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (monotone chain) of points (N,2)."""
    pts = np.unique(np.round(pts, 6), axis=0)
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(tuple(q))
    for q in pts[::-1]:
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(tuple(q))
    return np.array(lower[:-1] + upper[:-1])


def hermite(p0, h0, p1, h1, step: float = 1.0) -> np.ndarray:
    """Cubic Hermite curve from p0 heading h0 to p1 heading h1 (radians), vertices ~step apart."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    chord = float(np.linalg.norm(p1 - p0))
    turn = abs((h1 - h0 + np.pi) % (2 * np.pi) - np.pi)
    mag = chord * (1.0 + 0.2 * turn / (np.pi / 2))  # ~ a circular arc for a right-angle turn
    m0 = mag * np.array([np.cos(h0), np.sin(h0)])
    m1 = mag * np.array([np.cos(h1), np.sin(h1)])
    k = max(3, int(np.ceil(chord * 1.3 / step)) + 1)
    u = np.linspace(0.0, 1.0, k)[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


@dataclass
class Lane:
    """A drivable path in travel direction: a road lane or an intersection connector."""
    idx: int
    kind: str                  # "road" | "connector"
    pts: np.ndarray            # (M, 2) centreline, travel direction
    length: float
    road: int = -1             # road segment index (road lanes)
    direction: int = 1         # +1 along the segment's centreline, -1 against it
    k: int = 0                 # lane number from the centre (0 = innermost)
    node_end: int = -1         # intersection at the lane's end (road lanes)
    approach: int = -1         # which approach of node_end (traffic-light phase)
    cross_end: int = -1        # crossing just before the lane's end
    cross_start: int = -1      # crossing just after the lane's start
    turn: str = "straight"     # connectors: straight | left | right
    outgoing: list = field(default_factory=list)
    incoming: list = field(default_factory=list)


@dataclass
class CityMap:
    cfg: CityConfig
    lanes: list                # [Lane]
    segments: list             # dicts: centre (M,2), hw, n_lanes, nodes (a, b), length
    nodes: list                # dicts: centre (2,), polygon (K,2), approaches [(segment, end)], cycle, offset
    crossings: list            # dicts: polygon (4,2), path (2,2) kerb to kerb, segment, width
    walkways: list             # dicts: polygon, path (M,2)
    carparks: list             # dicts: polygon, spots (K,3) x y yaw
    parking_spots: np.ndarray  # (P, 4): x, y, yaw, segment  (kerbside strips)
    stop_lines: list           # dicts: polygon, lane indices, node, approach, crossing
    dividers: list             # dicts: kind road_divider|lane_divider, pts (M,2), segment
    canvas: tuple              # (max_x, max_y)

    # ---- traffic lights: two phases, opposite approaches are green together ----
    GREEN = 12.0  # seconds of green per phase
    CLEAR = 2.0   # seconds all-red after each green

    RED, AMBER, GREEN_STATE = 0, 1, 2  # light_state values

    def light_state(self, node: np.ndarray, approach: np.ndarray, t: float) -> np.ndarray:
        """State of the lights of `approach` at `node` at time t (s): GREEN_STATE for GREEN s, then
        AMBER during the CLEAR s all-red clearance that follows (the other phase is red then), else RED."""
        ph = (t + self.node_offset[node]) % (2 * (self.GREEN + self.CLEAR))
        start = (np.asarray(approach) % 2) * (self.GREEN + self.CLEAR)
        green = (ph >= start) & (ph < start + self.GREEN)
        amber = (ph >= start + self.GREEN) & (ph < start + self.GREEN + self.CLEAR)
        return np.where(green, self.GREEN_STATE, np.where(amber, self.AMBER, self.RED))

    def light_red(self, node: np.ndarray, approach: np.ndarray, t: float) -> np.ndarray:
        """True where traffic must stop (red or amber): what the simulated drivers obey."""
        return self.light_state(node, approach, t) != self.GREEN_STATE

    def traffic_lights(self) -> dict:
        """One signal head per controlled approach (computed once): arrays `node`, `approach` (L,),
        `xy` (L, 2) the pole's foot, `heading` (L,) the approach's travel direction (the lamps face
        the other way, towards the approaching traffic).

        The head stands on the far side of the intersection, 1 m beyond its far edge and beside the
        kerb of the approach's lanes (far-side signals, as in the US): a car waiting at the stop line
        sees it ahead in CAM_FRONT (one right beside the stop line would be out of its view)."""
        if getattr(self, "_lights", None) is None:
            kerb = -1.0 if self.cfg.drive_side == "right" else 1.0  # kerb side, along the left normal
            node, appr, xy, hd = [], [], [], []
            seen = set()
            for sl in self.stop_lines:
                key = (sl["node"], sl["approach"])
                if key in seen:
                    continue
                seen.add(key)
                outer = max((self.lanes[i] for i in sl["lanes"]), key=lambda ln: ln.k)  # the kerb lane
                p = outer.pts[-1]
                h = _heading(outer.pts, end=True)
                u, n = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
                far = float(((self.nodes[sl["node"]]["polygon"] - p) @ u).max())
                lateral = kerb * (LANE_W / 2 + self.cfg.parking_w + 1.0)
                node.append(sl["node"])
                appr.append(sl["approach"])
                xy.append(p + (max(far, 0.0) + 1.0) * u + lateral * n)
                hd.append(h)
            self._lights = {"node": np.array(node, int), "approach": np.array(appr, int),
                            "xy": np.array(xy, float).reshape(-1, 2), "heading": np.array(hd, float)}
        return self._lights

    def __post_init__(self):
        self.node_cycle = np.array([n["cycle"] for n in self.nodes], dtype=float)
        self.node_offset = np.array([n["offset"] for n in self.nodes], dtype=float)
        self.lane_len = np.array([ln.length for ln in self.lanes])
        self.road_lanes = np.array([ln.idx for ln in self.lanes if ln.kind == "road"])

    def expansion_json(self) -> dict:
        return _expansion_json(self)

    def expansion_bytes(self) -> bytes:
        """The map expansion file's bytes (computed once per process)."""
        if getattr(self, "_expansion_bytes", None) is None:
            self._expansion_bytes = (json.dumps(self.expansion_json(), separators=(",", ":")) + "\n").encode()
        return self._expansion_bytes


def _grid_positions(cfg: CityConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    lo, hi = cfg.spacing
    gaps = np.full(n - 1, lo) if lo == hi else rng.uniform(lo, hi, n - 1)
    return np.concatenate([[0.0], np.cumsum(gaps)])


def _warp(cfg: CityConfig, p: np.ndarray) -> np.ndarray:
    if cfg.warp_amp == 0:
        return p
    lx, ly = cfg.warp_wavelength
    x, y = p[..., 0], p[..., 1]
    dx = cfg.warp_amp * np.sin(2 * np.pi * y / ly + 0.7)
    dy = cfg.warp_amp * np.sin(2 * np.pi * x / lx + 1.9)
    return np.stack([x + dx, y + dy], axis=-1)


@functools.lru_cache(maxsize=None)
def build_city(location: str) -> CityMap:
    """The (fixed) road network of a city (cached: it depends on nothing but the location)."""
    cfg = CITIES[location]
    rng = np.random.default_rng(cfg.map_seed)
    side = -1.0 if cfg.drive_side == "right" else 1.0  # forward lanes at this sign of the left normal
    xs = _grid_positions(cfg, cfg.n_cols, rng)
    ys = _grid_positions(cfg, cfg.n_rows, rng)
    col_lanes = rng.choice(cfg.lanes_choices, size=cfg.n_cols, p=cfg.lanes_p)
    row_lanes = rng.choice(cfg.lanes_choices, size=cfg.n_rows, p=cfg.lanes_p)
    ox, oy = cfg.origin

    node_id = {}
    nodes = []
    for i, x in enumerate(xs):
        for j, y in enumerate(ys):
            node_id[(i, j)] = len(nodes)
            c = _warp(cfg, np.array([x, y]))
            nodes.append({"centre": c + (ox, oy), "approaches": [], "ij": (i, j)})

    def hw_of(n_l):
        return n_l * LANE_W + cfg.parking_w

    # ---- road segments between neighbouring intersections ----
    segments = []
    for i in range(cfg.n_cols):
        for j in range(cfg.n_rows - 1):
            segments.append(((i, j), (i, j + 1), int(col_lanes[i]), hw_of(row_lanes[j]), hw_of(row_lanes[j + 1])))
    for j in range(cfg.n_rows):
        for i in range(cfg.n_cols - 1):
            segments.append(((i, j), (i + 1, j), int(row_lanes[j]), hw_of(col_lanes[i]), hw_of(col_lanes[i + 1])))
    segs = []
    for a, b, n_l, hw_a_other, hw_b_other in segments:
        pa = np.array([xs[a[0]], ys[a[1]]])
        pb = np.array([xs[b[0]], ys[b[1]]])
        L = float(np.linalg.norm(pb - pa))
        raw = pa + np.linspace(0, 1, max(2, int(np.ceil(L / cfg.densify)) + 1))[:, None] * (pb - pa)
        centre = _warp(cfg, raw) + (ox, oy)
        s, _, _ = polyline_frame(centre)
        hw = hw_of(n_l)
        curvy = cfg.warp_amp > 0
        trim_a = hw_a_other * (1.2 if curvy else 1.0) + (0.35 * hw if curvy else 0.0) + 1.0
        trim_b = hw_b_other * (1.2 if curvy else 1.0) + (0.35 * hw if curvy else 0.0) + 1.0
        c = resample(centre, trim_a, s[-1] - trim_b, cfg.densify)
        segs.append({"centre": c, "hw": hw, "n_lanes": n_l, "nodes": (node_id[a], node_id[b]),
                     "length": float(polyline_frame(c)[0][-1])})
        nodes[node_id[a]]["approaches"].append((len(segs) - 1, 0))   # segment start touches node a
        nodes[node_id[b]]["approaches"].append((len(segs) - 1, 1))   # segment end touches node b

    # ---- intersections: polygon, light phases ----
    for ni, nd in enumerate(nodes):
        pts, ends = [], {}
        for si, e in nd["approaches"]:
            sg = segs[si]
            c = sg["centre"]
            p = c[0] if e == 0 else c[-1]
            _, _, nrm = polyline_frame(c)
            nv = nrm[0] if e == 0 else nrm[-1]
            pts += [p + sg["hw"] * nv, p - sg["hw"] * nv]
            ends[si] = (p, nv)
        pts = np.array(pts)
        centre = nd["centre"]
        # a missing approach: mirror the opposite road end through the centre (corners, T-junctions)
        mirrored = [2 * centre - q for q in pts]
        hull = convex_hull(np.concatenate([pts, mirrored]) if len(nd["approaches"]) < 4 else pts)
        nd["polygon"] = hull
        nd["cycle"] = 2 * (CityMap.GREEN + CityMap.CLEAR)
        nd["offset"] = float(rng.uniform(0, nd["cycle"]))
        # approach order by angle so the phases go round (phase = index % 2: opposite arms green together)
        ang = [np.arctan2(*(ends[si][0] - centre)[::-1]) for si, _ in nd["approaches"]]
        order = [int(k) for k in np.argsort(ang)]
        if len(order) == 3:  # a T-junction: the through road's two arms share a phase, the stem (index 1) the other
            a_s = [ang[k] for k in order]
            opp = [max(abs((a_s[i] - a_s[j] + np.pi) % (2 * np.pi) - np.pi) for j in range(3) if j != i) for i in range(3)]
            stem = int(np.argmin(opp))
            order = order[stem - 1:] + order[:stem - 1]
        nd["approaches"] = [nd["approaches"][k] for k in order]

    # ---- lanes, dividers, crossings, walkways, parking ----
    lanes: list[Lane] = []
    dividers, crossings, walkways, carparks, stop_lines, spots = [], [], [], [], [], []
    seg_lanes = []  # per segment: {(direction, k): lane idx}
    for si, sg in enumerate(segs):
        c, n_l, hw, L = sg["centre"], sg["n_lanes"], sg["hw"], sg["length"]
        mine = {}
        for direction in (1, -1):
            for k in range(n_l):
                o = side * (k + 0.5) * LANE_W * direction
                pts = offset(c, o)
                if direction == -1:
                    pts = pts[::-1].copy()
                ln = Lane(idx=len(lanes), kind="road", pts=pts, length=float(polyline_frame(pts)[0][-1]),
                          road=si, direction=direction, k=k)
                mine[(direction, k)] = ln.idx
                lanes.append(ln)
        seg_lanes.append(mine)
        dividers.append({"kind": "road_divider", "pts": c.copy(), "segment": si})
        for direction in (1, -1):
            for k in range(1, n_l):
                dividers.append({"kind": "lane_divider", "pts": offset(c, side * k * LANE_W * direction),
                                 "segment": si})
        # crossings at both ends (3 m wide, 1 m from the intersection)
        for e in (0, 1):
            a, b = (1.0, 4.0) if e == 0 else (L - 4.0, L - 1.0)
            sub = resample(c, a, b, 10.0)
            poly = strip(sub, hw, -hw)
            mid = resample(c, (a + b) / 2, (a + b) / 2 + 0.01, 1.0)
            _, _, nv = polyline_frame(mid)
            path = np.stack([mid[0] - (hw + cfg.sidewalk_w / 2) * nv[0], mid[0] + (hw + cfg.sidewalk_w / 2) * nv[0]])
            crossings.append({"polygon": poly, "path": path, "segment": si, "end": e,
                              "width": float(2 * hw + cfg.sidewalk_w), "s": (a, b)})
        sg["crossings"] = (len(crossings) - 2, len(crossings) - 1)
        # sidewalks on both sides
        for sgn in (1, -1):
            inner, outer = sgn * hw, sgn * (hw + cfg.sidewalk_w)
            poly = strip(c, max(inner, outer), min(inner, outer))
            walkways.append({"polygon": poly, "path": offset(c, sgn * (hw + cfg.sidewalk_w / 2)), "segment": si})
        # kerbside parking strips (Boston) or off-street carparks (Singapore)
        if cfg.parking_w > 0 and L > 20:
            q = np.arange(8.0, L - 8.0, 6.5)
            cx = np.interp(q, polyline_frame(c)[0], c[:, 0])
            cy = np.interp(q, polyline_frame(c)[0], c[:, 1])
            _, t, nrm = polyline_frame(c)
            tx = np.interp(q, polyline_frame(c)[0], t[:, 0])
            ty = np.interp(q, polyline_frame(c)[0], t[:, 1])
            yaw = np.arctan2(ty, tx)
            nx, ny = -ty, tx
            for sgn in (1, -1):
                o = sgn * (n_l * LANE_W + cfg.parking_w / 2)
                # cars park facing the direction of the lane next to them
                fwd = (sgn * side) > 0
                yy = yaw if fwd else yaw + np.pi
                spots.append(np.stack([cx + o * nx, cy + o * ny, yy, np.full_like(q, si)], axis=1))
        for sgn in (1, -1):
            if L > 45 and rng.random() < cfg.carpark_p:
                a, b = 8.0, min(L - 8.0, 8.0 + rng.uniform(25, 45))
                inner = hw + cfg.sidewalk_w
                sub = resample(c, a, b, 5.0)
                poly = strip(sub, sgn * (inner + 16.0), sgn * inner) if sgn > 0 else strip(sub, sgn * inner, sgn * (inner + 16.0))
                q = np.arange(a + 2.0, b - 2.0, 2.8)
                s_c, t, _ = polyline_frame(c)
                cx, cy = np.interp(q, s_c, c[:, 0]), np.interp(q, s_c, c[:, 1])
                tx, ty = np.interp(q, s_c, t[:, 0]), np.interp(q, s_c, t[:, 1])
                yaw = np.arctan2(ty, tx)
                nx, ny = -ty, tx
                rows = []
                for o in (inner + 4.0, inner + 12.0):
                    rows.append(np.stack([cx + sgn * o * nx, cy + sgn * o * ny, yaw + np.pi / 2, np.full_like(q, si)], 1))
                carparks.append({"polygon": poly, "spots": np.concatenate(rows), "segment": si})
    parking_spots = np.concatenate(spots) if spots else np.zeros((0, 4))

    # lane <-> node / crossing / approach bookkeeping
    for ln in lanes:
        if ln.kind != "road":
            continue
        sg = segs[ln.road]
        a, b = sg["nodes"]
        c0, c1 = sg["crossings"]
        if ln.direction == 1:
            ln.node_end, ln.cross_end, ln.cross_start = b, c1, c0
            end_key = (ln.road, 1)
        else:
            ln.node_end, ln.cross_end, ln.cross_start = a, c0, c1
            end_key = (ln.road, 0)
        ln.approach = nodes[ln.node_end]["approaches"].index(end_key)

    # stop lines: across the incoming lanes of each approach, 1 m before the crossing
    for si, sg in enumerate(segs):
        c, n_l, L = sg["centre"], sg["n_lanes"], sg["length"]
        for direction in (1, -1):
            a, b = (L - 5.5, L - 5.0) if direction == 1 else (5.0, 5.5)
            sub = resample(c, a, b, 10.0)
            o_in, o_out = 0.0, side * n_l * LANE_W * direction
            poly = strip(sub, max(o_in, o_out), min(o_in, o_out))
            ids = [seg_lanes[si][(direction, k)] for k in range(n_l)]
            ln0 = lanes[ids[0]]
            stop_lines.append({"polygon": poly, "lanes": ids, "node": ln0.node_end, "approach": ln0.approach,
                               "crossing": ln0.cross_end, "segment": si})

    # connectors through intersections
    curb_turn = "right" if cfg.drive_side == "right" else "left"
    far_turn = "left" if curb_turn == "right" else "right"
    for ni, nd in enumerate(nodes):
        incoming = [ln for ln in lanes if ln.kind == "road" and ln.node_end == ni]
        outgoing = {}
        for si, e in nd["approaches"]:
            direction = 1 if e == 0 else -1  # lanes leaving the node along this segment
            outgoing[si] = [seg_lanes[si][(direction, k)] for k in range(segs[si]["n_lanes"])]
        for ln in incoming:
            h_in = _heading(ln.pts, end=True)
            options = []
            for si, outs in outgoing.items():
                if si == ln.road:
                    continue  # no U-turns
                h_out = _heading(lanes[outs[0]].pts, end=False)
                d = (h_out - h_in + np.pi) % (2 * np.pi) - np.pi
                turn = "straight" if abs(d) < np.radians(35) else ("left" if d > 0 else "right")
                n_in, n_out = segs[ln.road]["n_lanes"], len(outs)
                if turn == "straight":
                    options.append((turn, outs[min(ln.k, n_out - 1)], outs))
                elif turn == curb_turn and ln.k == n_in - 1:
                    options.append((turn, outs[n_out - 1], outs))
                elif turn == far_turn and ln.k == 0:
                    options.append((turn, outs[0], outs))
                else:
                    options.append((turn, None, outs))
            valid = [o for o in options if o[1] is not None]
            if not valid:  # corners: every lane may take the only way out
                valid = [(o[0], o[2][min(ln.k, len(o[2]) - 1)]) for o in options]
            for turn, out, *_ in valid:
                lo = lanes[out]
                h_out = _heading(lo.pts, end=False)
                pts = hermite(ln.pts[-1], h_in, lo.pts[0], h_out)
                cn = Lane(idx=len(lanes), kind="connector", pts=pts, length=float(polyline_frame(pts)[0][-1]),
                          turn=turn, node_end=-1)
                cn.incoming, cn.outgoing = [ln.idx], [lo.idx]
                ln.outgoing.append(cn.idx)
                lo.incoming.append(cn.idx)
                lanes.append(cn)

    allpts = np.concatenate([n["polygon"] for n in nodes] + [w["polygon"] for w in walkways]
                            + [c["polygon"] for c in carparks])
    canvas = (float(np.ceil(allpts[:, 0].max() + 100.0)), float(np.ceil(allpts[:, 1].max() + 100.0)))  # 100 m margin
    for sg in segs:
        sg["polygon"] = strip(_extend(sg["centre"], 0.3), sg["hw"], -sg["hw"])
    return CityMap(cfg=cfg, lanes=lanes, segments=segs, nodes=nodes, crossings=crossings, walkways=walkways,
                   carparks=carparks, parking_spots=parking_spots, stop_lines=stop_lines, dividers=dividers,
                   canvas=canvas)


def _heading(p: np.ndarray, end: bool) -> float:
    d = p[-1] - p[-2] if end else p[1] - p[0]
    return float(np.arctan2(d[1], d[0]))


def _extend(p: np.ndarray, e: float) -> np.ndarray:
    """Polyline extended by `e` metres at both ends (road segments overlap the intersections)."""
    q = p.copy()
    q[0] = p[0] - e * _unit(p[1] - p[0])
    q[-1] = p[-1] + e * _unit(p[-1] - p[-2])
    return q


# --------------------------------------------------------------------------------------------
# map expansion export


class _Tokens:
    """Deterministic map tokens: md5 of (location, layer, counter), like nuScenes' 32-hex tokens."""

    def __init__(self, location: str):
        self.loc = location
        self.n = 0

    def __call__(self, kind: str) -> str:
        self.n += 1
        return hashlib.md5(f"{self.loc}/{kind}/{self.n}".encode()).hexdigest()


def _expansion_json(cm: CityMap) -> dict:
    tok = _Tokens(cm.cfg.location)
    out = {k: [] for k in ("node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane",
                           "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider",
                           "lane_divider", "traffic_light", "lane_connector")}
    out["arcline_path_3"] = {}
    out["connectivity"] = {}

    def nodes_of(pts):
        toks = []
        for x, y in np.round(pts, 3).tolist():
            t = tok("node")
            out["node"].append({"token": t, "x": x, "y": y})
            toks.append(t)
        return toks

    def polygon(pts):
        pts = np.asarray(pts)
        if len(pts) > 1 and np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]
        t = tok("polygon")
        out["polygon"].append({"token": t, "exterior_node_tokens": nodes_of(pts), "holes": []})
        return t

    def line(pts):
        t = tok("line")
        ntoks = nodes_of(pts)
        out["line"].append({"token": t, "node_tokens": ntoks})
        return t, ntoks

    seg_tok = []
    for sg in cm.segments:
        pt = polygon(sg["polygon"])
        da = tok("drivable_area")
        out["drivable_area"].append({"token": da, "polygon_tokens": [pt]})
        st = tok("road_segment")
        out["road_segment"].append({"token": st, "polygon_token": pt, "is_intersection": False,
                                    "drivable_area_token": da})
        seg_tok.append(st)
    node_tok = []
    for nd in cm.nodes:
        pt = polygon(nd["polygon"])
        da = tok("drivable_area")
        out["drivable_area"].append({"token": da, "polygon_token": pt, "polygon_tokens": [pt]})
        st = tok("road_segment")
        out["road_segment"].append({"token": st, "polygon_token": pt, "is_intersection": True,
                                    "drivable_area_token": da})
        node_tok.append(st)
    for rec in out["drivable_area"]:
        rec.pop("polygon_token", None)

    side = -1.0 if cm.cfg.drive_side == "right" else 1.0
    block_tok = {}
    for si, sg in enumerate(cm.segments):
        c, n_l, hw = sg["centre"], sg["n_lanes"], sg["hw"]
        for direction in (1, -1):
            o_out = side * hw * direction
            poly = strip(c, max(0.0, o_out), min(0.0, o_out))
            pt = polygon(poly)
            bt = tok("road_block")
            ends = (c[0], c[-1]) if direction == 1 else (c[-1], c[0])
            f, _ = line(np.stack([ends[0], ends[0] + 0.01]))
            g, _ = line(np.stack([ends[1], ends[1] + 0.01]))
            out["road_block"].append({"token": bt, "polygon_token": pt, "from_edge_line_token": f,
                                      "to_edge_line_token": g, "road_segment_token": seg_tok[si]})
            block_tok[(si, direction)] = bt

    lane_tok = {}
    for ln in cm.lanes:
        lane_tok[ln.idx] = tok("lane" if ln.kind == "road" else "lane_connector")
    for ln in cm.lanes:
        t = lane_tok[ln.idx]
        poly = strip(ln.pts, LANE_W / 2, -LANE_W / 2)
        pt = polygon(poly)
        if ln.kind == "road":
            n_l = cm.segments[ln.road]["n_lanes"]
            left = offset(ln.pts, LANE_W / 2)
            right = offset(ln.pts, -LANE_W / 2)
            # the driving side's kerb is on the right (RHT) or left (LHT) of the travel direction
            centre_side, kerb_side = (left, right) if side < 0 else (right, left)
            c_type = "DOUBLE_SOLID_YELLOW" if ln.k == 0 and cm.cfg.city == "boston" else (
                "SINGLE_SOLID_WHITE" if ln.k == 0 else "SINGLE_DASHED_WHITE")
            k_type = "NIL" if ln.k == n_l - 1 else "SINGLE_DASHED_WHITE"
            lt, rt = (c_type, k_type) if side < 0 else (k_type, c_type)
            l_nodes, r_nodes = nodes_of(left[[0, -1]]), nodes_of(right[[0, -1]])
            f, _ = line(np.stack([left[0], right[0]]))
            g, _ = line(np.stack([left[-1], right[-1]]))
            out["lane"].append({
                "token": t, "polygon_token": pt, "lane_type": "CAR",
                "from_edge_line_token": f, "to_edge_line_token": g,
                "left_lane_divider_segments": [{"node_token": n, "segment_type": lt} for n in l_nodes],
                "right_lane_divider_segments": [{"node_token": n, "segment_type": rt} for n in r_nodes],
            })
        else:
            out["lane_connector"].append({"token": t, "polygon_token": pt})
        out["connectivity"][t] = {"incoming": [lane_tok[i] for i in ln.incoming],
                                  "outgoing": [lane_tok[i] for i in ln.outgoing]}
        out["arcline_path_3"][t] = _arclines(ln.pts)

    cross_tok = []
    for cr in cm.crossings:
        t = tok("ped_crossing")
        out["ped_crossing"].append({"token": t, "polygon_token": polygon(cr["polygon"]),
                                    "road_segment_token": seg_tok[cr["segment"]]})
        cross_tok.append(t)
    for wk in cm.walkways:
        out["walkway"].append({"token": tok("walkway"), "polygon_token": polygon(wk["polygon"])})
    for cp in cm.carparks:
        out["carpark_area"].append({"token": tok("carpark_area"), "polygon_token": polygon(cp["polygon"]),
                                    "orientation": 0.0, "road_block_token": block_tok[(cp["segment"], 1)]})
    light_tok = {}
    lights = cm.traffic_lights()
    light_at = {(int(nd), int(ap)): i for i, (nd, ap) in enumerate(zip(lights["node"], lights["approach"]))}
    for sl in cm.stop_lines:
        key = (sl["node"], sl["approach"])
        if key not in light_tok:
            ln0 = cm.lanes[sl["lanes"][0]]
            p = lights["xy"][light_at[key]]  # the signal head the renderer draws (far side)
            h = float(lights["heading"][light_at[key]])
            lt, _ = line(np.stack([p, p + 0.5 * np.array([np.cos(h + np.pi / 2), np.sin(h + np.pi / 2)])]))
            t = tok("traffic_light")
            out["traffic_light"].append({
                "token": t, "line_token": lt, "traffic_light_type": "VERTICAL",
                "from_road_block_token": block_tok[(ln0.road, ln0.direction)],
                "items": [{"color": c, "shape": "CIRCLE", "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": 0.6 - 0.3 * i,
                           "rx": 0.0, "ry": 0.0, "rz": 0.0}, "to_road_block_tokens": []}
                          for i, c in enumerate(("RED", "YELLOW", "GREEN"))],
                "pose": {"tx": float(p[0]), "ty": float(p[1]), "tz": 3.0, "rx": 0.0, "ry": 0.0, "rz": float(h)},
            })
            light_tok[key] = t
        out["stop_line"].append({
            "token": tok("stop_line"), "polygon_token": polygon(sl["polygon"]), "stop_line_type": "TRAFFIC_LIGHT",
            "ped_crossing_tokens": [], "traffic_light_tokens": [light_tok[key]],
            "road_block_token": block_tok[(cm.lanes[sl["lanes"][0]].road, cm.lanes[sl["lanes"][0]].direction)],
        })
    for dv in cm.dividers:
        lt, ntoks = line(dv["pts"])
        rec = {"token": tok(dv["kind"]), "line_token": lt}
        if dv["kind"] == "road_divider":
            rec["road_segment_token"] = seg_tok[dv["segment"]]
            out["road_divider"].append(rec)
        else:
            rec["lane_divider_segments"] = [{"node_token": n, "segment_type": "SINGLE_DASHED_WHITE"} for n in ntoks]
            out["lane_divider"].append(rec)
    out["canvas_edge"] = [cm.canvas[0], cm.canvas[1]]
    out["version"] = "1.3"
    return out


def _arclines(pts: np.ndarray) -> list:
    """A lane centreline as arcline paths: one straight piece per polyline edge ("LSR", [0, d, 0])."""
    res = []
    d = np.diff(pts, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    ln = np.linalg.norm(d, axis=1)
    for i in range(len(d)):
        if ln[i] < 1e-3:
            continue
        res.append({
            "start_pose": [round(float(pts[i, 0]), 3), round(float(pts[i, 1]), 3), round(float(yaw[i]), 5)],
            "end_pose": [round(float(pts[i + 1, 0]), 3), round(float(pts[i + 1, 1]), 3), round(float(yaw[i]), 5)],
            "shape": "LSR", "radius": 999.0, "segment_length": [0.0, round(float(ln[i]), 4), 0.0],
        })
    return res
