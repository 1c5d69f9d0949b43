"""Training configuration: dataclasses with commented defaults, presets as data, typed overrides.

A resolved config is `Config(model=..., vlp=..., train=..., data=...)`. Presets
(`vlp/presets/<name>.json`) list only the fields they change, nested by section:
`{"model": {"bev_channels": 32}, "train": {"batch_size": 2}}`. Command-line overrides
are `section.field=value` strings (`--set model.bev_channels=64`), parsed as JSON when
possible and type-checked against the field's default; an unknown key is a `VLPError`.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlp.errors import VLPError

PRESET_DIR = Path(__file__).parent / "presets"
VLP_MODES = ("none", "slp", "alp", "alp,slp")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")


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
    # BEV grid (vlp/grid.py convention) over VAD's range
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
    bev_pos: bool = True  # a learned projection of the cells' sine positional encoding added to the lifted BEV (the features ALP pools know where they are)
    fut_steps: int = 6  # future waypoints per command (3 s at 2 Hz)
    num_commands: int = 3  # right, left, straight (VAD's order)


REGIMES = {  # train --regime NAME sets these model fields together
    "camera-only": {"align_history": False, "use_can_bus": False, "use_ego_status": False, "use_ego_hist": False},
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
    negatives: int = 0  # K texts drawn from the text bank per step as extra ALP / SLP negatives (0: in-batch only)


@dataclass
class TrainConfig:
    epochs: int = 12  # the cosine schedule spans all epochs; --max-steps only stops early
    max_steps: int = 0  # stop after this many optimizer steps (0: run all epochs)
    batch_size: int = 4  # samples per process per step
    lr: float = 2e-4  # AdamW, the paper's
    weight_decay: float = 0.01  # AdamW, the paper's
    warmup_steps: int = 0  # linear warm-up before the cosine decay
    min_lr_ratio: float = 0.01  # cosine decays to lr * min_lr_ratio
    grad_clip: float = 35.0  # max global grad norm (VAD uses 35)
    w_plan: float = 1.0  # weight of the planning L1 loss
    w_occ: float = 1.0  # weight of the occupancy loss
    focal_gamma: float = 2.0  # focal loss gamma for occupancy (0: plain BCE)
    occ_pos_weight: float = 2.0  # extra weight on positive occupancy cells (sparse classes)
    w_depth: float = 0.0  # weight of the training-only depth loss on the Lift-Splat bins from LIDAR_TOP points (vlp/depth.py); 0: off
    seed: int = 0
    num_workers: int = 0  # DataLoader workers (0: load in the training process)
    threads: int = 0  # torch intra-op threads (0: torch's default; 1 is often faster on a busy shared machine)
    log_every: int = 1  # write a metrics.jsonl row every N steps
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


SECTIONS = {"model": ModelConfig, "vlp": VLPConfig, "train": TrainConfig, "data": DataConfig}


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
            return tuple(kind(v) for v in value)
        raise VLPError(f"config {key}: expected a list of numbers, got {value!r}")
    if isinstance(default, str):
        if isinstance(value, str):
            return value
        raise VLPError(f"config {key}: expected a string, got {value!r}")
    raise VLPError(f"config {key}: unsupported type")


def apply(cfg: Config, changes: dict, source: str = "override") -> Config:
    """Apply nested `{"section": {"field": value}}` changes in place (type-checked); return cfg."""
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
            setattr(obj, name, _coerce(f"{section}.{name}", value, getattr(obj, name)))
    validate(cfg)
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


def load_preset(name: str) -> dict:
    path = PRESET_DIR / f"{name}.json"
    if not path.exists():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.json"))
        raise VLPError(f"unknown preset {name!r} (no {path}); presets: {', '.join(known)}")
    data = json.loads(path.read_text())
    return {k: v for k, v in data.items() if not k.startswith("_")}  # "_comment" keys are notes


def build(preset: str | None = None, changes: dict | None = None, set_items: list[str] | None = None) -> Config:
    """Defaults <- preset file <- explicit changes (CLI flags) <- `--set` items."""
    cfg = Config()
    if preset:
        apply(cfg, load_preset(preset), source=f"preset {preset}")
    if changes:
        apply(cfg, changes, source="option")
    if set_items:
        apply(cfg, parse_set(set_items), source="--set")
    return cfg


def from_dict(d: dict) -> Config:
    """Rebuild a Config from `Config.to_dict()` (e.g. RUN/config.json); unknown keys are errors."""
    return apply(Config(), {k: v for k, v in d.items() if k in SECTIONS}, source="config.json")


def validate(cfg: Config) -> None:
    if cfg.vlp.mode not in VLP_MODES:
        raise VLPError(f"config vlp.mode: {cfg.vlp.mode!r} is not one of {', '.join(VLP_MODES)}")
    m = cfg.model
    if m.bev_channels % m.planner_heads:
        raise VLPError(f"config model.bev_channels={m.bev_channels} is not divisible by model.planner_heads={m.planner_heads}")
    if m.depth_bins < 1 or m.depth_max <= m.depth_min:
        raise VLPError("config model.depth_*: need depth_bins >= 1 and depth_max > depth_min")
    if cfg.train.device not in ("cpu", "cuda"):
        raise VLPError(f"config train.device: {cfg.train.device!r} is not cpu or cuda")
    if cfg.train.precision not in PRECISIONS:
        raise VLPError(f"config train.precision: {cfg.train.precision!r} is not one of {', '.join(PRECISIONS)}")
    if m.history < 0:
        raise VLPError(f"config model.history={m.history}: must be >= 0 previous keyframes")
    if m.splat not in ("matmul", "index_add"):
        raise VLPError(f"config model.splat: {m.splat!r} is not matmul or index_add")
    if cfg.vlp.negatives < 0:
        raise VLPError(f"config vlp.negatives: {cfg.vlp.negatives} must be >= 0")
    if cfg.train.batch_size < 1 or cfg.train.epochs < 1:
        raise VLPError("config train.batch_size and train.epochs must be >= 1")
