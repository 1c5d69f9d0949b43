"""Pillow renderer of the synthetic world: honest pinhole geometry for each camera.

A view is drawn back to front: sky (a gradient), the ground plane, walkways, carparks,
roads and intersections, crossings (zebra stripes), lane and road dividers and stop
lines (all flat polygons at z = 0), then the objects and the traffic lights as 3D boxes,
farthest first (painter's algorithm), back faces culled: objects shaded and coloured by
class; a traffic light (one per controlled approach, far side of the intersection, see
`CityMap.traffic_lights`) is a grey pole, a dark housing and one lit (unshaded) lamp facing
the approaching traffic: red on top, amber in the middle, green at the bottom, the state
of `CityMap.light_state` at the camera's timestamp. Everything the simulated ego stops for
is drawn: red lights (these lamps), pedestrians on crossings and lead vehicles (boxes). Every polygon is
clipped against the near plane in camera coordinates before projection, so a point
P in the ego frame lands at pixel K @ R^T (P - t) of the calibrated camera (R, t the
camera-to-ego rotation and translation): the test in tests/test_synth.py checks it.
Lighting and palette differ per city (overcast Boston, sunny Singapore).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data.synth_map import LANE_W, CityMap, offset, polyline_frame, resample

NEAR = 0.3  # metres: near clipping plane


@dataclass(frozen=True)
class Look:
    sky_top: tuple
    sky_horizon: tuple
    ground: tuple
    walkway: tuple
    road: tuple
    carpark: tuple
    marking: tuple
    centre_line: tuple
    light_dir: tuple      # towards the light, world frame
    ambient: float
    diffuse: float
    tint: tuple           # multiplies every object colour
    haze: float           # metres at which objects fade half-way into the horizon colour
    car_palette: tuple


LOOKS = {
    "boston": Look(sky_top=(150, 165, 185), sky_horizon=(205, 210, 215), ground=(112, 116, 104),
                   walkway=(168, 167, 162), road=(88, 89, 92), carpark=(110, 110, 112), marking=(232, 232, 226),
                   centre_line=(222, 182, 45), light_dir=(0.3, 0.4, 0.87), ambient=0.62, diffuse=0.38,
                   tint=(0.97, 0.99, 1.03), haze=260.0,
                   car_palette=((40, 42, 46), (200, 202, 205), (140, 142, 146), (30, 50, 90), (120, 20, 25),
                                (230, 230, 228))),
    "singapore": Look(sky_top=(70, 135, 215), sky_horizon=(185, 210, 235), ground=(72, 122, 58),
                      walkway=(192, 178, 160), road=(68, 66, 64), carpark=(96, 92, 88), marking=(240, 240, 232),
                      centre_line=(240, 240, 232), light_dir=(-0.55, 0.35, 0.76), ambient=0.42, diffuse=0.72,
                      tint=(1.06, 1.0, 0.9), haze=420.0,
                      car_palette=((245, 245, 245), (190, 192, 196), (170, 30, 35), (20, 20, 22), (60, 110, 170),
                                   (235, 200, 60))),
}

CLASS_COLOURS = {
    "vehicle.truck": (200, 120, 40), "vehicle.bus.rigid": (225, 200, 40), "vehicle.bus.bendy": (225, 170, 40),
    "vehicle.construction": (250, 185, 0), "vehicle.trailer": (150, 100, 60), "vehicle.motorcycle": (185, 30, 30),
    "vehicle.bicycle": (30, 150, 205), "vehicle.emergency.police": (25, 30, 120),
    "vehicle.emergency.ambulance": (250, 250, 250), "human.pedestrian.adult": (225, 115, 150),
    "human.pedestrian.child": (240, 150, 190), "human.pedestrian.construction_worker": (255, 140, 20),
    "human.pedestrian.police_officer": (30, 40, 110), "human.pedestrian.personal_mobility": (170, 90, 200),
    "human.pedestrian.stroller": (120, 60, 160), "human.pedestrian.wheelchair": (100, 100, 170),
    "movable_object.barrier": (235, 235, 235), "movable_object.trafficcone": (255, 105, 0),
    "movable_object.debris": (120, 90, 60), "movable_object.pushable_pullable": (90, 90, 200),
    "static_object.bicycle_rack": (125, 125, 125), "animal": (140, 100, 60),
}

# traffic lights: (w, l, h) sizes, heights of the centres (m), colours
LIGHT_POLE = ((0.18, 0.18, 2.7), 1.35, (120, 122, 125))
LIGHT_HOUSING = ((0.6, 0.35, 1.5), 3.4, (32, 33, 36))
LIGHT_LAMP = (0.5, 0.06, 0.42)                        # one lit lamp, just in front of the housing
LAMP_Z = {0: 3.85, 1: 3.4, 2: 2.95}                   # light_state -> lamp centre height: red, amber, green
LAMP_RGB = {0: (255, 35, 25), 1: (255, 170, 0), 2: (40, 235, 95)}

# box faces as corner indices (corners: x +-l/2, y +-w/2, z 0..h), outward normals in the box frame
_CORNERS = np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
                    float)
_FACES = [([0, 1, 5, 4], (1, 0, 0)), ([2, 3, 7, 6], (-1, 0, 0)), ([3, 0, 4, 7], (0, 1, 0)),
          ([1, 2, 6, 5], (0, -1, 0)), ([4, 5, 6, 7], (0, 0, 1)), ([0, 3, 2, 1], (0, 0, -1))]


def clip_near(P: np.ndarray, near: float = NEAR) -> np.ndarray:
    """Sutherland-Hodgman clip of a planar polygon (M,3) in camera coordinates to z >= near."""
    out = []
    M = len(P)
    for i in range(M):
        a, b = P[i], P[(i + 1) % M]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


def box_corners(centre: np.ndarray, size_wlh: np.ndarray, yaw: float) -> np.ndarray:
    """(8,3) corners of a box (centre at half height, nuScenes size w, l, h) in its parent frame."""
    w, l, h = size_wlh
    c = _CORNERS * [l / 2, w / 2, h]
    cs, sn = np.cos(yaw), np.sin(yaw)
    R = np.array([[cs, -sn, 0], [sn, cs, 0], [0, 0, 1]])
    return c @ R.T + np.asarray(centre) - [0, 0, h / 2]


def light_boxes(cm: CityMap) -> tuple:
    """Poles and housings of every traffic light of a city, the solid part a lidar also sees:
    (centres (2L, 3) world, box centre at half height; sizes (2L, 3) w, l, h; yaws (2L,); rgbs (2L, 3))."""
    lt = cm.traffic_lights()
    face = lt["heading"] + np.pi                                     # the lamps look this way
    f = np.stack([np.cos(face), np.sin(face)], axis=1)               # (L, 2) towards the traffic
    n = len(face)
    (ps, pz, pc), (hs, hz, hc) = LIGHT_POLE, LIGHT_HOUSING
    centres = np.concatenate([np.c_[lt["xy"] - 0.1 * f, np.full(n, pz)], np.c_[lt["xy"], np.full(n, hz)]])
    sizes = np.array([ps] * n + [hs] * n, float).reshape(-1, 3)
    rgbs = np.array([pc] * n + [hc] * n, float).reshape(-1, 3)
    return centres.reshape(-1, 3), sizes, np.concatenate([face, face]), rgbs


def sim_boxes(sim, k: int) -> tuple:
    """The objects present at keyframe k: (indices (n,), centres (n, 3) world at half height,
    sizes (n, 3) w, l, h, yaws (n,)), standing on the ground z = 0."""
    n = np.nonzero(sim.present[k])[0]
    centres = np.concatenate([sim.xy[k, n], sim.size[n, 2:3] / 2], axis=1)
    return n, centres, sim.size[n], sim.yaw[k, n]


class SceneRenderer:
    """Renders the six camera views of a city map plus one scene's objects."""

    def __init__(self, cm: CityMap, rig: dict, image_size: tuple):
        self.cm = cm
        self.rig = rig
        self.W, self.H = image_size
        self.look = LOOKS[cm.cfg.city]
        self.layers = _ground_layers(cm, self.look)  # [(colour, (M,2))] in draw order
        self._centres = np.array([p.mean(0) for _, p in self.layers])
        self._radii = np.array([np.linalg.norm(p - p.mean(0), axis=1).max() for _, p in self.layers])
        n = np.array([len(p) for _, p in self.layers])
        self._start = np.concatenate([[0], np.cumsum(n)])  # polygon i = vertices start[i]:start[i+1]
        v = np.concatenate([p for _, p in self.layers])
        self._verts = np.concatenate([v, np.zeros((len(v), 1))], axis=1)  # (V, 3), z = 0
        self._sky = self._sky_image()
        # half-angle tangents of each camera's horizontal field of view (for culling)
        self._tanx = {ch: max(cam["K"][0, 2], self.W - cam["K"][0, 2]) / cam["K"][0, 0] for ch, cam in rig.items()}
        self._lights = cm.traffic_lights()
        self._light_static = light_boxes(cm)

    def light_lamps(self, t: float) -> tuple:
        """The lit lamp of every traffic light at time t (s since the scene's first keyframe):
        (centres (L, 3) world, sizes, yaws, rgbs, states (L,))."""
        lt = self._lights
        state = self.cm.light_state(lt["node"], lt["approach"], float(t))
        face = lt["heading"] + np.pi
        f = np.stack([np.cos(face), np.sin(face)], axis=1)
        d = LIGHT_HOUSING[0][1] / 2 + LIGHT_LAMP[1] / 2 + 0.01
        z = np.array([LAMP_Z[int(k)] for k in state], float).reshape(-1)
        centres = np.c_[lt["xy"] + d * f, z]
        sizes = np.broadcast_to(np.array(LIGHT_LAMP, float), (len(face), 3))
        rgbs = np.array([LAMP_RGB[int(k)] for k in state], float).reshape(-1, 3)
        return centres, sizes, face, rgbs, state

    def _sky_image(self):
        from PIL import Image

        top, hor = np.array(self.look.sky_top, float), np.array(self.look.sky_horizon, float)
        f = np.linspace(0, 1, self.H)[:, None] ** 0.7
        col = (top * (1 - f) + hor * f).astype(np.uint8)  # (H, 3)
        arr = np.broadcast_to(col[:, None, :], (self.H, self.W, 3)).copy()
        return Image.fromarray(arr, "RGB")

    def world_to_cam(self, channel: str, pose: tuple) -> tuple[np.ndarray, np.ndarray]:
        """(R_wc (3,3), camera centre (3,) world): p_cam = (p_world - c) @ R_wc."""
        x, y, yaw = pose
        cam = self.rig[channel]
        cs, sn = np.cos(yaw), np.sin(yaw)
        R_we = np.array([[cs, -sn, 0], [sn, cs, 0], [0, 0, 1]])  # ego -> world
        R_wcam = R_we @ cam["R"]  # camera -> world
        c = np.array([x, y, 0.0]) + R_we @ cam["t"]
        return R_wcam, c

    def project(self, channel: str, pose: tuple, pts_world: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N,2) and depth (N,) of world points (N,3) (no clipping)."""
        R, c = self.world_to_cam(channel, pose)
        P = (pts_world - c) @ R
        K = self.rig[channel]["K"]
        uv = P @ K.T
        return np.concatenate([uv[:, :2] / uv[:, 2:3], P[:, 2:3]], axis=1)

    def render(self, channel: str, pose: tuple, sim, k: int, t: float | None = None):
        """The view of `channel` with the ego at `pose` (x, y, yaw), sim's objects at keyframe k and
        the traffic lights at time t (s since the first keyframe; default: keyframe k's)."""
        # The caches hold the sim itself, not its id(): a freed scene's id can be the next scene's, and
        # an id-keyed cache then painted the new scene's objects in the old scene's colours (or failed
        # with an IndexError where the new scene had more objects).
        if getattr(self, "_box_sim", None) is not sim or self._box_k != k:
            if getattr(self, "_col_sim", None) is not sim:
                self._cols = np.array([self.colour(c, n) for n, c in enumerate(sim.cat)], float).reshape(-1, 3)
                self._col_sim = sim
            n, centres, sizes, yaws = sim_boxes(sim, k)
            self._boxes = (centres, sizes, yaws, self._cols[n])
            self._box_sim, self._box_k = sim, k
        t = float(sim.t[sim.key_steps[k]]) if t is None else float(t)
        return self.render_view(channel, pose, self._boxes, lights_t=t)

    def colour(self, cat: str, n: int) -> tuple:
        if cat == "vehicle.car":
            pal = self.look.car_palette
            base = pal[(n * 7919) % len(pal)]
        else:
            base = CLASS_COLOURS.get(cat, (160, 160, 160))
        return base

    def render_view(self, channel: str, pose: tuple, boxes: list, max_range: float = 90.0,
                    lights_t: float | None = None):
        """boxes: [(centre (3,) world, size (w,l,h), yaw, rgb)] or the tuple of their arrays;
        `lights_t`: draw the traffic lights in their state at that time (None: no lights)."""
        from PIL import ImageDraw

        img = self._sky.copy()
        dr = ImageDraw.Draw(img)
        R, c = self.world_to_cam(channel, pose)
        K = self.rig[channel]["K"]
        W, H = self.W, self.H
        tx = self._tanx[channel]
        sec = float(np.sqrt(1 + tx * tx))

        def in_view(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
            q = (np.concatenate([centres, np.zeros((len(centres), 1))], axis=1) - c) @ R
            return (q[:, 2] > NEAR - radii) & (np.abs(q[:, 0]) <= tx * q[:, 2] + radii * sec)

        def draw_cam(P: np.ndarray, fill):
            """Draw a planar polygon given in camera coordinates (M,3)."""
            z = P[:, 2]
            if (z < NEAR).all():
                return
            if (z < NEAR).any():
                P = clip_near(P)
                if len(P) < 3:
                    return
            uv = P @ K.T
            uv = uv[:, :2] / uv[:, 2:3]
            if uv[:, 0].max() < 0 or uv[:, 0].min() > W or uv[:, 1].max() < 0 or uv[:, 1].min() > H:
                return
            dr.polygon([tuple(q) for q in np.clip(uv, -1e5, 1e5).tolist()], fill=fill)

        # ground plane (its far edge makes the horizon), then the map's flat layers
        g = 600.0
        ground = np.array([[c[0] - g, c[1] - g, 0], [c[0] + g, c[1] - g, 0], [c[0] + g, c[1] + g, 0],
                           [c[0] - g, c[1] + g, 0]])
        draw_cam((ground - c) @ R, self.look.ground)
        sel = np.nonzero((np.linalg.norm(self._centres - c[:2], axis=1) - self._radii < max_range)
                         & in_view(self._centres, self._radii))[0]
        if len(sel):
            st, en = self._start[sel], self._start[sel + 1]
            counts = en - st
            gather = np.repeat(st - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(counts.sum())
            P_all = (self._verts[gather] - c) @ R  # (V_sel, 3) camera frame
            offs = np.concatenate([[0], np.cumsum(counts)[:-1]])
            zmin = np.minimum.reduceat(P_all[:, 2], offs)
            zmax = np.maximum.reduceat(P_all[:, 2], offs)
            uvw = P_all @ K.T
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = uvw[:, :2] / np.maximum(uvw[:, 2:3], 1e-9)
            umin, umax = np.minimum.reduceat(uv[:, 0], offs), np.maximum.reduceat(uv[:, 0], offs)
            vmin, vmax = np.minimum.reduceat(uv[:, 1], offs), np.maximum.reduceat(uv[:, 1], offs)
            front = zmin >= NEAR
            # fully in front: draw from the projected vertices unless off-screen or under a pixel
            vis_f = front & (umax >= 0) & (umin <= W) & (vmax >= 0) & (vmin <= H) & (
                (umax - umin) * (vmax - vmin) > 0.05)
            crossing = ~front & (zmax >= NEAR)  # straddles the near plane: clip first
            for q in np.nonzero(vis_f | crossing)[0].tolist():
                o, n = offs[q], counts[q]
                fill = self.layers[sel[q]][0]
                if vis_f[q]:
                    dr.polygon([tuple(t) for t in uv[o:o + n].tolist()], fill=fill)
                else:
                    draw_cam(P_all[o:o + n], fill)

        # objects and traffic lights, farthest first; each box's front faces, shaded (lamps: lit)
        if isinstance(boxes, list):  # [(centre, size, yaw, rgb)] -> arrays
            boxes = (np.array([b[0] for b in boxes], float).reshape(-1, 3), np.array([b[1] for b in boxes], float).reshape(-1, 3),
                     np.array([b[2] for b in boxes], float), np.array([b[3] for b in boxes], float).reshape(-1, 3))
        centres, sizes, yaws, rgbs = boxes
        lit = np.zeros(len(centres), bool)
        if lights_t is not None and len(self._lights["node"]):
            lamps = self.light_lamps(lights_t)[:4]
            parts = list(zip(boxes, self._light_static, lamps))
            centres, sizes, yaws, rgbs = (np.concatenate(p) for p in parts)
            lit = np.r_[lit, np.zeros(len(self._light_static[0]), bool), np.ones(len(lamps[0]), bool)]
        if len(centres) == 0:
            return img
        dist = np.linalg.norm(centres[:, :2] - c[:2], axis=1)
        radii = 0.5 * np.linalg.norm(sizes, axis=1)
        keep = np.nonzero((dist < max_range) & in_view(centres[:, :2], radii))[0]
        if not len(keep):
            return img
        keep = keep[np.argsort(-dist[keep], kind="stable")]
        cs, sn = np.cos(yaws[keep]), np.sin(yaws[keep])
        w, l, h = sizes[keep, 0], sizes[keep, 1], sizes[keep, 2]
        loc = _CORNERS[None] * np.stack([l / 2, w / 2, h], axis=1)[:, None, :]  # (B, 8, 3) box frame
        corners = np.stack([cs[:, None] * loc[..., 0] - sn[:, None] * loc[..., 1],
                            sn[:, None] * loc[..., 0] + cs[:, None] * loc[..., 1], loc[..., 2]], axis=2)
        corners = corners + (centres[keep] - np.stack([0 * h, 0 * h, h / 2], axis=1))[:, None, :]
        Pc = (corners - c) @ R  # (B, 8, 3) camera frame
        uvw = Pc @ K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[..., :2] / np.maximum(uvw[..., 2:3], 1e-9)  # (B, 8, 2)
        fidx = np.array([f for f, _ in _FACES])  # (6, 4)
        fn = np.array([n for _, n in _FACES], float)  # (6, 3) box frame
        n_w = np.stack([cs[:, None] * fn[None, :, 0] - sn[:, None] * fn[None, :, 1],
                        sn[:, None] * fn[None, :, 0] + cs[:, None] * fn[None, :, 1],
                        np.broadcast_to(fn[None, :, 2], (len(keep), 6))], axis=2)  # (B, 6, 3) world
        to_face = corners[:, fidx[:, 0], :] - c  # (B, 6, 3)
        facing = (n_w * to_face).sum(2) < 0  # (B, 6) front faces
        L = np.array(self.look.light_dir, float)
        L /= np.linalg.norm(L)
        shade = self.look.ambient + self.look.diffuse * np.clip(n_w @ L, 0, None)  # (B, 6)
        haze = (dist[keep] / (dist[keep] + self.look.haze))[:, None, None]
        hor = np.array(self.look.sky_horizon, float)
        shade = np.where(lit[keep][:, None], 1.0, shade)
        tint = np.where(lit[keep][:, None], 1.0, np.array(self.look.tint)[None])[:, None, :]  # (B, 1, 3)
        col = np.clip(rgbs[keep][:, None, :] * tint * shade[..., None], 0, 255)
        col = (col * (1 - haze) + hor * haze).astype(int)  # (B, 6, 3)
        zmin_face = Pc[:, :, 2][:, fidx].min(2)  # (B, 6)
        for b, f in zip(*np.nonzero(facing)):
            fill = tuple(col[b, f].tolist())
            if zmin_face[b, f] >= NEAR:
                q = uv[b, fidx[f]]
                if q[:, 0].max() < 0 or q[:, 0].min() > W or q[:, 1].max() < 0 or q[:, 1].min() > H:
                    continue
                dr.polygon([tuple(t) for t in q.tolist()], fill=fill)
            else:
                draw_cam(Pc[b, fidx[f]], fill)
        return img


def _ground_layers(cm: CityMap, look: Look) -> list:
    """Flat map polygons (colour, (M,2) world xy) in painter's order."""
    layers = []
    for wk in cm.walkways:
        layers.append((look.walkway, wk["polygon"]))
    for nd in cm.nodes:  # corner pavement under the intersections' edges
        layers.append((look.walkway, _grow(nd["polygon"], cm.cfg.sidewalk_w)))
    for cp in cm.carparks:
        layers.append((look.carpark, cp["polygon"]))
    for sg in cm.segments:
        layers.append((look.road, sg["polygon"]))
    for nd in cm.nodes:
        layers.append((look.road, nd["polygon"]))
    for cr in cm.crossings:  # zebra: stripes across the road, 0.5 m wide every 1 m
        A, B, C, D = cr["polygon"][0], cr["polygon"][1], cr["polygon"][-2], cr["polygon"][-1]
        n = int(np.linalg.norm(D - A) // 1.0)
        for i in range(n):
            f0, f1 = (i + 0.25) / n, (i + 0.75) / n
            layers.append((look.marking, np.array([A + f0 * (D - A), B + f0 * (C - B), B + f1 * (C - B),
                                                    A + f1 * (D - A)])))
    for sl in cm.stop_lines:
        layers.append((look.marking, sl["polygon"]))
    for dv in cm.dividers:
        p = dv["pts"]
        if dv["kind"] == "road_divider":
            if cm.cfg.city == "boston":  # double yellow
                for o in (-0.18, 0.18):
                    layers.append((look.centre_line, _band(offset(p, o), 0.12)))
            else:
                layers.append((look.centre_line, _band(p, 0.15)))
        else:  # dashed white: 3 m on, 6 m off
            s, _, _ = polyline_frame(p)
            for a in np.arange(1.0, s[-1] - 3.0, 9.0):
                layers.append((look.marking, _band(resample(p, a, a + 3.0, 3.0), 0.12)))
    # kerbside parking strip edge lines (Boston)
    if cm.cfg.parking_w > 0:
        for sg in cm.segments:
            for sgn in (1, -1):
                layers.append((look.marking, _band(offset(sg["centre"], sgn * sg["n_lanes"] * LANE_W), 0.1)))
    return layers


def _band(p: np.ndarray, width: float) -> np.ndarray:
    return np.concatenate([offset(p, -width / 2), offset(p, width / 2)[::-1]])


def _grow(poly: np.ndarray, d: float) -> np.ndarray:
    c = poly.mean(0)
    v = poly - c
    n = np.linalg.norm(v, axis=1, keepdims=True)
    return c + v * (n + d) / np.maximum(n, 1e-6)
