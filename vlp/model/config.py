"""Training configuration: dataclasses with commented defaults, presets as data, typed overrides.

A resolved config is `Config(model=..., vlp=..., train=..., data=...)`. Presets
(`vlp/model/presets/<name>.json`) list only the fields they change, nested by section:
`{"model": {"bev_channels": 32}, "train": {"batch_size": 2}}`; a `train --config FILE` is any
JSON file of the same shape, read by the same code (`read_config_file`). Command-line overrides
are `section.field=value` strings (`--set model.bev_channels=64`), parsed as JSON when
possible. Every value, whatever set it, is type-checked against the field's default and
range-checked (`RANGES`); an unknown key or a bad value is a one-line `VLPError` naming its
source (the preset, the file, `--set`) and the key.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlp.core.errors import VLPError
from vlp.core.fileio import sha256_file

PRESET_DIR = Path(__file__).parent / "presets"
VLP_MODES = ("none", "slp", "alp", "alp,slp")
NEGATIVES_FOR = ("slp", "alp", "alp,slp")  # vlp.negatives_for: the losses that take bank negatives
# train.precision's values (the one list: validate, `train --precision` and vlp/model/precision.py use it):
# name -> the torch dtype autocast runs in (None: no autocast; `auto` picks one for the device)
PRECISIONS = {"auto": None, "fp32": None, "bf16": "bfloat16", "fp16": "float16"}
DEVICES = ("cpu", "cuda")  # train.device


@dataclass
class ModelConfig:
    # camera input
    image_h: int = 144  # rows of the resized camera image fed to the backbone
    image_w: int = 256  # columns of the resized camera image (nuScenes is 1600x900)
    # image backbone: a small CNN, random init; each stage halves the resolution
    backbone_channels: tuple = (32, 64, 128)  # output channels of the stem + each stage
    backbone_blocks: int = 1  # residual blocks per stage after its strided conv
    image_channels: int = 64  # feature channels lifted into 3D per pixel
    # Lift-Splat view transform
    depth_min: float = 1.0  # metres along the optical axis, first depth bin centre
    depth_max: float = 45.0  # metres, last depth bin centre
    depth_bins: int = 44  # number of discrete depths per pixel
    z_range: tuple = (-4.0, 4.0)  # metres (ego frame, up): frustum points outside are dropped
    splat: str = "matmul"  # matmul: BEV = S @ features with S the per-batch (cell x pixel) depth-weight matrix (dense, fast on CPU/GPU matmul units); index_add: the outer product summed per cell (the reference; same numbers)
    # BEV grid (vlp/core/grid.py convention) over VAD's range
    x_range: tuple = (-30.0, 30.0)  # metres, forward
    y_range: tuple = (-15.0, 15.0)  # metres, left
    bev_h: int = 50  # rows along x
    bev_w: int = 25  # columns along y
    bev_channels: int = 64  # C of the BEV map (B, C, H, W)
    bev_blocks: int = 2  # residual conv blocks in the BEV encoder
    # perception: semantic occupancy, K = 5 classes (vehicle, pedestrian, divider, ped_crossing, boundary)
    num_classes: int = 5
    # planner
    planner_layers: int = 2  # transformer decoder layers (ego query cross-attends BEV tokens)
    planner_heads: int = 4  # attention heads (bev_channels must be divisible)
    planner_ffn: int = 256  # hidden width of the decoder FFN
    dropout: float = 0.0  # dropout in the planner decoder
    # what the model sees besides the current cameras (the hosts' inputs). `regime_of` names the combination:
    # camera-only when nothing derived from the ego poses reaches the model, else camera+ego (the default,
    # as VAD / UniAD); `train --regime camera-only` turns the pose-derived inputs off together.
    history: int = 1  # previous keyframes whose BEVs (computed without gradients, BN in eval mode, as VAD) are fused with the current BEV
    align_history: bool = True  # splat each history frame into the *current* ego frame using the ego poses (camera+ego); off: each in its own ego frame
    use_can_bus: bool = True  # CAN-bus MLP (samples.can_bus: speed, accelerations, yaw rate, pose delta; past only) added to every BEV cell (VAD/UniAD)
    use_ego_status: bool = True  # ego status (vx, vy, ax, ay, yaw_rate, speed; past only) into the planner's ego query
    use_ego_hist: bool = False  # VAD's optional past ego trajectory (the previous 4 keyframes' positions) into the ego query
    images: bool = True  # False: the blind twin: the same network, inputs and training with every camera image (current and history) zeroed after normalisation, so the images' share of a result is one row's difference (full compute; `experiment planning`'s blind-twin row). `blind` below is the cheaper twin (0.27x the step) that removes the branch instead
    bev_pos: bool = True  # a learned projection of the cells' sine positional encoding added to the lifted BEV (the features ALP pools know where they are)
    fut_steps: int = 6  # future waypoints per command (3 s at 2 Hz)
    # issue 19: a planner that starts at its blind twin's answer and learns what the cameras add
    planner_base: str = "none"  # none: the ego query's head predicts the waypoints; ego-mlp: the waypoints are the `ego-mlp-full` MLP's (ego status + command + CAN bus + 2 s past trajectory, vlp.model.EgoBase) plus the ego query's head as a residual, its last layer zero-initialised (at init the planner outputs the MLP's trajectory)
    planner_base_frozen: bool = True  # ego-mlp: the MLP is fitted on the train split before the first step (vlp.model.fit_ego_base, the baseline's recipe) and then kept fixed; false: it trains on with the rest
    residual_ego: bool = False  # ego-mlp: the residual head reads, beside the ego query's feature, the base's standardised ego inputs (what `ego-mlp-full` reads): a residual MLP on exactly these inputs beats the frozen base by ~5 % (bench/bench_frontcrop.py's blank band), which the ego query alone, at batch 4, does not find
    blind: bool = False  # the blind twin: the camera branch is removed (no backbone, depth net or splat; the lifted BEV is zeros, history frames likewise); positional encoding, CAN bus, BEV encoder, heads and planner as with images (`bench/bench_cameras.py`'s twin; `images=false` above zeroes the images and keeps the compute)
    num_commands: int = 3  # right, left, straight (VAD's order)
    # issue 19: the front camera's horizon band, seen sharper (vlp/model/band.py, bench/bench_frontcrop.py)
    front_band: bool = False  # a small CNN on CAM_FRONT's horizon band (the rows where traffic lamps appear from 8 m on) at `front_band_w` px wide (the synthetic JPEG's own 400: 2.3x the `small` backbone's pixels), max-pooled into `front_band_dim` features that the planner's waypoint head reads beside the ego query (dropout 0.2; train-time horizontal shift and brightness jitter); with train.w_stop the stop head reads these features instead of the ego query's (the image path told where the ego must stop). The blind twins zero it (`images=false`) or drop it (`blind`) with the cameras
    front_band_w: int = 400  # the band's width in pixels (the image resized to it, aspect kept)
    front_band_dim: int = 8  # the band's features: a narrow bottleneck (a wide one memorised 28 train scenes in the probe)
    head_layers: int = 1  # hidden layers of the planner's waypoint head (issue 19: bench_frontcrop.py's residual, the learner that used the band, has 2)
    head_width: int = 0  # their width (0: bev_channels; the probe's residual: 128)
    head_query: bool = True  # the waypoint head reads the ego query's feature (C wide, no dropout); false: it reads only the ego inputs (residual_ego) and the band, as bench_frontcrop.py's residual does (the feature is zeroed at the head's input: same weights' shapes, so a checkpoint loads either way). The ego query still trains (occupancy, SLP) and ALP / SLP still shape the BEV


REGIMES = {  # train --regime NAME sets these model fields together
    "camera-only": {"align_history": False, "use_can_bus": False, "use_ego_status": False, "use_ego_hist": False,
                    "planner_base": "none", "residual_ego": False},
    "camera+ego": {"align_history": True, "use_can_bus": True, "use_ego_status": True},
}


def regime_of(m: "ModelConfig") -> str:
    """camera-only when no input derived from the ego poses reaches the model at inference."""
    posed = m.use_can_bus or m.use_ego_status or m.use_ego_hist or (m.history > 0 and m.align_history)
    return "camera+ego" if posed else "camera-only"


@dataclass
class VLPConfig:
    mode: str = "alp,slp"  # none | slp | alp | alp,slp
    w_alp: float = 1.0  # weight of L_alp (the paper's w_enc)
    w_slp: float = 1.0  # weight of L_slp
    lane_width_m: float = 1.0  # width of a lane element's thin polyline mask for ALP
    gather: bool = False  # all-gather contrastive features across DDP ranks for more negatives
    negatives: int = 64  # K texts drawn from the text bank per step as extra negatives of the losses in `negatives_for` (0: in-batch only); drawn uniformly from the training samples' texts minus the batch's own texts and every text of the batch's scenes, seeded by (train.seed, step, rank): vlp.core.bank.NegativePool
    negatives_for: str = "slp"  # which losses get the K bank negatives: slp | alp | alp,slp


@dataclass
class TrainConfig:
    epochs: int = 12  # the cosine schedule spans all epochs; --max-steps only stops early
    max_steps: int = 0  # stop after this many optimizer steps (0: run all epochs)
    batch_size: int = 4  # samples per process per step
    lr: float = 2e-4  # AdamW, the paper's
    weight_decay: float = 0.01  # AdamW, the paper's
    warmup_steps: int = 0  # linear warm-up before the cosine decay
    min_lr_ratio: float = 0.01  # cosine decays to lr * min_lr_ratio
    planner_lr_mult: float = 1.0  # the planner's parameters (ego query, its decoder, the waypoint head) train at lr x this (1: one lr for all)
    head_epochs: int = 0  # issue 19, after the main schedule: the planner's waypoint head (with model.front_band the band's CNN, with w_stop the stop head) trained again for this many epochs at the front-band probe's pace (bench/bench_frontcrop.py: AdamW at head_lr in OneCycleLR's shape, batch head_batch_size, the band augmented), on the frozen model's ego features computed once per train sample; every other weight stays as the main schedule left it; 0: off
    head_lr: float = 1e-3  # the head stage's peak lr (OneCycleLR's shape: up from lr/25 over 10 % of the steps, then a cosine)
    head_batch_size: int = 32  # the head stage's samples per step
    grad_clip: float = 35.0  # max global grad norm (VAD uses 35)
    w_plan: float = 1.0  # weight of the planning L1 loss
    w_occ: float = 1.0  # weight of the occupancy loss
    focal_gamma: float = 2.0  # focal loss gamma for occupancy (0: plain BCE)
    occ_pos_weight: float = 2.0  # extra weight on positive occupancy cells (sparse classes)
    occ_norm: str = "mean"  # mean: the (focal) BCE averaged over all cells; positives: each class's sum over cells divided by its positive cells (at least 1), classes averaged (RetinaNet's normalisation, per class)
    w_depth: float = 0.0  # weight of the training-only depth loss on the Lift-Splat bins from LIDAR_TOP points (vlp/model/depth.py); 0: off
    w_stop: float = 0.0  # weight of the training-only stop-point loss (issue 19): a linear head on the ego query's feature predicts whether the ego has a stop point within STOP_CLIP_M (BCE) and its gap (L1, where it has), the target samples.stop_gap_m (synthetic data only: real nuScenes has none); the head is dropped after training, like ALP's / SLP's; 0: off
    seed: int = 0
    num_workers: int = 0  # DataLoader workers (0: load in the training process)
    threads: int = 0  # torch intra-op threads (0: torch's default; 1 is often faster on a busy shared machine)
    log_every: int = 1  # write a metrics.jsonl row every N steps
    val_every: int = 0  # a validation pass every N optimizer steps (0: off; the small / base presets: on): planning L2 and the losses over `val_samples` samples of data.val_split, no gradients, rows with "split": "val" in metrics.jsonl, the best val L2's checkpoint kept as checkpoints/best.pt
    val_samples: int = 32  # the fixed val subset: this many samples of data.val_split, evenly spaced (all when the split has fewer)
    tensorboard: bool = True  # also write every metrics.jsonl scalar (and the step time) to RUN/tb/ for TensorBoard (needs the tensorboard package; without it: one warning, metrics.jsonl only)
    device: str = "cpu"  # cpu | cuda
    precision: str = "auto"  # auto | fp32 | bf16 | fp16: autocast dtype for forward passes (auto: bf16 where the device runs it natively, else fp32; fp16 uses a GradScaler)
    channels_last: bool = True  # convolutions in NHWC memory layout (faster with oneDNN on CPU and cuDNN on GPU)
    compile: bool = False  # torch.compile the training step's forward (the small and base presets: on; ~25 % faster steps on CPU for a one-off ~20-90 s compile, cached on disk across runs; see docs/benchmarks.md)


@dataclass
class DataConfig:
    dataroot: str = ""  # nuScenes-format dataroot (images)
    work: str = ""  # WORK folder with tables/, prompts/, embeddings/
    lm: str = "minilm"  # which LM's embedding cache to read (VLP only)
    variant: str = "full"  # prompt variant
    train_split: str = "train"  # split spec (data/splits.py): train, val, city:boston, train&city:boston, ...
    val_split: str = "val"
    command: str = "gt-future"  # the driving command the planner is given: gt-future (VAD's rule on the GT future's last point, the default as VAD / UniAD / VLP) | route (the synthetic route's turn at its next junction, known before the ego gets there: samples.route_command_id)
    skip_missing: bool = False  # drop samples with a missing image file (counted) instead of failing
    cache_images: bool = True  # keep the rasterised GT (and, without image_cache, the decoded images) in memory after the first epoch (training process only: off when train.num_workers > 0)
    image_cache: bool = True  # decode + resize every camera JPEG once into WORK/cache/images/ (content-addressed uint8 .npy shards, memory-mapped by every run and DataLoader worker)


@dataclass
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    vlp: VLPConfig = field(default_factory=VLPConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def use_alp(self) -> bool:
        return "alp" in self.vlp.mode.split(",")

    @property
    def use_slp(self) -> bool:
        return "slp" in self.vlp.mode.split(",")

    def negatives_of(self, paradigm: str) -> int:
        """K bank negatives per step for the `paradigm` (`alp` | `slp`) loss: vlp.negatives where
        vlp.negatives_for names it, else 0."""
        return self.vlp.negatives if paradigm in self.vlp.negatives_for.split(",") else 0


SECTIONS = {"model": ModelConfig, "vlp": VLPConfig, "train": TrainConfig, "data": DataConfig}


# The allowed range of every numeric field: (lowest, highest or None, lowest excluded). Checked by
# `validate` whatever set the value (preset, --config file, flag, --set, a saved config.json); a
# command-line option that sets a field is checked against the same range as it is parsed (the
# command's OPTION_RANGES, from `option_ranges`). A numeric field missing here is an error of the code
# (tests/test_config.py checks that every one is listed).
RANGES: dict[str, tuple[float, float | None, bool]] = {
    "model.image_h": (1, None, False), "model.image_w": (1, None, False), "model.backbone_blocks": (0, None, False),
    "model.image_channels": (1, None, False), "model.depth_min": (0, None, True), "model.depth_max": (0, None, True),
    "model.depth_bins": (1, None, False), "model.bev_h": (1, None, False), "model.bev_w": (1, None, False),
    "model.bev_channels": (1, None, False), "model.bev_blocks": (0, None, False), "model.num_classes": (1, None, False),
    "model.planner_layers": (1, None, False), "model.planner_heads": (1, None, False), "model.planner_ffn": (1, None, False),
    "model.dropout": (0, 1, False), "model.history": (0, None, False), "model.fut_steps": (1, None, False),
    "model.num_commands": (1, None, False), "model.front_band_w": (32, None, False), "model.front_band_dim": (1, None, False), "model.head_layers": (1, None, False), "model.head_width": (0, None, False),
    "vlp.w_alp": (0, None, False), "vlp.w_slp": (0, None, False), "vlp.lane_width_m": (0, None, True),
    "vlp.negatives": (0, None, False),
    "train.epochs": (1, None, False), "train.max_steps": (0, None, False), "train.batch_size": (1, None, False),
    "train.lr": (0, None, True), "train.weight_decay": (0, None, False), "train.warmup_steps": (0, None, False),
    "train.min_lr_ratio": (0, 1, False), "train.planner_lr_mult": (0, None, True), "train.head_epochs": (0, None, False), "train.head_lr": (0, None, True), "train.head_batch_size": (1, None, False), "train.grad_clip": (0, None, True), "train.w_plan": (0, None, False),
    "train.w_occ": (0, None, False), "train.focal_gamma": (0, None, False), "train.occ_pos_weight": (0, None, False),
    "train.w_depth": (0, None, False), "train.w_stop": (0, None, False), "train.seed": (0, None, False), "train.num_workers": (0, None, False),
    "train.threads": (0, None, False), "train.log_every": (1, None, False), "train.val_every": (0, None, False),
    "train.val_samples": (1, None, False),
}


def option_ranges(options: dict[str, str]) -> dict[str, tuple[float, float | None, bool]]:
    """{command-line option: config key} -> {option: the key's range in RANGES}, for a command's OPTION_RANGES."""
    return {option: RANGES[key] for option, key in options.items()}


def _range_text(lo: float, hi: float | None, open_lo: bool) -> str:
    if hi is not None:
        return f"in [{lo:g}, {hi:g}]"
    return f"{'>' if open_lo else '>='} {lo:g}"


def _coerce(key: str, value: Any, default: Any) -> Any:
    """Type-check `value` against the field's default; tuples accept JSON lists."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise VLPError(f"config {key}: expected true/false, got {value!r}")
    if isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise VLPError(f"config {key}: expected an integer, got {value!r}")
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise VLPError(f"config {key}: expected a number, got {value!r}")
    if isinstance(default, tuple):
        if isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            kind = type(default[0]) if default else float
            if kind is int and any(isinstance(v, float) and not v.is_integer() for v in value):
                raise VLPError(f"config {key}: expected a list of integers, got {value!r}")
            if any(v != v or v in (float("inf"), float("-inf")) for v in value):
                raise VLPError(f"config {key}: expected finite numbers, got {value!r}")
            return tuple(kind(v) for v in value)
        raise VLPError(f"config {key}: expected a list of numbers, got {value!r}")
    if isinstance(default, str):
        if isinstance(value, str):
            return value
        raise VLPError(f"config {key}: expected a string, got {value!r}")
    raise VLPError(f"config {key}: unsupported type")


def _check_range(key: str, value: Any) -> None:
    """A numeric field's value against RANGES (and finite): VLPError naming the key otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    if value != value or value in (float("inf"), float("-inf")):
        raise VLPError(f"config {key}: must be a finite number, got {value!r}")
    if key not in RANGES:
        return
    lo, hi, open_lo = RANGES[key]
    if value < lo or (open_lo and value == lo) or (hi is not None and value > hi):
        raise VLPError(f"config {key}: must be {_range_text(lo, hi, open_lo)}, got {value!r}")


def apply(cfg: Config, changes: dict, source: str = "override") -> Config:
    """Apply nested `{"section": {"field": value}}` changes in place (type- and range-checked); return cfg.
    `source` (a preset, a config file, `--set`, ...) starts every error message."""
    for section, fields in changes.items():
        if section not in SECTIONS:
            raise VLPError(f"{source}: unknown config section {section!r}; sections: {', '.join(SECTIONS)}")
        if not isinstance(fields, dict):
            raise VLPError(f"{source}: config section {section!r} must be an object")
        obj = getattr(cfg, section)
        names = {f.name for f in dataclasses.fields(obj)}
        for name, value in fields.items():
            if name not in names:
                raise VLPError(f"{source}: unknown config key {section}.{name}; keys of {section}: {', '.join(sorted(names))}")
            key = f"{section}.{name}"
            try:
                value = _coerce(key, value, getattr(obj, name))
            except VLPError as e:
                raise VLPError(f"{source}: {e}") from None
            setattr(obj, name, value)
    try:
        validate(cfg)
    except VLPError as e:
        raise VLPError(f"{source}: {e}") from None
    return cfg


def parse_set(items: list[str]) -> dict:
    """`["model.bev_channels=64", "vlp.mode=alp"]` -> nested changes (values parsed as JSON, else str)."""
    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise VLPError(f"--set {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        if key.count(".") != 1:
            raise VLPError(f"--set {item!r}: the key must be section.field, e.g. model.bev_channels")
        section, name = key.split(".")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.setdefault(section, {})[name] = value
    return out


def read_config_file(path: str | Path) -> dict:
    """A JSON file of config changes, nested as the presets are (`{"model": {...}, "train": {...}}`,
    listing only what it changes; `_`-prefixed keys such as `"_comment"` are notes). The one reader of
    presets and `train --config` files: keys and types are checked when the changes are applied."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise VLPError(f"config file {path} does not exist") from None
    except IsADirectoryError:
        raise VLPError(f"config file {path} is a folder, not a JSON file") from None
    except UnicodeDecodeError:
        raise VLPError(f"config file {path} is not UTF-8 text") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise VLPError(f"config file {path} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise VLPError(f"config file {path}: expected a JSON object of sections (model, vlp, train, data), "
                       f"got {type(data).__name__}")
    return {k: v for k, v in data.items() if not k.startswith("_")}


def load_preset(name: str) -> dict:
    path = PRESET_DIR / f"{name}.json"
    if not path.exists():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.json"))
        raise VLPError(f"unknown preset {name!r} (no {path}); presets: {', '.join(known)}")
    return read_config_file(path)


def config_file_source(path: str | Path) -> dict:
    """What a run records about its `--config` file: `{"path": absolute path, "sha256": hex}`."""
    p = Path(path).resolve()
    return {"path": str(p), "sha256": sha256_file(p)}


def build(preset: str | None = None, changes: dict | None = None, set_items: list[str] | None = None,
          config_file: str | Path | None = None) -> Config:
    """Defaults <- preset file <- `config_file` (train --config) <- explicit changes (CLI flags) <- `--set` items."""
    cfg = Config()
    if preset:
        apply(cfg, load_preset(preset), source=f"preset {preset}")
    if config_file:
        apply(cfg, read_config_file(config_file), source=f"config file {config_file}")
    if changes:
        apply(cfg, changes, source="option")
    if set_items:
        apply(cfg, parse_set(set_items), source="--set")
    return cfg


def from_dict(d: dict) -> Config:
    """Rebuild a Config from `Config.to_dict()` (e.g. RUN/config.json); unknown keys are errors."""
    return apply(Config(), {k: v for k, v in d.items() if k in SECTIONS}, source="config.json")


# Model sizes fixed by the data (the targets `vlp/model/data.py` gives): a different value is refused here, not
# as a shape error deep in torch. tests/test_safety.py checks them against their sources.
DATA_FIXED = {
    "num_classes": (5, "the occupancy classes the rasteriser draws (vehicle, pedestrian, divider, ped_crossing, "
                       "boundary: vlp/model/data.py OCC_CLASSES)"),
    "fut_steps": (6, "the future waypoints of the samples table (ego_fut_traj, 6 x 2: 3 s at 2 Hz)"),
    "num_commands": (3, "the driving commands (right, left, straight: vlp/core/contracts.py COMMANDS)"),
}
MAX_HISTORY = 40  # previous keyframes: a 20 s nuScenes scene has about 40; older frames repeat its first
MIN_FEATURE_PX = 2  # the backbone's output must keep at least this many pixels per side


def _check_tuples(m: "ModelConfig") -> None:
    """Tuple fields: length, order, positivity and finiteness."""
    ch = m.backbone_channels
    if len(ch) == 0 or any(not float(c).is_integer() or c < 1 for c in ch):
        raise VLPError(f"config model.backbone_channels: expected a non-empty list of positive integers "
                       f"(channels of the stem and each stage), got {list(ch)!r}")
    for name in ("x_range", "y_range", "z_range"):
        v = getattr(m, name)
        if len(v) != 2 or any(x != x or x in (float("inf"), float("-inf")) for x in v) or not v[0] < v[1]:
            raise VLPError(f"config model.{name}: expected two finite, increasing numbers in metres [low, high], "
                           f"got {list(v)!r}")


def validate(cfg: Config) -> None:
    _check_tuples(cfg.model)
    for section in SECTIONS:  # every numeric field in its range (RANGES), whoever set it; first, so the
        for f in dataclasses.fields(getattr(cfg, section)):  # checks below see no zero divisor
            _check_range(f"{section}.{f.name}", getattr(getattr(cfg, section), f.name))
    if cfg.vlp.mode not in VLP_MODES:
        raise VLPError(f"config vlp.mode: {cfg.vlp.mode!r} is not one of {', '.join(VLP_MODES)}")
    if cfg.vlp.negatives_for not in NEGATIVES_FOR:
        raise VLPError(f"config vlp.negatives_for: {cfg.vlp.negatives_for!r} is not one of {', '.join(NEGATIVES_FOR)}")
    m = cfg.model
    for name, (want, why) in DATA_FIXED.items():
        if getattr(m, name) != want:
            raise VLPError(f"config model.{name}: must be {want}, {why}; got {getattr(m, name)!r}")
    if m.history > MAX_HISTORY:
        raise VLPError(f"config model.history: at most {MAX_HISTORY} previous keyframes (a 20 s scene has about 40; "
                       f"older ones repeat its first frame), got {m.history}")
    stride = 2 ** len(m.backbone_channels)
    for name in ("image_h", "image_w"):
        if getattr(m, name) < MIN_FEATURE_PX * stride:
            raise VLPError(f"config model.{name}: at least {MIN_FEATURE_PX * stride} pixels (the backbone's "
                           f"{len(m.backbone_channels)} stride-2 stages must leave {MIN_FEATURE_PX} per side), "
                           f"got {getattr(m, name)}")
    if m.bev_channels % m.planner_heads:
        raise VLPError(f"config model.bev_channels={m.bev_channels} is not divisible by model.planner_heads={m.planner_heads}")
    if m.depth_max <= m.depth_min:  # (depth_bins >= 1: RANGES)
        raise VLPError("config model.depth_*: need depth_bins >= 1 and depth_max > depth_min")
    if cfg.train.device not in DEVICES:
        raise VLPError(f"config train.device: {cfg.train.device!r} is not one of {', '.join(DEVICES)}")
    if cfg.train.precision not in PRECISIONS:
        raise VLPError(f"config train.precision: {cfg.train.precision!r} is not one of {', '.join(PRECISIONS)}")
    if cfg.data.command not in ("gt-future", "route"):
        raise VLPError(f"config data.command: {cfg.data.command!r} is not gt-future or route")
    if m.planner_base not in ("none", "ego-mlp"):
        raise VLPError(f"config model.planner_base: {m.planner_base!r} is not none or ego-mlp")
    if not m.head_query and not (m.residual_ego or m.front_band):
        raise VLPError("config model.head_query=false leaves the waypoint head nothing to read: set model.residual_ego=true "
                       "or model.front_band=true (or keep model.head_query=true)")
    if m.residual_ego and m.planner_base != "ego-mlp":
        raise VLPError("config model.residual_ego reads the planner base's standardised ego inputs: it needs "
                       "model.planner_base=ego-mlp")
    if m.planner_base == "ego-mlp" and not (m.use_ego_status and m.use_can_bus and m.use_ego_hist):
        raise VLPError("config model.planner_base=ego-mlp reads the ego status, CAN bus and past trajectory: "
                       "it needs model.use_ego_status, model.use_can_bus and model.use_ego_hist true (camera+ego)")
    if cfg.train.occ_norm not in ("mean", "positives"):
        raise VLPError(f"config train.occ_norm: {cfg.train.occ_norm!r} is not mean or positives")
    if m.splat not in ("matmul", "index_add"):
        raise VLPError(f"config model.splat: {m.splat!r} is not matmul or index_add")
