"""Closed-loop driving in the synthetic world, scored as the CARLA leaderboard / Bench2Drive do.

Routes: `make_routes(n, seed)` draws n routes per city from scenes of the batch simulator with
seeds `[seed, city, j, 20]`, a stream no training scene uses (the synthetic dataset's scene i
is `[seed, i, 0]`), keeping those whose route (the log's ego path over `route_s` seconds) is
at least 30 m long (1.5 m per second for routes under 20 s) and has a traffic light on it or
within 30 m after its end (the light the route ends at). A route runs in `data.synth_world.World`.

At each keyframe (2 Hz) the planner gets the sample open loop would give it, built by the same
code: the world writes the ego pose records (data/synth.py's functions) and renders the six
cameras from the ego's actual pose; `SampleBuilder` turns them into the samples-table values
(`data.ego_status.past_ego_motion` for ego_status / can_bus / history, `command_ids` for the
route's command, `cam2ego_transforms` for the cameras) and `vlp.model.data.sample_item` /
`DrivingDataset.__getitem__` / `collate` into the model's batch (JPEG-encoded at the dataset's
quality and decoded with the training decoder). The plan (the command's 6 waypoints) is tracked
for 0.5 s, then the next keyframe. A trained run's planner (`RunPlanner`) does not run a history
frame through the cameras again when an earlier step did (its image features, or in camera-only its
BEV, are kept: the same tensors, so the same plan), and a blind twin gets blank images instead of
rendered ones (it reads no pixel). Each step's time is split into render / inputs / model / sim,
wall and process CPU (`summarise`).

Scores (docs/metrics.md "Closed loop"): per route, driving score = 100 x route completion x the
product of the penalty factors of its infractions (PENALTY); overall, the mean driving score,
the mean route completion and the success rate (routes completed with no infraction).
"""
from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from data.ego_status import past_ego_motion
from data.geometry import make_transform, quat_to_matrix
from data.synth import CAMERAS as SYNTH_CAMERAS, camera_calibration, jpeg_bytes, route_commands
from data.synth_map import build_city
from data.synth_world import INFRACTIONS, PLAN_DT, World, WorldConfig
from data.tables.cameras import cam2ego_transforms
from data.tables.config import TablesConfig
from data.tables.samples import command_ids
from vlp.core.contracts import COMMANDS
from vlp.core.errors import VLPError
from vlp.core.fileio import atomic_path
from vlp.core.log import get_logger, progress as progress_bar
from vlp.eval.baselines import EgoMLPConfig, const_velocity, ego_mlp_features, ego_mlp_full_features, train_ego_mlp
from vlp.eval.metrics import table_column
from vlp.model.config import Config, regime_of
from vlp.model.data import (CAMERAS, DrivingDataset, collate, history_indices, load_table, resolve_samples,
                            sample_item, to_device)
from vlp.model.band import BAND_CHANNEL, band_geometry, decode_band
from vlp.model.image_cache import decode_resized
from vlp.train.infer import load_model

logger = get_logger(__name__)

# CARLA leaderboard 2.0 / Bench2Drive penalty factors; an infraction kind missing here has no
# factor (it ends the route or removes distance from the completion instead, as on the leaderboard)
PENALTY = {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65, "red_light": 0.70}
ROUTE_ENDING = ("route_deviation", "stuck", "timeout")
CITIES = ("boston-seaport", "singapore-onenorth")
ROUTE_STREAM = 20  # the last entry of a route's seed: no training scene's seed has four entries


def driving_score(completion: float, counts: dict) -> float:
    """100 x completion x prod(PENALTY[kind] ** count)."""
    f = 1.0
    for kind, n in counts.items():
        f *= PENALTY.get(kind, 1.0) ** int(n)
    return 100.0 * float(completion) * f


def is_success(ended_by: str, counts: dict) -> bool:
    """Completed with no infraction (collisions not at fault do not count)."""
    return ended_by == "completed" and not any(counts.get(k, 0) for k in INFRACTIONS)


@dataclass
class Route:
    index: int
    location: str
    seed: tuple
    info: dict


def make_routes(n_per_city: int, seed: int, cities=CITIES, wcfg: WorldConfig = WorldConfig(),
                max_tries: int = 50) -> list[Route]:
    """n routes per city (see the module docstring), in city order."""
    routes = []
    for ci, loc in enumerate(cities):
        cm = build_city(loc)
        world = World(cm, wcfg)
        got, j = 0, 0
        while got < n_per_city:
            if j >= max_tries * max(n_per_city, 1):
                raise VLPError(f"drive: found only {got} of {n_per_city} routes with a light in {loc} "
                               f"after {j} scenes")
            key = (int(seed), ci, j, ROUTE_STREAM)
            j += 1
            info = world.reset(key).info()
            if info["length_m"] >= min(30.0, 1.5 * wcfg.route_s) and info["lights"] >= 1:
                routes.append(Route(len(routes), loc, key, info))
                got += 1
    return routes


# --------------------------------------------------------------------------- the model's inputs


def reads_pixels(mc) -> bool:
    """Whether a model's output depends on the camera pixels: not for the blind twins (`model.blind`
    removes the camera branch, `model.images=false` zeroes the images), which the closed loop then
    gives blank images of the same shape instead of rendering the cameras."""
    return bool(mc.images) and not mc.blind


class SampleBuilder:
    """The open-loop sample of each keyframe of one route, from the world's records (module docstring)."""

    def __init__(self, cfg, world: World, with_images: bool, jpeg_quality: int = 88):
        self.cfg, self.world, self.with_images, self.quality = cfg, world, with_images, jpeg_quality
        self.tcfg = TablesConfig()
        calib = {ch: camera_calibration("", "", cam) for ch, cam in world.rig.items()}
        assert set(CAMERAS) == set(SYNTH_CAMERAS)
        self.channels = CAMERAS
        self.K = np.array([calib[ch]["camera_intrinsic"] for ch in CAMERAS], np.float32)  # as the cameras table reads them
        self.s2e_q = np.array([calib[ch]["rotation"] for ch in CAMERAS], np.float64)
        self.s2e_t = np.array([calib[ch]["translation"] for ch in CAMERAS], np.float64)
        self.wh = np.array([world.image_size] * len(CAMERAS), np.float64)
        mc = cfg.model
        # a model that reads no pixel (reads_pixels) gets blank images where open loop would decode the files
        self.blank = None if reads_pixels(mc) else np.zeros((len(CAMERAS), 3, mc.image_h, mc.image_w), np.uint8)
        self.band_geom = self.blank_band = None
        if mc.front_band:  # CAM_FRONT's horizon band, placed as DrivingDataset places it (from the same calibration)
            f = CAMERAS.index(BAND_CHANNEL)
            self.band_geom = band_geometry(self.K[f], self.wh[f, 0], self.wh[f, 1], float(self.s2e_t[f, 2]), mc.front_band_w)
            H, r0, r1 = self.band_geom
            self.blank_band = None if reads_pixels(mc) else np.zeros((3, r1 - r0, mc.front_band_w), np.uint8)
        # the model's inputs only: no depth or stop target (training losses'; the closed loop has no lidar sweep)
        self.ds_cfg = replace(cfg, train=replace(cfg.train, w_depth=0.0, w_stop=0.0))
        self.frames: list = []  # Keyframe
        self.items: list = []   # SampleIndex

    def add(self, kf) -> object:
        """The SampleIndex of keyframe `kf` (the latest), its past the keyframes added before."""
        self.frames.append(kf)
        n = len(self.frames)
        t = np.array([f.lidar_pose["translation"] for f in self.frames], np.float64)
        q = np.array([f.lidar_pose["rotation"] for f in self.frames], np.float64)
        R = quat_to_matrix(q)
        ts = np.array([f.timestamp for f in self.frames], np.int64)
        prev = np.arange(n) - 1
        tc = self.tcfg
        ego = past_ego_motion(t, R, ts, np.zeros(n, np.int64), prev, np.zeros((0, 3)), np.zeros((0, 3, 3)),
                              np.zeros(0, np.int64), np.zeros(0, np.int64), hist_steps=tc.hist_steps,
                              min_gap=tc.status_min_gap, max_dt=tc.max_time_diff)
        if self.cfg.data.command == "route":  # the route's turn at its next junction (data/synth.py's rule)
            cmd = COMMANDS.index(route_commands(self.world.cm, self.world.log.routes[0],
                                                np.array([[self.world.x, self.world.y]]))[0])
        else:  # VAD's rule on where the route goes in the next 3 s
            p = self.world.route_command_point()
            y = (R[-1][:2, :2].T @ (p - t[-1, :2]))[1]
            cmd = int(command_ids(np.array([y]), tc.command_threshold)[0])
        cam_q = np.array([kf.camera_poses[ch]["rotation"] for ch in self.channels], np.float64)
        cam_t = np.array([kf.camera_poses[ch]["translation"] for ch in self.channels], np.float64)
        cam2ego = cam2ego_transforms(self.s2e_q, self.s2e_t, cam_q, cam_t, np.broadcast_to(R[-1], (6, 3, 3)),
                                     np.broadcast_to(t[-1], (6, 3)))
        # each camera through the JPEG round trip once: the images and (model.front_band) CAM_FRONT's band
        jpegs = {ch: jpeg_bytes(kf.images[ch], self.quality) for ch in self.channels} if self.with_images and kf.images else None
        pixels = self._pixels(jpegs) if jpegs else self.blank
        mc = self.cfg.model
        status = ego.ego_status[-1].astype(np.float32)
        if regime_of(mc) == "camera-only":  # as DrivingDataset: no ego pose reaches the model
            status = np.zeros_like(status)
            cam2ego = make_transform(self.s2e_q, self.s2e_t)  # the static calibration (static_cam2ego's)
        item = sample_item(mc, f"drive-{kf.timestamp}", [f"memory:{ch}" for ch in self.channels], self.K,
                           self.wh[:, 0], self.wh[:, 1], cam2ego, np.zeros((mc.fut_steps, 2), np.float32),
                           np.zeros(mc.fut_steps, bool), cmd, status,
                           make_transform(q[-1], t[-1]), self.items[-1].token if self.items else "",
                           ego.can_bus[-1].astype(np.float32) if mc.use_can_bus else np.zeros(9, np.float32),
                           ego.hist_traj[-1].astype(np.float32) if mc.use_ego_hist else np.zeros((4, 2), np.float32),
                           ego.hist_mask[-1] if mc.use_ego_hist else np.zeros(4, bool), pixels=pixels)
        if mc.front_band:
            item.band = self._band(jpegs[BAND_CHANNEL]) if jpegs else self.blank_band
        item.can_bus_full = ego.can_bus[-1].astype(np.float32)  # for ego-mlp-full (not a model input)
        item.hist_full = (ego.hist_traj[-1].astype(np.float32), ego.hist_mask[-1])
        self.items.append(item)
        return item

    def _pixels(self, jpegs: dict) -> np.ndarray:
        mc = self.cfg.model
        out = np.empty((len(self.channels), 3, mc.image_h, mc.image_w), np.uint8)
        for n, ch in enumerate(self.channels):
            out[n] = decode_resized(io.BytesIO(jpegs[ch]), mc.image_h, mc.image_w)
        return out

    def _band(self, jpeg: bytes) -> np.ndarray:
        H, r0, r1 = self.band_geom
        return decode_band(io.BytesIO(jpeg), self.cfg.model.front_band_w, H, r0, r1)

    def batch(self) -> dict:
        """The collated batch of the latest sample (its history from the earlier ones)."""
        keep = self.items[-(self.cfg.model.history + 1):]
        ds = DrivingDataset(self.ds_cfg, "", use_alp=False, use_slp=False, items=keep, verbose=False)
        ds.cache_enabled = False
        return collate([ds[len(ds) - 1]])

    def history_tokens(self) -> list:
        """The tokens of the latest sample's K history frames, most recent first, as `batch()` picks them."""
        keep = self.items[-(self.cfg.model.history + 1):]
        return [keep[j].token for j in history_indices(keep, self.cfg.model.history)[-1]]


# --------------------------------------------------------------------------- planners


class Planner:
    name = ""
    needs_images = False
    cfg = None  # the vlp Config whose model inputs are built

    def plan(self, world: World, builder: SampleBuilder) -> np.ndarray:
        raise NotImplementedError


class ExpertPlanner(Planner):
    """The simulator's own IDM driver with privileged state (World.expert_plan)."""
    name = "expert"

    def plan(self, world, builder):
        return world.expert_plan()


class ConstVelPlanner(Planner):
    name = "const-vel"

    def plan(self, world, builder):
        return const_velocity(builder.items[-1].ego_status[None])[0]


class EgoMLPPlanner(Planner):
    """The ego-status MLPs of vlp/eval/baselines.py (`ego-mlp`; `full`: `ego-mlp-full`, every ego input
    the camera+ego model gets), trained on WORK's train split with the same features, which the closed
    loop computes by the same functions from its in-memory samples rows."""

    def __init__(self, work, full: bool = False, train_split: str = "train", progress: bool = False):
        self.name = "ego-mlp-full" if full else "ego-mlp"
        self.full = full
        samples = load_table(work, "samples")
        rows = resolve_samples(samples, train_split)
        fut = table_column(samples, "ego_fut_traj", (6, 2)).astype(np.float32)[rows]
        mask = table_column(samples, "ego_fut_mask", (6,)).astype(bool)[rows] & np.isfinite(fut).all(-1)
        self.model = train_ego_mlp(self._features(samples)[rows], fut, mask, EgoMLPConfig(), progress=progress)

    def _features(self, samples) -> np.ndarray:
        if self.full:
            return ego_mlp_full_features(samples)
        return ego_mlp_features(np.nan_to_num(table_column(samples, "ego_status", (6,)).astype(np.float32)),
                                table_column(samples, "command_id").astype(np.int64))

    def plan(self, world, builder):
        items = builder.items[-2:]  # the sample and its previous keyframe (the full MLP reads its CAN bus)
        rows = {"ego_status": np.stack([it.ego_status for it in items]).astype(np.float32),
                "command_id": np.array([it.command for it in items], np.int64),
                "can_bus": np.stack([it.can_bus_full for it in items]),
                "ego_hist_traj": np.stack([it.hist_full[0] for it in items]),
                "ego_hist_mask": np.stack([it.hist_full[1] for it in items]),
                "sample_token": np.array([it.token for it in items]), "prev_sample_token": np.array([it.prev for it in items])}
        return self.model.predict(self._features(rows)[-1:])[0]


class RunPlanner(Planner):
    """A trained run's driving model (vlp.train.infer.load_model), the route command's trajectory.

    `reuse` (default on): a history frame that was the current frame of an earlier planning step of the
    route is not run through the cameras again. Its `image_features` (backbone + depth net: they depend
    on the pixels alone) are kept from that step; with `align_history` off (camera-only) its whole BEV is,
    since the history frame then enters in its own ego frame with its own inputs. In eval mode the kept
    tensors are the ones recomputing gives, so the plan is the same bit for bit (tests/test_drive.py).
    A model that reads no pixel (`reads_pixels`: the blind twins) gets blank images, no cameras rendered."""
    needs_images = True

    def __init__(self, run_dir, device: str = "cpu", checkpoint=None, reuse: bool = True):
        from vlp.model import precision as P

        self.model, self.cfg = load_model(run_dir, device, checkpoint=checkpoint)
        self.device = device
        self.prec = P.resolve(self.cfg.train.precision, device)
        self.name = f"run:{run_dir}"
        self.needs_images = reads_pixels(self.cfg.model)
        self.reuse = reuse
        self._frames = (None, {})  # (the route's SampleBuilder, {token: (frame_feats, frame_bev)})

    def plan(self, world, builder):
        import torch

        from vlp.model import precision as P
        from vlp.model.model import select_command

        batch = to_device(builder.batch(), self.device)
        with torch.inference_mode(), P.autocast(self.prec, self.device):
            if self.reuse:
                self._reuse(builder, batch)
            out = self.model(batch, keep_frame=self.reuse)
            if self.reuse:
                self._keep(builder, batch, out)
        return select_command(out["traj"], batch["command"]).float().cpu().numpy()[0]

    def _reuse(self, builder, batch: dict) -> None:
        """Put the kept parts of the history frames into `batch` (all K kept, else none)."""
        import torch

        from vlp.model.model import stack_history

        owner, kept = self._frames
        if owner is not builder:  # a new route: its tokens start again at t = 0
            self._frames = (builder, {})
            return
        toks = builder.history_tokens()
        if not toks or not all(t in kept for t in toks):
            return
        if not self.cfg.model.align_history:
            batch["hist_bev"] = stack_history(torch.cat([kept[t][1] for t in toks]), 1, len(toks))  # (1, K*C, H, W)
        elif kept[toks[0]][0] is not None:
            batch["hist_feats"] = torch.cat([kept[t][0] for t in toks])  # (K*N, D + C_img, fH, fW)

    def _keep(self, builder, batch: dict, out: dict) -> None:
        _, kept = self._frames
        kept[batch["sample_token"][0]] = (out["frame_feats"], out["frame_bev"])
        live = {it.token for it in builder.items[-self.cfg.model.history:]} if self.cfg.model.history else set()
        for t in [t for t in kept if t not in live]:  # only the frames a later step's history can name
            del kept[t]


def _default_cfg():
    return Config()


# --------------------------------------------------------------------------- the loop

PREROLL = 4  # keyframes before t = 0 (the log's drive) that give the first sample its past


def drive_route(planner: Planner, route: Route, wcfg: WorldConfig, image_size: tuple, gif: bool = False) -> dict:
    """One route in closed loop -> its row (scores, infractions, timings)."""
    cm = build_city(route.location)
    world = World(cm, wcfg, image_size).reset(route.seed)
    cfg = planner.cfg or _default_cfg()
    images = planner.needs_images
    builder = SampleBuilder(cfg, world, images)
    times = {"render": 0.0, "model": 0.0, "sim": 0.0, "inputs": 0.0}
    cpu = {"render": 0.0, "model": 0.0, "sim": 0.0, "inputs": 0.0}  # time.process_time (all threads); model includes inputs
    frames = []
    hist_img = images and cfg.model.history > 0
    for j in range(PREROLL, 0, -1):  # the past: the log's ego (images only where the history reads them)
        builder.add(world.sensors(-PLAN_DT * j, images=hist_img and j <= cfg.model.history))
    steps = 0
    while not world.done:
        r0, c0 = world.timings["render"], time.process_time()
        kf = world.sensors(images=images or gif)
        times["render"] += world.timings["render"] - r0
        c1 = time.process_time()
        t0 = time.perf_counter()
        builder.add(kf)
        t1, c2 = time.perf_counter(), time.process_time()
        plan = np.asarray(planner.plan(world, builder), np.float64).reshape(-1, 2)
        t2, c3 = time.perf_counter(), time.process_time()
        if not np.isfinite(plan).all():
            raise VLPError(f"drive: planner {planner.name} returned a non-finite plan on route {route.index}")
        s0 = world.timings["sim"]
        world.step(plan)
        times["sim"] += world.timings["sim"] - s0
        c4 = time.process_time()
        times["inputs"] += t1 - t0
        times["model"] += t2 - t1
        for k, a, b in (("render", c0, c1), ("inputs", c1, c2), ("model", c1, c3), ("sim", c3, c4)):
            cpu[k] += b - a
        steps += 1
        if gif:
            frames.append(_gif_frame(world, kf, plan))
    counts = {k: 0 for k in INFRACTIONS}
    not_at_fault = 0
    for e in world.events:
        if e.kind in counts:
            counts[e.kind] += 1
        else:
            not_at_fault += 1
    comp = world.completion
    row = {
        "route": route.index, "location": route.location, "seed": list(route.seed), **route.info,
        "completion": round(comp, 6), "driving_score": driving_score(comp, counts),
        "success": is_success(world.ended_by, counts), "ended_by": world.ended_by, "seconds": round(world.t, 2),
        "steps": steps, **{k: counts[k] for k in INFRACTIONS}, "collision_not_at_fault": not_at_fault,
        "offroad_m": round(world.offroad_m, 2), "events": [e.as_dict() for e in world.events],
        "render_s": times["render"], "model_s": times["model"] + times["inputs"], "sim_s": times["sim"],
        "inputs_s": times["inputs"], **{f"{k}_cpu_s": v for k, v in cpu.items()},
    }
    if gif:
        row["_frames"] = frames
    return row


def drive(planner: Planner, routes: list[Route], wcfg: WorldConfig = WorldConfig(), image_size=(400, 225),
          gif_route: int | None = None, progress: bool = True) -> dict:
    """All routes -> {"routes": [row...], "summary": {...}}."""
    rows = []
    t0 = time.perf_counter()
    for r in progress_bar(routes, desc=f"drive {planner.name}", unit="route", disable=not progress):
        rows.append(drive_route(planner, r, wcfg, image_size, gif=(gif_route == r.index)))
    return {"routes": rows, "summary": summarise(rows, time.perf_counter() - t0)}


def summarise(rows: list[dict], wall_s: float = 0.0) -> dict:
    n = len(rows)
    km = sum(r["completion"] * r["length_m"] for r in rows) / 1000.0
    inf = {k: int(sum(r[k] for r in rows)) for k in INFRACTIONS}
    steps = max(1, sum(r["steps"] for r in rows))
    return {
        "routes": n, "driving_score": float(np.mean([r["driving_score"] for r in rows])) if n else float("nan"),
        "route_completion": 100.0 * float(np.mean([r["completion"] for r in rows])) if n else float("nan"),
        "success_rate": 100.0 * float(np.mean([r["success"] for r in rows])) if n else float("nan"),
        "infractions": inf, "infractions_per_km": {k: (v / km if km > 0 else float("nan")) for k, v in inf.items()},
        "collision_not_at_fault": int(sum(r["collision_not_at_fault"] for r in rows)), "km_driven": km,
        "ms_per_step": {k: 1000.0 * sum(r[f"{k}_s"] for r in rows) / steps for k in ("render", "model", "sim")},
        # the model's share of it spent on its inputs (the sample, the JPEG round trip; the rest: the batch
        # and the forward), and the process CPU time (all threads) of each part
        "inputs_ms_per_step": 1000.0 * sum(r.get("inputs_s", 0.0) for r in rows) / steps,
        "cpu_ms_per_step": {k: 1000.0 * sum(r.get(f"{k}_cpu_s", 0.0) for r in rows) / steps
                            for k in ("render", "model", "sim", "inputs")},
        "steps": steps, "wall_s": wall_s,
    }


# --------------------------------------------------------------------------- a GIF for a person


def _gif_frame(world: World, kf, plan: np.ndarray):
    """One frame: a 60 m BEV around the ego (roads, objects, the route, the plan) beside CAM_FRONT."""
    from PIL import Image, ImageDraw

    S, res = 240, 0.25  # pixels, metres per pixel
    img = Image.new("RGB", (S, S), (40, 44, 40))
    dr = ImageDraw.Draw(img)
    cx, cy, yaw = world.x, world.y, world.yaw
    c, s = math.cos(-yaw + math.pi / 2), math.sin(-yaw + math.pi / 2)

    def px(p):  # world -> pixel, the ego heading up
        p = np.asarray(p, float).reshape(-1, 2) - [cx, cy]
        x = c * p[:, 0] - s * p[:, 1]
        y = s * p[:, 0] + c * p[:, 1]
        return [(float(S / 2 + x_ / res), float(S * 0.7 - y_ / res)) for x_, y_ in zip(x, y)]

    cm = world.cm
    for poly in [sg["polygon"] for sg in cm.segments] + [nd["polygon"] for nd in cm.nodes]:
        if np.hypot(*(np.asarray(poly).mean(0) - [cx, cy])) < 150:
            dr.polygon(px(poly), fill=(90, 90, 94))
    near = np.abs(world.route_s_arr - world.s_ego) < 80
    dr.line(px(world.route_xy[near]), fill=(70, 130, 220), width=2)
    xy, oyaw, _, pres = world.objects(world.t)
    size = world.live.obj_size
    for n in np.flatnonzero(pres & (np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) < 45)):
        l, w = size[n, 1] / 2, size[n, 0] / 2
        cc, ss = math.cos(oyaw[n]), math.sin(oyaw[n])
        corners = [(xy[n, 0] + cc * a - ss * b, xy[n, 1] + ss * a + cc * b) for a, b in ((l, w), (l, -w), (-l, -w), (-l, w))]
        cat = world.live.cat[n]
        col = (230, 120, 150) if cat.startswith("human") else (200, 200, 90) if cat.startswith("vehicle") else (160, 160, 160)
        dr.polygon(px(corners), fill=col)
    l, w = world.body[1] / 2, world.body[0] / 2
    cc, ss = math.cos(yaw), math.sin(yaw)
    dr.polygon(px([(cx + cc * a - ss * b, cy + ss * a + cc * b) for a, b in ((l, w), (l, -w), (-l, -w), (-l, w))]),
               fill=(80, 220, 120))
    if world.plan_global is not None:
        for p in px(world.plan_global):
            dr.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=(255, 60, 60))
    dr.text((4, 4), f"t={kf.t:4.1f}s v={world.v:4.1f}m/s", fill=(255, 255, 255))
    if world.events:
        dr.text((4, 16), world.events[-1].kind, fill=(255, 90, 90))
    front = kf.images.get("CAM_FRONT")
    if front is None:
        return img
    fw = int(front.width * S / front.height)
    out = Image.new("RGB", (S + fw, S))
    out.paste(img, (0, 0))
    out.paste(front.resize((fw, S)), (S, 0))
    return out


def write_gif(path, frames: list, fps: float = 2.0) -> None:
    if not frames:
        raise VLPError("drive: no frames for the GIF")
    with atomic_path(path) as tmp:
        frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
