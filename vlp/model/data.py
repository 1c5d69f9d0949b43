"""The driving dataset: 6 camera images + calibration + GT (trajectory, command, occupancy, VLP rows).

Everything that can fail is checked when the index is built, never mid-epoch: the split
resolves to samples, every image file exists (or `skip_missing` drops its sample, counted),
and, when VLP is on, every prompt key has an embedding (`TextBank.rows` raises with counts
and example keys). Prompt keys (docs/contracts.md) resolve to integer bank rows here, so a
training step only indexes `bank.emb` with the batch's rows.

Occupancy GT (K = 5, in order): vehicle (car, truck, bus, trailer, construction_vehicle,
motorcycle, bicycle boxes), pedestrian boxes, divider (lane_divider + road_divider polylines),
ped_crossing (polygons), boundary (polylines), rasterised with `vlp/core/raster.py` into the BEVGrid.
ALP agents of a sample, in order: the ego box at the origin, each foreground agent (the agents
rows that get prompts, `vlp.core.contracts.gets_prompt`: `in_range` and a non-empty label; of those,
the ones whose centre lies inside the model's grid range: its rotated box), each lanes row (a thin
polyline mask; a ped crossing is filled). Agents whose mask has no cell in the grid are dropped
(counted). The model's grid range (`model.x_range`, `model.y_range`) may be smaller than the range
the tables were built with (recorded in WORK/tables/manifest.json), never larger: that is a
VLPError naming both ranges and the `build-prompts --x-range/--y-range` command that widens them.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlp.model.config import Config, regime_of
from vlp.core.contracts import check_grid_within_tables, gets_prompt, in_box, prompt_key
from vlp.core.errors import VLPError
from vlp.core.log import get_logger
from data.geometry import invert_transform, make_transform
from data.tables import load_table as _load, tables_range
from data.splits import resolve_split
from vlp.model.band import BAND_CHANNEL, band_geometry, decode_band
from vlp.model.image_cache import ImageCache, decode_resized
from vlp.core.raster import box_masks, ego_box, polygon_masks, polyline_masks
from data.lidar import points_to_ego, read_pcd_bin

logger = get_logger(__name__)

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
OCC_CLASSES = ("vehicle", "pedestrian", "divider", "ped_crossing", "boundary")
VEHICLE_LABELS = frozenset({"car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle"})
OCC_LINE_WIDTH_M = 1.0  # width of divider / boundary lines in the occupancy GT


STOP_CLIP_M = 60.0  # the stop-point target (train.w_stop): a stop point within this many metres is flagged, its gap clipped here
OPTIONAL_STACKED = ("front_band", "stop", "depth", "can_bus", "ego_hist", "ego_hist_mask", "hist_images", "hist_intrinsics", "hist_cam2ego", "hist_T",
                    "hist_can_bus")


def ego_poses(samples) -> np.ndarray:
    """(S, 4, 4) float64 ego -> global transforms of the samples table's keyframes."""
    return make_transform(_col(samples, "ego_rotation", (4,), np.float64), _col(samples, "ego_translation", (3,), np.float64))


def static_cam2ego(cameras) -> np.ndarray:
    """(n, 4, 4) float32 camera -> ego from the cameras table's static calibration alone
    (`sensor2ego_rotation`, `sensor2ego_translation`: calibrated_sensor), with no ego pose in it: the
    camera-only regime's geometry. (`cam2ego` adds the ego's motion between the camera's and the
    lidar's timestamps, from the ego poses.)"""

    q = _col(cameras, "sensor2ego_rotation", (4,), np.float64)
    t = _col(cameras, "sensor2ego_translation", (3,), np.float64)
    return make_transform(q, t).astype(np.float32)


COMMAND_SOURCES = ("gt-future", "route")  # data.command


def driving_command_ids(samples, source: str) -> np.ndarray:
    """The driving command per samples row (a pyarrow Table or a mapping of arrays): `gt-future` = VAD's rule
    on the GT future (`command_id`, the default, as VAD / UniAD / VLP); `route` = the route's command at its
    next junction, known before the ego gets there (`route_command_id`, written by the synthetic generator;
    -1 where the dataset has none)."""
    if source not in COMMAND_SOURCES:
        raise VLPError(f"data.command {source!r}: one of {', '.join(COMMAND_SOURCES)}")
    name = "command_id" if source == "gt-future" else "route_command_id"
    names = samples.column_names if hasattr(samples, "column_names") else list(samples)
    if name not in names:
        raise VLPError(f"samples table has no column {name!r} (command {source}; rebuild with `cli.py build-tables`)")
    col = samples.column(name).to_numpy(zero_copy_only=False) if hasattr(samples, "column") else samples[name]
    ids = np.asarray(col, dtype=np.int64)
    if (ids < 0).any():
        toks = samples.column("sample_token").to_pylist() if hasattr(samples, "column") else list(samples["sample_token"])
        raise VLPError(f"samples table: {name} is unknown (-1) for sample {toks[int(np.flatnonzero(ids < 0)[0])]} and "
                       f"{int((ids < 0).sum()) - 1} more (command route needs the synthetic generator's "
                       "vlp_route_commands.json; real nuScenes has no route)")
    return ids


def history_indices(items: list, k: int) -> np.ndarray:
    """(n, k) indices into `items` of each item's k previous keyframes, most recent first, following
    `prev` tokens. At a scene's start (or past a keyframe not in `items`: another split, a skipped
    sample) the oldest frame that exists is repeated, down to the item itself for a scene's first
    keyframe, whose history is then its own frame with the identity pose (BEVFormer likewise uses
    the current BEV when there is no previous one)."""
    pos = {it.token: i for i, it in enumerate(items)}
    out = np.zeros((len(items), k), np.int64)
    for i, it in enumerate(items):
        j = i
        for step in range(k):
            p = pos.get(items[j].prev, -1) if items[j].prev else -1
            if p >= 0:
                j = p
            out[i, step] = j
    return out


def load_table(work: str | os.PathLike, name: str):
    """A derived table as a pyarrow Table (through `data.tables.load_table`)."""
    table = _load(work, name)
    if not hasattr(table, "column_names"):  # accept anything convertible to Arrow
        import pyarrow as pa

        table = pa.table(table)
    return table


def _col(table, name: str, shape: tuple = (), dtype=None) -> np.ndarray:
    """A (fixed-size-list) column as a numpy array of shape (n, *shape) (float32 for list columns)."""
    import pyarrow as pa

    if name not in table.column_names:
        raise VLPError(f"table is missing column {name!r} (columns: {', '.join(table.column_names)})")
    col = table.column(name).combine_chunks()
    n = len(col)
    while pa.types.is_fixed_size_list(col.type):
        col = col.flatten()
    arr = col.to_numpy(zero_copy_only=False)
    if shape:
        return np.asarray(arr, dtype=dtype or np.float32).reshape((n, *shape))
    return np.asarray(arr, dtype=dtype) if dtype is not None else np.asarray(arr)


def stop_gaps(samples, work) -> np.ndarray:
    """(S,) samples.stop_gap_m, for the stop-point loss (train.w_stop); an error naming the table where the
    column is absent (tables built before it: rebuild them) or null (a dataset without stop points: real nuScenes)."""
    where = f"samples table in {work}"
    if "stop_gap_m" not in samples.column_names:
        raise VLPError(f"train.w_stop > 0 needs column stop_gap_m, which the {where} lacks: it was built before the "
                       f"column existed; rebuild it (`cli.py build-tables --force`)")
    col = samples.column("stop_gap_m")
    if col.null_count:
        raise VLPError(f"train.w_stop > 0 needs each sample's stop point: {col.null_count} of {len(col)} rows of the "
                       f"{where} have none (stop_gap_m is null: the dataset writes no vlp_stop_points.json, as real "
                       f"nuScenes does not; only the synthetic world knows where its ego must stop)")
    return _col(samples, "stop_gap_m", (), np.float32)


def stop_target(gap: float) -> np.ndarray:
    """(2,) float32 [gap clipped at STOP_CLIP_M / STOP_CLIP_M, flag: a stop point within STOP_CLIP_M]."""
    flag = float(gap < STOP_CLIP_M)
    return np.array([min(gap, STOP_CLIP_M) / STOP_CLIP_M, flag], np.float32)


def _polylines(lanes) -> list:
    """lanes.points (list<FLOAT[2]>) -> per-row (K, 2) float32 views into one flat array (vectorised)."""
    import pyarrow as pa

    col = lanes.column("points").combine_chunks()
    if isinstance(col, pa.ChunkedArray):  # an empty table
        col = pa.concat_arrays(col.chunks) if col.num_chunks else pa.array([], col.type)
    offsets = col.offsets.to_numpy()
    values = col.values
    while pa.types.is_fixed_size_list(values.type) or pa.types.is_list(values.type):
        values = values.flatten()
    flat = np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(-1, 2)
    return [flat[a:b] for a, b in zip(offsets[:-1], offsets[1:])]


def _group(keys: np.ndarray) -> dict:
    """Row indices grouped by key: {key: np.ndarray[int]}."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    if len(sk) == 0:
        return {}
    cuts = np.flatnonzero(sk[1:] != sk[:-1]) + 1
    starts = np.r_[0, cuts]
    ends = np.r_[cuts, len(sk)]
    return {sk[s]: order[s:e] for s, e in zip(starts, ends)}


def resolve_samples(samples, spec: str) -> np.ndarray:
    """Indices of the samples table rows in split `spec` (data/splits.py: names, city:, location:, &)."""
    names = resolve_split(spec, samples)
    scene_names = _col(samples, "scene_name").astype(str)
    idx = np.flatnonzero(np.isin(scene_names, np.array(sorted(names), dtype=str)))
    if len(idx) == 0:
        raise VLPError(f"split {spec!r} has no samples in the samples table")
    return idx


@dataclass
class SampleIndex:
    token: str
    files: list  # 6 absolute image paths, CAMERAS order
    intrinsics: np.ndarray  # (6, 3, 3) scaled to the resized image
    cam2ego: np.ndarray  # (6, 4, 4)
    traj: np.ndarray  # (6, 2)
    traj_mask: np.ndarray  # (6,) bool
    command: int  # 0 right, 1 left, 2 straight
    ego_status: np.ndarray  # (6,)
    vehicle_boxes: np.ndarray  # (n, 5) x, y, l, w, yaw
    pedestrian_boxes: np.ndarray  # (m, 5)
    lanes: list  # [(kind, points (K, 2))]
    fg_boxes: np.ndarray  # (F, 5) the ALP foreground agents
    fg_rows: np.ndarray  # (F,) bank rows
    lane_rows: np.ndarray  # (L,) bank rows, one per lanes entry
    ego_row: int  # ALP ego bank row (-1 without ALP)
    slp_row: int  # SLP bank row (-1 without SLP)
    pose: np.ndarray = None  # (4, 4) float64 ego -> global at the keyframe
    prev: str = ""  # previous keyframe's sample token ("" at a scene's start)
    can_bus: np.ndarray = None  # (9,) float32, past only (zeros unless the model reads it)
    ego_hist: np.ndarray = None  # (4, 2) float32 previous keyframes' positions in this ego frame
    ego_hist_mask: np.ndarray = None  # (4,) bool
    lidar_file: str = ""  # LIDAR_TOP keyframe file (only when the depth loss is on)
    lidar2ego: np.ndarray = None  # (4, 4) lidar -> current ego frame
    pixels: np.ndarray = None  # (6, 3, H, W) uint8 images held in memory (the closed loop's), else None: decode `files`
    scene: str = ""  # the sample's scene_token ("" when unknown): bank negatives skip the batch's scenes (vlp.core.bank.NegativePool)
    stop_gap: float = float("nan")  # samples.stop_gap_m (m, inf: no stop point), read only with train.w_stop > 0
    band: np.ndarray = None  # (3, h, w) uint8 CAM_FRONT's horizon band held in memory (the closed loop's), else None: decode files[0] (model.front_band only)


def sample_item(mc, token: str, files: list, intrinsic, width, height, cam2ego, traj, traj_mask, command_id,
                ego_status, pose, prev: str, can_bus, ego_hist, ego_hist_mask, vehicle_boxes=None,
                pedestrian_boxes=None, lanes=(), fg_boxes=None, lidar_file: str = "", lidar2ego=None,
                pixels=None) -> SampleIndex:
    """One sample's SampleIndex from its samples-table values (traj (6, 2), traj_mask (6,), command_id,
    ego_status (6,), pose (4, 4), prev, can_bus (9,), ego_hist (4, 2), ego_hist_mask (4,)) and its
    cameras rows in CAMERAS order (files, intrinsic (6, 3, 3) at the files' width (6,) x height (6,),
    cam2ego (6, 4, 4)): the intrinsics scaled to the model's image size. The dataset's index and the
    closed loop (vlp/eval/drive.py, `pixels` rendered in memory) both build their samples here."""
    none = np.zeros((0, 5), np.float32)
    K = np.asarray(intrinsic, np.float32).copy()  # (6, 3, 3)
    K[:, 0] *= (mc.image_w / np.asarray(width, np.float64))[:, None]  # row 0 (fx, skew, cx) scales with the width
    K[:, 1] *= (mc.image_h / np.asarray(height, np.float64))[:, None]  # row 1 (fy, cy) with the height
    empty = np.zeros(0, np.int64)
    return SampleIndex(
        token=token, files=files, intrinsics=K.astype(np.float32), cam2ego=np.asarray(cam2ego).astype(np.float32),
        traj=traj, traj_mask=traj_mask, command=int(command_id), ego_status=np.nan_to_num(ego_status),
        vehicle_boxes=none if vehicle_boxes is None else vehicle_boxes,
        pedestrian_boxes=none if pedestrian_boxes is None else pedestrian_boxes, lanes=list(lanes),
        fg_boxes=none if fg_boxes is None else fg_boxes, fg_rows=empty, lane_rows=empty, ego_row=-1, slp_row=-1,
        lidar_file=lidar_file, lidar2ego=lidar2ego, pose=pose, prev=prev, can_bus=np.nan_to_num(can_bus),
        ego_hist=ego_hist, ego_hist_mask=ego_hist_mask, pixels=pixels)


class DrivingDataset:
    """Map-style dataset over one split. `bank` (vlp.core.bank.TextBank) is needed when ALP or SLP is on.
    `items` (SampleIndex list, from `sample_item`): a dataset of those samples instead of a split's."""

    def __init__(self, cfg: Config, split: str, bank=None, use_alp: bool | None = None, use_slp: bool | None = None,
                 dataroot: str | None = None, work: str | None = None, verbose: bool = True,
                 items: list | None = None):
        self.cfg = cfg
        self.use_alp = cfg.use_alp if use_alp is None else use_alp
        self.use_slp = cfg.use_slp if use_slp is None else use_slp
        if (self.use_alp or self.use_slp) and bank is None:
            raise VLPError("VLP is on but no text bank was given")
        self.dataroot = Path(dataroot or cfg.data.dataroot)
        self.work = Path(work or cfg.data.work)
        from vlp.model.model import grid_of

        self.grid = grid_of(cfg.model)
        self.items: list[SampleIndex] = []
        self.n_skipped = 0
        self.n_empty_alp = 0
        self._cache: dict[int, dict] = {}
        # keep decoded images + rasterised GT in memory (only useful in the training process:
        # DataLoader workers are recreated every epoch, so train() turns this off for num_workers > 0)
        self.cache_enabled = cfg.data.cache_images
        self.image_cache = None  # vlp.model.image_cache.ImageCache when cfg.data.image_cache
        self.image_rows = None  # (n, 6) its rows of each sample's cameras
        self.band_geom = None  # model.front_band: (resized height, r0, r1) of CAM_FRONT's band (vlp/model/band.py)
        if items is not None:  # samples built in memory (the closed loop): no tables, no files
            self.pose_free = regime_of(cfg.model) == "camera-only"  # the items were built for it (sample_item's caller)
            self.items = list(items)
            self.hist_idx = history_indices(self.items, cfg.model.history)
            return
        self._build(split, bank, verbose)
        if cfg.data.image_cache:
            mc = cfg.model
            self.image_cache = ImageCache(self.work, mc.image_h, mc.image_w)
            files = [f for it in self.items for f in it.files]
            self.image_rows = self.image_cache.rows(files, progress=verbose).reshape(len(self.items), len(CAMERAS))

    # ------------------------------------------------------------------ index
    def _build(self, split: str, bank, verbose: bool) -> None:
        samples = load_table(self.work, "samples")
        cameras = load_table(self.work, "cameras")
        agents = load_table(self.work, "agents")
        lanes = load_table(self.work, "lanes")
        rows = resolve_samples(samples, split)
        mc, dc = self.cfg.model, self.cfg.data

        tx, ty, tables_manifest = tables_range(self.work)
        check_grid_within_tables(mc.x_range, mc.y_range, tx, ty, str(tables_manifest))

        s_tok = _col(samples, "sample_token").astype(str)
        s_traj = _col(samples, "ego_fut_traj", (6, 2))
        s_mask = _col(samples, "ego_fut_mask", (6,), bool)
        s_cmd = driving_command_ids(samples, dc.command)  # (S,) VAD's GT-future rule unless data.command=route
        s_status = _col(samples, "ego_status", (6,))
        # camera-only (vlp.model.config.regime_of): nothing derived from the ego poses reaches the model. The
        # cameras' cam2ego composes the ego poses at each camera's own timestamp (the ego's motion over the
        # few ms between the lidar and the camera), so camera-only reads the static sensor-to-ego
        # calibration instead, for the current and the history frames alike; the ego status (not read by a
        # camera-only model) is zeroed, and the history frames are not aligned (identity hist_T).
        self.pose_free = regime_of(mc) == "camera-only"
        if self.pose_free:
            s_status = np.zeros_like(s_status)
        s_pose = ego_poses(samples)  # (S, 4, 4)
        s_prev = _col(samples, "prev_sample_token").astype(str)
        s_scene = (_col(samples, "scene_token").astype(str) if "scene_token" in samples.column_names
                   else np.full(len(s_tok), "", dtype=object))
        n_s = len(s_tok)
        s_can = _col(samples, "can_bus", (9,)) if mc.use_can_bus else np.zeros((n_s, 9), np.float32)
        depth_on = self.cfg.train.w_depth > 0
        s_stop = stop_gaps(samples, self.work) if self.cfg.train.w_stop > 0 else np.full(n_s, np.nan, np.float32)
        s_lidar = _col(samples, "lidar_filename").astype(str) if depth_on else np.full(n_s, "", dtype=object)
        s_l2e = _col(samples, "lidar2ego", (4, 4), np.float64) if depth_on else np.zeros((n_s, 4, 4))
        if mc.use_ego_hist:
            s_hist, s_hmask = _col(samples, "ego_hist_traj", (4, 2)), _col(samples, "ego_hist_mask", (4,), bool)
        else:
            s_hist, s_hmask = np.zeros((n_s, 4, 2), np.float32), np.zeros((n_s, 4), bool)

        c_tok = _col(cameras, "sample_token").astype(str)
        c_chan = _col(cameras, "channel").astype(str)
        c_file = _col(cameras, "filename").astype(str)
        c_w = _col(cameras, "width", (), np.float64)
        c_h = _col(cameras, "height", (), np.float64)
        c_K = _col(cameras, "intrinsic", (3, 3))
        c_T = static_cam2ego(cameras) if self.pose_free else _col(cameras, "cam2ego", (4, 4))
        if mc.front_band:  # one band geometry for the dataset: the first CAM_FRONT row's calibration
            front = np.nonzero(c_chan == BAND_CHANNEL)[0]
            if not len(front):
                raise VLPError(f"cameras table: no {BAND_CHANNEL} row; model.front_band reads that camera")
            j = front[0]
            self.band_geom = band_geometry(c_K[j], c_w[j], c_h[j], float(_col(cameras, "sensor2ego_translation", (3,))[j, 2]),
                                           mc.front_band_w)
        cam_by_sample = _group(c_tok)

        a_tok = _col(agents, "token").astype(str)
        a_sample = _col(agents, "sample_token").astype(str)
        a_label = _col(agents, "label").astype(str)
        a_box = np.stack([_col(agents, k) for k in ("x", "y", "l", "w", "yaw")], -1).astype(np.float32) if len(a_tok) else np.zeros((0, 5), np.float32)
        # the agents that get prompts, inside the model's grid (a no-op where it equals the tables' range)
        a_alp = gets_prompt(a_label, _col(agents, "in_range", (), bool)) & in_box(a_box[:, 0], a_box[:, 1], mc.x_range, mc.y_range)
        ag_by_sample = _group(a_sample)

        l_tok = _col(lanes, "token").astype(str)
        l_sample = _col(lanes, "sample_token").astype(str)
        l_kind = _col(lanes, "kind").astype(str)
        l_pts = _polylines(lanes)
        ln_by_sample = _group(l_sample)

        empty = np.zeros(0, np.int64)
        pending = []  # (SampleIndex, fg keys, lane keys)
        missing: list[str] = []
        for r in rows:
            tok = s_tok[r]
            cam_rows = cam_by_sample.get(tok, empty)
            by_chan = {c_chan[j]: j for j in cam_rows}
            absent = [c for c in CAMERAS if c not in by_chan]
            if absent:
                raise VLPError(f"cameras table: sample {tok} has no row for {', '.join(absent)}")
            js = [by_chan[c] for c in CAMERAS]
            files = [str(self.dataroot / c_file[j]) for j in js]
            gone = [f for f in files if not os.path.exists(f)]
            if gone:
                if not dc.skip_missing:
                    raise VLPError(f"missing image file {gone[0]} (sample {tok}); pass --skip-missing to drop such samples")
                missing.append(gone[0])
                continue
            ag = ag_by_sample.get(tok, empty)
            labels = a_label[ag]
            fg = ag[a_alp[ag]]
            ln = ln_by_sample.get(tok, empty)
            item = sample_item(
                mc, tok, files, c_K[js], c_w[js], c_h[js], c_T[js], s_traj[r], s_mask[r], s_cmd[r], s_status[r],
                s_pose[r], s_prev[r], s_can[r], s_hist[r], s_hmask[r],
                vehicle_boxes=a_box[ag[np.isin(labels, list(VEHICLE_LABELS))]],
                pedestrian_boxes=a_box[ag[labels == "pedestrian"]],
                lanes=[(l_kind[j], l_pts[j]) for j in ln], fg_boxes=a_box[fg],
                lidar_file=str(self.dataroot / s_lidar[r]) if depth_on else "", lidar2ego=s_l2e[r],
            )
            item.scene = s_scene[r]
            item.stop_gap = float(s_stop[r])
            pending.append((item, [a_tok[j] for j in fg], [l_tok[j] for j in ln]))
        self.n_skipped = len(missing)
        if missing and verbose:
            logger.warning(f"skipped {len(missing)} samples with missing image files (first: {missing[0]})")
        if not pending:
            raise VLPError(f"split {split!r}: no samples left (skipped {len(missing)} with missing images)")
        if bank is not None and (self.use_alp or self.use_slp):
            self._resolve_rows(pending, bank)
        self.items = [p[0] for p in pending]
        self.hist_idx = history_indices(self.items, self.cfg.model.history)  # (n, K) rows of self.items

    def _resolve_rows(self, pending, bank) -> None:
        """All prompt keys -> bank rows in one call (fails with counts and examples if any is missing)."""
        v = self.cfg.data.variant
        keys: list[str] = []
        for item, fg_keys, lane_keys in pending:
            if self.use_alp:
                keys.append(prompt_key("alp", "ego", v, item.token))
                keys += [prompt_key("alp", "fg", v, t) for t in fg_keys]
                keys += [prompt_key("alp", "lane", v, t) for t in lane_keys]
            if self.use_slp:
                keys.append(prompt_key("slp", "ego", v, item.token))
        rows = np.asarray(bank.rows(keys), dtype=np.int64)
        at = 0
        for item, fg_keys, lane_keys in pending:
            if self.use_alp:
                item.ego_row = int(rows[at])
                item.fg_rows = rows[at + 1 : at + 1 + len(fg_keys)]
                item.lane_rows = rows[at + 1 + len(fg_keys) : at + 1 + len(fg_keys) + len(lane_keys)]
                at += 1 + len(fg_keys) + len(lane_keys)
            if self.use_slp:
                item.slp_row = int(rows[at])
                at += 1

    # ------------------------------------------------------------------ items
    def __len__(self) -> int:
        return len(self.items)

    def load_images(self, item: SampleIndex) -> np.ndarray:
        """The 6 resized images (6, 3, H, W) uint8, decoded from the JPEGs."""
        if item.pixels is not None:
            return item.pixels
        mc = self.cfg.model
        out = np.empty((len(CAMERAS), 3, mc.image_h, mc.image_w), np.uint8)
        for n, path in enumerate(item.files):
            out[n] = decode_resized(path, mc.image_h, mc.image_w)
        return out

    def images(self, i: int) -> np.ndarray:
        """Sample i's 6 images (6, 3, H, W) uint8: from the on-disk image cache when it is on."""
        if self.image_cache is not None:
            return self.image_cache.get(self.image_rows[i])
        return self.load_images(self.items[i])

    def load_band(self, item: SampleIndex) -> np.ndarray:
        """CAM_FRONT's horizon band (3, h, front_band_w) uint8 (model.front_band): the item's own, or decoded."""
        if item.band is not None:
            return item.band
        if self.band_geom is None:
            raise VLPError(f"sample {item.token}: model.front_band needs CAM_FRONT's band, and this in-memory sample has none")
        H, r0, r1 = self.band_geom
        return decode_band(item.files[CAMERAS.index(BAND_CHANNEL)], self.cfg.model.front_band_w, H, r0, r1)

    def targets(self, item: SampleIndex) -> dict:
        """Occupancy GT (K, H, W) bool and the ALP masks/rows (rasterised with vlp/core/raster.py)."""
        g = self.grid
        H, W = g.bev_h, g.bev_w
        occ = np.zeros((len(OCC_CLASSES), H, W), bool)

        def anymask(m):
            return m.any(0) if len(m) else np.zeros((H, W), bool)

        if len(item.vehicle_boxes):
            occ[0] = anymask(box_masks(item.vehicle_boxes, g))
        if len(item.pedestrian_boxes):
            occ[1] = anymask(box_masks(item.pedestrian_boxes, g))
        lines = {c: [p for k, p in item.lanes if k in ks and len(p) >= 2]
                 for c, ks in ((2, ("lane_divider", "road_divider")), (4, ("boundary",)))}
        for c, pl in lines.items():
            if pl:
                occ[c] = anymask(polyline_masks(pl, g, OCC_LINE_WIDTH_M))
        crossings = [p for k, p in item.lanes if k == "ped_crossing" and len(p) >= 3]
        if crossings:
            occ[3] = anymask(polygon_masks(crossings, g))
        out = {"occ": occ}
        if self.cfg.train.w_depth > 0:
            out["depth"] = self.depth_target(item)
        if self.cfg.train.w_stop > 0:
            out["stop"] = stop_target(item.stop_gap)
        if self.use_alp:
            masks = [box_masks(ego_box(), g)]  # the ego footprint at the origin
            if len(item.fg_boxes):
                masks.append(box_masks(item.fg_boxes, g))
            lane_masks = np.zeros((len(item.lanes), H, W), bool)
            for n, (k, p) in enumerate(item.lanes):
                if k == "ped_crossing" and len(p) >= 3:
                    lane_masks[n] = polygon_masks([p], g)[0]
                elif len(p) >= 2:
                    lane_masks[n] = polyline_masks([p], g, self.cfg.vlp.lane_width_m)[0]
            masks.append(lane_masks)
            masks = np.concatenate(masks, 0)  # (1 + F + L, H, W)
            rows = np.r_[item.ego_row, item.fg_rows, item.lane_rows].astype(np.int64)
            keep = masks.reshape(len(masks), -1).any(1)
            self.n_empty_alp += int((~keep).sum())
            out["alp_masks"], out["alp_rows"] = masks[keep], rows[keep]
        return out

    def depth_target(self, item: SampleIndex) -> np.ndarray:
        """(6, fH, fW) int16 depth-bin labels from the keyframe's LIDAR_TOP points (vlp/model/depth.py)."""
        from vlp.model.depth import depth_targets, feature_hw

        mc = self.cfg.model
        ego = points_to_ego(read_pcd_bin(item.lidar_file), item.lidar2ego)  # (P, 3) float64, current ego frame
        fhw = feature_hw((mc.image_h, mc.image_w), len(mc.backbone_channels))
        return depth_targets(ego, item.cam2ego.astype(np.float64), item.intrinsics.astype(np.float64),
                             (mc.image_h, mc.image_w), fhw, mc.depth_min, mc.depth_max, mc.depth_bins)

    def __getitem__(self, i: int) -> dict:
        cached = self._cache.get(i)
        if cached is None:
            item = self.items[i]
            cached = self.targets(item)
            if self.image_cache is None:  # without the disk cache, keep the decoded images in memory too
                cached["images"] = self.load_images(item)
            if self.cfg.model.front_band:
                cached["front_band"] = self.load_band(item)
            if self.cache_enabled:
                self._cache[i] = cached
        item = self.items[i]
        if "images" not in cached:
            cached = {"images": self.images(i), **cached}
        out = {
            "index": i, "sample_token": item.token, "scene": item.scene, "intrinsics": item.intrinsics, "cam2ego": item.cam2ego,
            "command": item.command, "ego_status": item.ego_status.astype(np.float32),
            "traj": item.traj.astype(np.float32), "traj_mask": item.traj_mask, **cached,
        }
        if self.use_slp:
            out["slp_row"] = item.slp_row
        if self.cfg.model.use_can_bus:
            out["can_bus"] = item.can_bus.astype(np.float32)
        if self.cfg.model.use_ego_hist:
            out["ego_hist"], out["ego_hist_mask"] = item.ego_hist.astype(np.float32), item.ego_hist_mask
        if self.hist_idx.shape[1]:
            hist = [self.items[j] for j in self.hist_idx[i]]
            inv = invert_transform(item.pose)
            out["hist_images"] = np.stack([self.images(j) for j in self.hist_idx[i]])  # (K, 6, 3, H, W)
            out["hist_intrinsics"] = np.stack([h.intrinsics for h in hist])  # (K, 6, 3, 3)
            out["hist_cam2ego"] = np.stack([h.cam2ego for h in hist])  # (K, 6, 4, 4) in each frame's own ego frame
            if self.pose_free:  # camera-only: no ego pose reaches the model; each history frame stays in its own frame
                out["hist_T"] = np.broadcast_to(np.eye(4, dtype=np.float32), (len(hist), 4, 4)).copy()
            else:
                out["hist_T"] = np.stack([inv @ h.pose for h in hist]).astype(np.float32)  # (K, 4, 4) history ego -> current ego
            out["hist_can_bus"] = np.stack([h.can_bus for h in hist]).astype(np.float32)  # (K, 9)
        return out


def collate(items: list[dict]) -> dict:
    """Stack a list of dataset items into a batch of tensors (ALP agents concatenated with batch_idx)."""
    import torch

    B = len(items)
    out = {
        "index": torch.tensor([it["index"] for it in items]),
        "sample_token": [it["sample_token"] for it in items],
        "scene": [it.get("scene", "") for it in items],
        "images": torch.from_numpy(np.stack([it["images"] for it in items])),  # (B, 6, 3, H, W) uint8
        "intrinsics": torch.from_numpy(np.stack([it["intrinsics"] for it in items])),  # (B, 6, 3, 3)
        "cam2ego": torch.from_numpy(np.stack([it["cam2ego"] for it in items])),  # (B, 6, 4, 4)
        "command": torch.tensor([it["command"] for it in items], dtype=torch.long),  # (B,)
        "ego_status": torch.from_numpy(np.stack([it["ego_status"] for it in items])),  # (B, 6)
        "traj": torch.from_numpy(np.stack([it["traj"] for it in items])),  # (B, 6, 2)
        "traj_mask": torch.from_numpy(np.stack([it["traj_mask"] for it in items])),  # (B, 6) bool
        "occ": torch.from_numpy(np.stack([it["occ"] for it in items])),  # (B, K, H, W) bool
    }
    if "alp_masks" in items[0]:
        out["alp_masks"] = torch.from_numpy(np.concatenate([it["alp_masks"] for it in items]))  # (M, H, W) bool
        out["alp_batch"] = torch.cat([torch.full((len(it["alp_rows"]),), b, dtype=torch.long) for b, it in enumerate(items)])  # (M,)
        out["alp_rows"] = torch.from_numpy(np.concatenate([it["alp_rows"] for it in items]))  # (M,)
    if "slp_row" in items[0]:
        out["slp_rows"] = torch.tensor([it["slp_row"] for it in items], dtype=torch.long)  # (B,)
    for k in OPTIONAL_STACKED:  # (B, ...) each
        if k in items[0]:
            out[k] = torch.from_numpy(np.stack([it[k] for it in items]))
    assert out["images"].shape[0] == B
    return out


def to_device(batch: dict, device) -> dict:
    return {k: (v.to(device, non_blocking=True) if hasattr(v, "to") else v) for k, v in batch.items()}
