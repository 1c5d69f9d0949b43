"""Reference planners evaluated with the same metrics as the camera model (no images, no map).

* `const-vel`: constant-velocity extrapolation of the ego's current speed along its current
  heading (the ego frame's x axis): `x_t = speed * t`, `y_t = 0`, t = 0.5, 1.0, ..., 3.0 s.
* `const-vel-yaw`: constant speed and yaw rate (CTRV): heading `theta_t = yaw_rate * t`,
  `x_t = speed * sin(theta_t) / yaw_rate`, `y_t = speed * (1 - cos(theta_t)) / yaw_rate`
  (straight when |yaw_rate| < 1e-4 rad/s); yaw rate > 0 turns left (z up).
* `ego-mlp`: AD-MLP style (Zhai et al. 2023, "Rethinking the open-loop evaluation of
  end-to-end autonomous driving in nuScenes"): an MLP from the ego status
  `[vx, vy, ax, ay, yaw_rate, speed]` and the driving command one-hot (right, left, straight)
  to the 6 future waypoints, trained with an L1 loss on the valid steps of the train split.
  Deterministic for a seed (CPU, fixed shuffling generator). The known sanity anchor: on real
  nuScenes such a model matches or beats camera planners in open-loop L2.
* `ego-mlp-full`: the same MLP and training fed every ego input the camera+ego model gets
  (`vlp.model.config.REGIMES`, `vlp/model/data.py`), no images: the ego status, the command, the CAN bus (9: speed,
  accelerations, yaw rate, the pose delta from the previous keyframe = the aligned history frame's
  `hist_T`), the 2 s past trajectory (`ego_hist_traj` 4 x 2 + its mask, VAD's optional input) and the
  previous keyframe's CAN bus (what the history frame's `hist_can_bus` carries; a scene's first keyframe
  repeats its own, as `history_indices` does). The blind reference a camera planner has to beat
  ("Is Ego Status All You Need?", Li et al. 2024).

Every baseline returns the predict-style dict of `vlp.train.infer.predict` (minus occupancy):
`{"sample_token": [...], "traj": (N, 6, 2) float32, "n_params": int, "latency_ms": float}`.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.log import progress as progress_bar
from vlp.eval.choices import BASELINES
from vlp.eval.metrics import table_column
from vlp.model.data import driving_command_ids

MLP_BASELINES = ("ego-mlp", "ego-mlp-full")  # the baselines fit on a train split
N_STEPS = 6
DT_S = 0.5
N_COMMANDS = 3  # 0 right, 1 left, 2 straight (VAD's order)


def const_velocity(ego_status: np.ndarray, use_yaw_rate: bool = False, n_steps: int = N_STEPS, dt: float = DT_S) -> np.ndarray:
    """Extrapolate `ego_status (N, 6)` = [vx, vy, ax, ay, yaw_rate, speed] to waypoints `(N, T, 2)`."""
    st = np.asarray(ego_status, dtype=np.float64)
    if st.ndim != 2 or st.shape[1] < 6:
        raise ValueError(f"ego_status must be (N, 6), got {st.shape}")
    speed = st[:, 5:6]  # (N, 1)
    t = dt * np.arange(1, n_steps + 1)[None, :]  # (1, T)
    if not use_yaw_rate:
        return np.stack([speed * t, np.zeros_like(speed * t)], axis=-1).astype(np.float32)
    w = st[:, 4:5]  # (N, 1)
    small = np.abs(w) < 1e-4
    w_safe = np.where(small, 1.0, w)
    theta = w * t  # (N, T)
    x = np.where(small, speed * t, speed * np.sin(theta) / w_safe)
    y = np.where(small, 0.0, speed * (1.0 - np.cos(theta)) / w_safe)
    return np.stack([x, y], axis=-1).astype(np.float32)  # (N, T, 2)


# --------------------------------------------------------------------------- ego-status MLP


@dataclass
class EgoMLPConfig:
    hidden: int = 128  # width of the hidden layers
    layers: int = 2  # hidden layers (Linear + ReLU each)
    epochs: int = 150  # passes over the train split ...
    max_steps: int = 2000  # ... but at most this many optimizer steps (about 17 epochs of 30k samples)
    batch_size: int = 256  # samples per step
    lr: float = 1e-3  # Adam, cosine-decayed to 1% over all steps
    weight_decay: float = 0.0  # Adam weight decay
    seed: int = 0  # init and shuffling


def ego_mlp_features(ego_status: np.ndarray, command_id: np.ndarray) -> np.ndarray:
    """`(N, 6 + 3)` float32: ego status then the command one-hot."""
    st = np.asarray(ego_status, dtype=np.float32)
    cmd = np.asarray(command_id, dtype=np.int64)
    if cmd.min(initial=0) < 0 or cmd.max(initial=0) >= N_COMMANDS:
        raise VLPError(f"samples.command_id outside 0..{N_COMMANDS - 1}: {sorted(set(cmd.tolist()))[:5]}")
    return np.concatenate([st, np.eye(N_COMMANDS, dtype=np.float32)[cmd]], axis=1)


def ego_mlp_full_features(samples, command_id: np.ndarray | None = None) -> np.ndarray:
    """`(N, 6 + 3 + 9 + 8 + 4 + 9)` float32 for every samples row: ego status, command one-hot, CAN bus, the
    2 s past trajectory (4 previous keyframes' positions, zero where masked) and its mask, the previous
    keyframe's CAN bus (the row's own at a scene's first keyframe). `command_id`: the command source's ids
    (default the samples table's `command_id`, VAD's GT-future rule)."""
    status = np.nan_to_num(table_column(samples, "ego_status", (6,)).astype(np.float32))
    cmd = table_column(samples, "command_id").astype(np.int64) if command_id is None else np.asarray(command_id, np.int64)
    can = np.nan_to_num(table_column(samples, "can_bus", (9,)).astype(np.float32))
    hist = np.nan_to_num(table_column(samples, "ego_hist_traj", (4, 2)).astype(np.float32))
    hmask = table_column(samples, "ego_hist_mask", (4,)).astype(bool)
    tokens = table_column(samples, "sample_token").astype(str)
    prev = table_column(samples, "prev_sample_token").astype(str)
    index = {t: i for i, t in enumerate(tokens)}
    prow = np.array([index.get(p, i) for i, p in enumerate(prev)], dtype=np.int64)
    return np.concatenate([ego_mlp_features(status, cmd), can, (hist * hmask[..., None]).reshape(len(hist), -1),
                           hmask.astype(np.float32), can[prow]], axis=1).astype(np.float32)


def _build_mlp(in_dim: int, cfg: EgoMLPConfig):
    import torch.nn as nn

    layers, d = [], in_dim
    for _ in range(cfg.layers):
        layers += [nn.Linear(d, cfg.hidden), nn.ReLU()]
        d = cfg.hidden
    layers.append(nn.Linear(d, N_STEPS * 2))
    return nn.Sequential(*layers)


class EgoMLP:
    """The trained MLP with its input normalisation; `predict(features) -> (N, 6, 2)`."""

    def __init__(self, net, mean: np.ndarray, std: np.ndarray, cfg: EgoMLPConfig, info: dict):
        self.net, self.mean, self.std, self.cfg, self.info = net, mean, std, cfg, info

    @property
    def n_params(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    def predict(self, feats: np.ndarray) -> np.ndarray:
        import torch

        x = torch.from_numpy(((feats - self.mean) / self.std).astype(np.float32))  # (N, 9)
        self.net.eval()
        with torch.no_grad():
            out = self.net(x).reshape(-1, N_STEPS, 2)  # (N, 6, 2)
        return out.numpy().astype(np.float32)

    def state(self) -> dict:
        return {"net": self.net.state_dict(), "mean": self.mean, "std": self.std,
                "config": dataclasses.asdict(self.cfg), "info": self.info}


def train_ego_mlp(feats: np.ndarray, traj: np.ndarray, mask: np.ndarray, cfg: EgoMLPConfig = EgoMLPConfig(),
                  progress: bool = False) -> EgoMLP:
    """Fit the MLP: `feats (N, 9)`, GT `traj (N, 6, 2)`, `mask (N, 6)`; L1 on the valid steps."""
    import torch

    from vlp.model.model import fit_l1  # defers torch: this module stays light for the CLI

    if len(feats) == 0:
        raise VLPError("ego-mlp: the train split has no samples")
    mask = np.asarray(mask, dtype=bool)
    traj = np.where(mask[..., None], np.nan_to_num(np.asarray(traj, dtype=np.float32)), 0.0)
    mean = feats.mean(0)
    std = feats.std(0)
    std = np.where(std > 1e-6, std, 1.0).astype(np.float32)
    torch.manual_seed(cfg.seed)
    net = _build_mlp(feats.shape[1], cfg)
    x = torch.from_numpy(((feats - mean) / std).astype(np.float32))  # (N, 9)
    y = torch.from_numpy(traj.astype(np.float32))  # (N, 6, 2)
    m = torch.from_numpy(mask.astype(np.float32))[..., None]  # (N, 6, 1)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = (len(x) + cfg.batch_size - 1) // cfg.batch_size
    total = max(1, min(cfg.epochs * steps_per_epoch, cfg.max_steps))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + np.cos(np.pi * min(s, total) / total)))
    gen = torch.Generator().manual_seed(cfg.seed)

    t0 = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small MLP: threading only adds overhead (and contention)
    bar = progress_bar(total=total, desc="ego-mlp", unit="step", disable=not progress, leave=False)
    try:
        loss_val = fit_l1(net, opt, sched, x, y, m, cfg.batch_size, gen, total, on_step=lambda: bar.update(1))
    finally:
        bar.close()
        torch.set_num_threads(threads)
    info = {"n_train": int(len(x)), "steps": total, "final_loss_l1": loss_val, "train_s": time.perf_counter() - t0}
    return EgoMLP(net, mean.astype(np.float32), std, cfg, info)


# --------------------------------------------------------------------------- predict-style dicts


def _latency_ms(fn, n: int, repeats: int = 3) -> float:
    """Median wall time per sample of `fn()` over a few repeats, milliseconds."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times)) / max(n, 1)


def baseline_predict(name: str, samples, train_rows: np.ndarray | None, eval_rows: np.ndarray,
                     mlp_cfg: EgoMLPConfig = EgoMLPConfig(), progress: bool = False,
                     command: str = "gt-future") -> tuple[dict, EgoMLP | None]:
    """Predict the eval rows of the samples table with a baseline.

    `samples`: pyarrow Table (or mapping of arrays) with `sample_token, ego_status (6),
    command_id, ego_fut_traj (6x2), ego_fut_mask (6)`. `train_rows`: rows to fit `ego-mlp` on.
    Returns `(predict dict, the trained EgoMLP or None)`.
    """
    if name not in BASELINES:
        raise VLPError(f"unknown baseline {name!r}; baselines: {', '.join(BASELINES)}")
    tokens = table_column(samples, "sample_token")
    status = table_column(samples, "ego_status", (6,)).astype(np.float32)
    bad = ~np.isfinite(status[eval_rows]).all(1)
    if bad.any():
        raise VLPError(f"samples.ego_status is not finite for sample {tokens[eval_rows][bad][0]} ({int(bad.sum())} samples)")
    st = status[eval_rows]
    model = None
    if name in ("const-vel", "const-vel-yaw"):
        yaw = name == "const-vel-yaw"
        traj = const_velocity(st, use_yaw_rate=yaw)
        latency = _latency_ms(lambda: const_velocity(st, use_yaw_rate=yaw), len(st))
        n_params = 0
    else:
        if train_rows is None or len(train_rows) == 0:
            raise VLPError(f"{name} needs train samples (the train split is empty)")
        cmd = driving_command_ids(samples, command)
        feats_all = (ego_mlp_full_features(samples, cmd) if name == "ego-mlp-full"
                     else ego_mlp_features(np.nan_to_num(status), cmd))
        fut = table_column(samples, "ego_fut_traj", (N_STEPS, 2)).astype(np.float32)
        fmask = table_column(samples, "ego_fut_mask", (N_STEPS,)).astype(bool) & np.isfinite(fut).all(-1)
        model = train_ego_mlp(feats_all[train_rows], fut[train_rows], fmask[train_rows], mlp_cfg, progress=progress)
        feats = feats_all[eval_rows]
        traj = model.predict(feats)
        latency = _latency_ms(lambda: model.predict(feats), len(feats))
        n_params = model.n_params
    pred = {"sample_token": [str(t) for t in tokens[eval_rows]], "traj": traj.astype(np.float32),
            "n_params": int(n_params), "latency_ms": float(latency)}
    return pred, model
