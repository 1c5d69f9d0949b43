"""Pillow renderer of the synthetic world: honest pinhole geometry for each camera.

A view is drawn back to front: sky (a gradient), the ground plane, walkways, carparks,
roads and intersections, crossings (zebra stripes), lane and road dividers and stop
lines (all flat polygons at z = 0), then the objects as shaded 3D boxes coloured by
class, farthest first (painter's algorithm), back faces culled. Every polygon is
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

    def render(self, channel: str, pose: tuple, sim, k: int):
        """The view of `channel` with the ego at `pose` (x, y, yaw) and sim's objects at keyframe k."""
        ok = sim.present[k]
        idx = np.nonzero(ok)[0]
        boxes = [(np.array([*sim.xy[k, n], sim.size[n, 2] / 2]), sim.size[n], float(sim.yaw[k, n]),
                  self._colour(sim.cat[n], n)) for n in idx]
        return self.render_view(channel, pose, boxes)

    def _colour(self, cat: str, n: int) -> tuple:
        if cat == "vehicle.car":
            pal = self.look.car_palette
            base = pal[(n * 7919) % len(pal)]
        else:
            base = CLASS_COLOURS.get(cat, (160, 160, 160))
        return base

    def render_view(self, channel: str, pose: tuple, boxes: list, max_range: float = 90.0):
        """boxes: [(centre (3,) world, size (w,l,h), yaw, rgb)]."""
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
            o = 0
            for i, n in zip(sel.tolist(), counts.tolist()):
                draw_cam(P_all[o:o + n], self.layers[i][0])
                o += n

        # objects, farthest first; each box's front faces, shaded
        if not boxes:
            return img
        L = np.array(self.look.light_dir, float)
        L /= np.linalg.norm(L)
        tint = np.array(self.look.tint)
        hor = np.array(self.look.sky_horizon, float)
        centres = np.array([b[0][:2] for b in boxes])
        radii = np.array([0.5 * float(np.linalg.norm(b[1])) for b in boxes])
        dist = np.linalg.norm(centres - c[:2], axis=1)
        keep = np.nonzero((dist < max_range) & in_view(centres, radii))[0]
        for j in keep[np.argsort(-dist[keep], kind="stable")].tolist():
            centre, size, yaw, rgb = boxes[j]
            d = float(dist[j])
            corners = box_corners(centre, size, yaw)
            Pc = (corners - c) @ R  # (8, 3)
            cs, sn = np.cos(yaw), np.sin(yaw)
            haze = d / (d + self.look.haze)
            for face, nrm in _FACES:
                n_w = np.array([cs * nrm[0] - sn * nrm[1], sn * nrm[0] + cs * nrm[1], nrm[2]])
                if np.dot(n_w, corners[face[0]] - c) >= 0:  # back face
                    continue
                shade = self.look.ambient + self.look.diffuse * max(0.0, float(n_w @ L))
                col = np.clip(np.array(rgb) * tint * shade, 0, 255) * (1 - haze) + hor * haze
                draw_cam(Pc[face], tuple(int(v) for v in col))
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
