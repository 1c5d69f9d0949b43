"""The training loop: planning + occupancy losses, plus ALP / SLP from the embedding cache.

`train(cfg, out_dir, resume=False)` writes
  RUN/config.json       the full resolved config (+ "_run": LM dim, world size, dataset sizes, and where
                        the config came from: preset, --config file path + sha256, --set items)
  RUN/metrics.jsonl     one row per logged step: step, epoch, lr, loss terms, samples/s; with
                        train.val_every > 0 also one row per validation pass, marked "split": "val"
                        (planning L2 and the losses over a fixed subset of data.val_split)
  RUN/tb/               the same scalars (and the step time) as TensorBoard events (train.tensorboard)
  RUN/checkpoints/last.pt and epoch-NNN.pt (atomic; model/losses/optimizer/scheduler/rng/step/config),
                        best.pt: the step with the lowest val L2 so far (train.val_every > 0)
The LM never runs: `vlp.core.bank.TextBank` loads the cached embeddings once and each step indexes
them with the batch's integer rows. Data order is a function of (seed, epoch) only, and the
checkpoint holds every RNG state, so `resume=True` continues with the very step an
uninterrupted run would take. Multi-process data parallel: run under
`torchrun --nproc_per_node=N cli.py train ...` (gloo on CPU, NCCL on CUDA).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_folder, write_bytes_atomic, write_json_atomic, writer_lock
from vlp.core.resources import check_fits
from vlp.model.config import Config, from_dict
from vlp.core.log import get_logger
from vlp.train.monitor import VAL_SEED_OFFSET, open_tensorboard, tb_scalars, val_pass, val_subset
from vlp.train.rng import rng_state, seed_all, set_rng_state
from vlp.core.log import progress as progress_bar
from vlp.model.model import DrivingModel, count_params, ego_features, fit_ego_base, select_command
from vlp.core.losses import ALPLoss, SLPLoss
from vlp.model.depth import depth_loss, feature_hw
from vlp.core.bank import (EMBEDDINGS_RECORD, NegativePool, TextBank, describe_embeddings, embeddings_identity,
                           negative_seed, same_embeddings)
from vlp.core.sealed import seal, unseal
from vlp.model.data import DrivingDataset, collate, to_device
from vlp.model import precision as P

CKPT_FORMAT = 1
log = get_logger(__name__)


# ---------------------------------------------------------------------- distributed
class Dist:
    """Rank / world size from torchrun's environment; a no-op single process otherwise."""

    def __init__(self, device: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.enabled = self.world > 1
        if device == "cuda":
            if not torch.cuda.is_available():
                raise VLPError("--device cuda: no CUDA device is available")
            torch.cuda.set_device(self.local_rank)
            self.device = torch.device("cuda", self.local_rank)
        else:
            self.device = torch.device("cpu")
        if self.enabled and not torch.distributed.is_initialized():
            torch.distributed.init_process_group(backend="nccl" if device == "cuda" else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_true(self, flag: bool) -> bool:
        if not self.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=self.device)
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MIN)
        return bool(t.item() > 0)

    def mean_of(self, values: dict) -> dict:
        """{name: scalar tensor} -> {name: float}, averaged over ranks (for logging)."""
        keys = list(values)  # the same order on every rank
        t = torch.stack([values[k].float().reshape(()) for k in keys]).to(self.device)
        if self.enabled:
            torch.distributed.all_reduce(t)
            t = t / self.world
        return dict(zip(keys, t.tolist()))

    def barrier(self):
        if self.enabled:
            torch.distributed.barrier()

    def close(self):
        if self.enabled and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


# ---------------------------------------------------------------------- losses
def planning_loss(traj_all, command, gt, mask):
    """L1 on the GT command's 6 waypoints over valid steps. traj_all (B,3,6,2), gt (B,6,2), mask (B,6)."""
    pred = select_command(traj_all, command).float()  # (B, 6, 2)
    m = mask.float()[..., None]  # (B, 6, 1)
    return ((pred - gt).abs() * m).sum() / (m.sum() * 2).clamp(min=1.0)


def occupancy_loss(logits, target, gamma: float, pos_weight: float, norm: str = "mean"):
    """Focal BCE (gamma 0: plain BCE) over (B, K, H, W) occupancy logits, positives up-weighted.
    norm "mean": averaged over all cells; "positives": per class, the sum over the batch's cells divided
    by that class's positive cells (at least 1), then averaged over the K classes."""
    t = target.float()
    bce = F.binary_cross_entropy_with_logits(logits.float(), t, reduction="none")  # (B, K, H, W) in float32
    if gamma > 0:
        p_t = torch.exp(-bce)
        bce = (1 - p_t) ** gamma * bce
    w = 1.0 + (pos_weight - 1.0) * t
    if norm == "positives":
        per_class = (w * bce).sum(dim=(0, 2, 3)) / t.sum(dim=(0, 2, 3)).clamp(min=1.0)  # (K,)
        return per_class.mean()
    return (w * bce).mean()


class TrainModule(nn.Module):
    """The driving model plus the training-only VLP losses (adapters + logit scales)."""

    def __init__(self, cfg: Config, text_dim: int | None):
        super().__init__()
        self.cfg = cfg
        self.model = DrivingModel(cfg.model)
        c = cfg.model.bev_channels
        self.alp = self.slp = None
        self.neg_pools: dict = {}  # {"alp" | "slp": NegativePool} for vlp.negatives (set by train())
        self.neg_step = 0  # the optimizer step the next forward belongs to: seeds its negatives (set by train())
        self.neg_rank = 0  # this process's rank: each rank draws its own negatives
        if cfg.use_alp or cfg.use_slp:
            if cfg.use_alp:
                self.alp = ALPLoss(text_dim, c)
            if cfg.use_slp:
                self.slp = SLPLoss(text_dim, c)
        # the stop-point head (train.w_stop, issue 19): training-only, as ALP's / SLP's projections; made last so
        # that every other parameter starts as it does without it
        # with model.front_band it reads the band's features: the image path told where the ego must stop
        stop_in = cfg.model.front_band_dim if cfg.model.front_band else c
        self.stop = nn.Linear(stop_in, 2) if cfg.train.w_stop > 0 else None  # [gap / STOP_CLIP_M, flag logit]

    def forward(self, batch: dict, bank_emb: torch.Tensor | None, gather: bool = False, text: dict | None = None) -> dict:
        """Loss dict. Text embeddings are `bank_emb[rows]` (the cache lookup), or given in `text`
        ({"alp": (M, D), "slp": (B, D)}, e.g. from an LM run live, as bench/bench_vlp_step.py does)."""
        cfg = self.cfg
        out = self.model(batch)
        losses = {
            "loss_plan": planning_loss(out["traj"], batch["command"], batch["traj"], batch["traj_mask"]),
            "loss_occ": occupancy_loss(out["occ_logits"], batch["occ"], cfg.train.focal_gamma, cfg.train.occ_pos_weight,
                                       cfg.train.occ_norm),
        }
        total = cfg.train.w_plan * losses["loss_plan"] + cfg.train.w_occ * losses["loss_occ"]
        if cfg.train.w_depth > 0 and out["depth_logits"] is not None:  # (None: the blind twin has no depth bins)
            losses["loss_depth"] = depth_loss(out["depth_logits"], batch["depth"])
            total = total + cfg.train.w_depth * losses["loss_depth"]
        if self.alp is not None:
            rows = batch["alp_rows"]  # (M,)
            text_a = bank_emb[rows].float() if text is None else text["alp"]  # (M, D) the cache lookup
            bev, masks, bidx = out["bev"], batch["alp_masks"], batch["alp_batch"]
            neg = self.negatives("alp", rows, batch.get("scene", ()), bank_emb)  # (K,) bank rows or None
            # the loss all-gathers over the ranks itself when `gather` (vlp.core.losses)
            la = self.alp(bev, masks, bidx, text_a, rows, *(() if neg is None else (bank_emb[neg].float(), neg)), gather=gather)
            losses["loss_alp"] = la["loss_alp"]
            losses["alp_acc"] = la.get("alp_acc", torch.tensor(float("nan")))
            total = total + cfg.vlp.w_alp * la["loss_alp"]
        if self.slp is not None:
            rows = batch["slp_rows"]  # (B,)
            text_s = bank_emb[rows].float() if text is None else text["slp"]  # (B, D)
            ego = out["ego_feat"]
            neg = self.negatives("slp", rows, batch.get("scene", ()), bank_emb)  # (K,) bank rows or None
            ls = self.slp(ego, text_s, rows, *(() if neg is None else (bank_emb[neg].float(), neg)), gather=gather)
            losses["loss_slp"] = ls["loss_slp"]
            losses["slp_acc"] = ls.get("slp_acc", torch.tensor(float("nan")))
            total = total + cfg.vlp.w_slp * ls["loss_slp"]
        if self.stop is not None:
            ls = stop_loss(self.stop(out["band_feat" if cfg.model.front_band else "ego_feat"].float()), batch["stop"])
            losses.update(ls)
            total = total + cfg.train.w_stop * ls["loss_stop"]
        losses["loss"] = total
        return losses

    def negatives(self, paradigm: str, rows, scenes, bank_emb):
        """K = `cfg.negatives_of(paradigm)` bank rows drawn from the pool of `paradigm` (the training
        texts minus the batch's `rows` and its `scenes`' texts, `NegativePool`) by a generator seeded
        with (train.seed, step, rank, paradigm); None when off or without a pool."""
        k = self.cfg.negatives_of(paradigm)
        pool = self.neg_pools.get(paradigm)
        if not k or bank_emb is None or pool is None:
            return None
        g = torch.Generator().manual_seed(negative_seed(self.cfg.train.seed, self.neg_step, self.neg_rank, paradigm))
        return pool.draw(rows, scenes, k, generator=g)


def record_embeddings(run: Path, bank: TextBank, resume: bool) -> None:
    """RUN/embeddings.json: which embedding cache the run trains on (vlp.core.bank.embeddings_identity), so that
    a run and its comparisons can be tied to the same vectors (the experiment runner checks a committed run's
    against the WORK it would be compared with). A resumed run must find the same cache."""
    now = embeddings_identity(bank.manifest)
    path = Path(run) / EMBEDDINGS_RECORD
    if resume and path.exists():
        try:
            was = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise VLPError(f"{path}: unreadable ({e}); the run's record of its embeddings") from None
        if not same_embeddings(was, now):
            raise VLPError(f"--resume: {run} trained on {describe_embeddings(was)}, but {bank.lm}'s cache is now "
                           f"{describe_embeddings(now)}; embed again as before or start a new run")
        return
    Path(run).mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, now)


def stop_loss(pred: torch.Tensor, target: torch.Tensor) -> dict:
    """The stop-point loss: pred (B, 2) [gap, flag logit], target (B, 2) [gap / STOP_CLIP_M, flag]
    (vlp.model.data.stop_target) -> BCE on the flag plus L1 on the gap where flagged (`loss_stop`), and the
    batch's flag accuracy (`stop_acc`, logged)."""
    flag = target[:, 1]
    with torch.autocast(pred.device.type, enabled=False):
        pred = pred.float()
        bce = F.binary_cross_entropy_with_logits(pred[:, 1], flag)
        l1 = ((pred[:, 0] - target[:, 0]).abs() * flag).sum() / flag.sum().clamp(min=1)
    return {"loss_stop": bce + l1, "stop_acc": ((pred[:, 1] > 0).float() == flag).float().mean().detach()}


def fit_planner_base(model: DrivingModel, dataset, seed: int) -> dict:
    """Fit the planner's `EgoBase` (model.planner_base = ego-mlp) on every sample of the train `dataset`
    with the reference MLP's recipe (`vlp.model.fit_ego_base`), before the first step; returns its summary."""
    its = dataset.items
    feats = ego_features(torch.tensor([it.command for it in its]), torch.from_numpy(np.stack([it.ego_status for it in its])),
                         torch.from_numpy(np.stack([it.can_bus for it in its])), torch.from_numpy(np.stack([it.ego_hist for it in its])),
                         torch.from_numpy(np.stack([it.ego_hist_mask for it in its])))  # (N, 30)
    traj = torch.from_numpy(np.stack([it.traj for it in its]).astype(np.float32))  # (N, 6, 2)
    mask = torch.from_numpy(np.stack([it.traj_mask for it in its])) & torch.isfinite(traj).all(-1)  # (N, 6)
    base = model.planner.base
    dev = base.mean.device
    out = fit_ego_base(base.cpu(), feats, traj, mask, seed)
    base.to(dev)
    return out


def one_cycle_lambda(total: int, warm_share: float = 0.1, start: float = 1 / 25, end: float = 1e-4):
    """OneCycleLR's shape as a LambdaLR factor (the probe's schedule; defined for any number of steps, one
    included): from `start` up to 1 over the first `warm_share` of the steps, then a cosine down to `end`."""
    warm = max(1, round(warm_share * total))
    cosine = cosine_lambda(total, warm, end)  # the decay after the warm-up: the main schedule's cosine

    def f(s: int) -> float:
        return start + (1 - start) * s / warm if s < warm else cosine(s)
    return f


HEAD_KEYS = ("command", "ego_status", "ego_hist", "ego_hist_mask", "can_bus", "traj", "traj_mask", "stop", "front_band")


def head_parts(module: "TrainModule") -> list[nn.Module]:
    """What `train.head_epochs` trains: the planner's waypoint head, the front band (its CNN and dropout) and
    the stop head, where the model has them."""
    m = module.model
    return [p for p in (m.planner.head, m.front_band, m.planner.band_drop, module.stop) if p is not None]


def head_stage(module: "TrainModule", dataset, cfg: Config, prec: str, device, progress: bool = True) -> dict:
    """`train.head_epochs` (issue 19): after the main schedule, train the planner's waypoint head (+ the front band's
    CNN, + the stop head) again at the front-band probe's pace (bench/bench_frontcrop.py: AdamW at `head_lr`,
    OneCycleLR's shape (`one_cycle_lambda`), batch `head_batch_size`, the band augmented as in training) on the frozen model's
    ego features, computed once per train sample in eval mode. The main schedule's small lr and batch leave the
    head where it started (its last layer's weight norm 0.08 after 2,240 steps); the probe needs ~30 epochs at
    batch 32. Every other weight stays as it was; the loss is the planning L1 (+ `w_stop` x the stop loss).
    Deterministic for a seed (its own generator). -> {"epochs", "steps", "samples", "loss_plan", ...}."""
    from torch.utils.data import DataLoader

    tc = cfg.train
    model = module.model
    was = module.training
    module.eval()
    cache: dict = {k: [] for k in ("ego_feat", *HEAD_KEYS)}
    loader = DataLoader(dataset, batch_size=tc.batch_size, shuffle=False, collate_fn=collate)
    bar = progress_bar(total=len(dataset), disable=not progress, desc="head stage: ego features", unit="sample", logger=log)
    with torch.no_grad():
        for batch in loader:
            batch = to_device(batch, device)
            with P.autocast(prec, device):
                out = model(batch)
            cache["ego_feat"].append(out["ego_feat"].float())
            for k in HEAD_KEYS:
                if batch.get(k) is not None:
                    cache[k].append(batch[k])
            bar.update(len(batch["command"]))
    bar.close()
    data = {k: torch.cat(v) for k, v in cache.items() if v}
    n = len(data["ego_feat"])
    parts = head_parts(module)
    params = [p for part in parts for p in part.parameters()]
    frozen = {id(p): p.requires_grad for p in module.parameters()}
    for p in module.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    bs = min(tc.head_batch_size, n)
    spe = max(1, n // bs)
    total = tc.head_epochs * spe
    opt = torch.optim.AdamW(params, lr=tc.head_lr, weight_decay=1e-4)  # the probe's
    sched = torch.optim.lr_scheduler.LambdaLR(opt, one_cycle_lambda(total))
    gen = torch.Generator().manual_seed(tc.seed * 7919 + 23)
    cpu_rng = torch.get_rng_state()  # the band's augmentation draws from the global RNG: seeded here, restored after
    torch.manual_seed(tc.seed * 7919 + 29)
    for part in parts:
        part.train()
    sums: dict = {}

    def get(k, b):
        return data[k][b] if k in data else None

    bar = progress_bar(total=total, disable=not progress, desc="head stage", unit="step", logger=log)
    try:
        for epoch in range(tc.head_epochs):
            perm = torch.randperm(n, generator=gen)
            sums = {}  # this epoch's losses (the summary gives the last epoch's means)
            for i in range(spe):
                b = perm[i * bs:(i + 1) * bs].to(device)
                band_feat = None
                if cfg.model.front_band:
                    band_feat = (model.front_band(data["front_band"][b]) if model.front_band is not None
                                 else data["ego_feat"].new_zeros(len(b), cfg.model.front_band_dim))
                traj = model.planner.decode(data["ego_feat"][b], data["command"][b], get("ego_status", b),
                                            get("ego_hist", b), get("ego_hist_mask", b), get("can_bus", b), band_feat)
                losses = {"loss_plan": planning_loss(traj, data["command"][b], data["traj"][b], data["traj_mask"][b])}
                loss = tc.w_plan * losses["loss_plan"]
                if module.stop is not None:
                    ls = stop_loss(module.stop(band_feat if cfg.model.front_band else data["ego_feat"][b]), data["stop"][b])
                    losses.update(ls)
                    loss = loss + tc.w_stop * ls["loss_stop"]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
                opt.step()
                sched.step()
                for k, v in losses.items():
                    sums.setdefault(k, []).append(float(v.detach()))
                bar.update(1)
            if not progress:  # a line per epoch where no bar shows (the experiment runner's --no-progress)
                log.info(f"head stage epoch {epoch + 1}/{tc.head_epochs}: planning L1 {np.mean(sums['loss_plan']):.4f}"
                         + (f", stop accuracy {np.mean(sums['stop_acc']):.3f}" if "stop_acc" in sums else ""))
    finally:
        bar.close()
        torch.set_rng_state(cpu_rng)
        for p in module.parameters():
            p.requires_grad_(frozen[id(p)])
        module.train(was)
    return {"epochs": tc.head_epochs, "steps": total, "samples": n, "batch_size": bs, "lr": tc.head_lr,
            **{k: float(np.mean(v)) for k, v in sums.items()}}


def param_groups(module: torch.nn.Module, tcfg) -> list[dict]:
    """AdamW's parameter groups: weight decay on matrices only; with `train.planner_lr_mult != 1` the
    planner's parameters (`model.planner`) form their own groups at lr x planner_lr_mult (the same
    cosine schedule scales every group). With the default 1 the groups are the two of before, so older
    checkpoints' optimizer states still load."""
    params = [p for p in module.parameters() if p.requires_grad]
    mult = float(tcfg.planner_lr_mult)
    planner = {id(p) for p in module.model.planner.parameters()} if mult != 1.0 else set()
    groups = []
    for scale, part in ((1.0, [p for p in params if id(p) not in planner]), (mult, [p for p in params if id(p) in planner])):
        if not part:
            continue
        lr = {"lr": tcfg.lr * scale} if scale != 1.0 else {}
        groups += [{"params": [p for p in part if p.ndim >= 2], "weight_decay": tcfg.weight_decay, **lr},
                   {"params": [p for p in part if p.ndim < 2], "weight_decay": 0.0, **lr}]
    return groups


def make_adamw(groups, lr: float, fused: bool = True) -> torch.optim.AdamW:
    """AdamW, fused into one kernel per step where torch supports it for these parameters (CPU since
    torch 2.4, CUDA), else the per-parameter loop."""
    if fused:
        try:
            return torch.optim.AdamW(groups, lr=lr, fused=True)
        except (RuntimeError, TypeError, ValueError):
            pass
    return torch.optim.AdamW(groups, lr=lr)


# ---------------------------------------------------------------------- schedule / rng
def cosine_lambda(total: int, warmup: int, min_ratio: float):
    def f(step: int) -> float:
        if warmup and step < warmup:
            return (step + 1) / warmup
        p = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * p))

    return f


def epoch_batches(n: int, batch_size: int, epoch: int, seed: int, world: int, rank: int) -> list[list[int]]:
    """This rank's batches for `epoch`: a (seed, epoch) permutation split across ranks; last partial batch dropped."""
    g = torch.Generator().manual_seed(seed * 100003 + epoch)
    perm = torch.randperm(n, generator=g).tolist()
    per_rank = n // world
    mine = perm[rank * per_rank : (rank + 1) * per_rank]
    nb = len(mine) // batch_size
    return [mine[i * batch_size : (i + 1) * batch_size] for i in range(nb)]


# ---------------------------------------------------------------------- checkpoints
def ckpt_dir(run: Path) -> Path:
    return Path(run) / "checkpoints"


def save_checkpoint(path: Path, state: dict) -> None:
    """`torch.save(state)`, sealed with its sha256 (vlp/core/sealed.py), written atomically."""
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    write_bytes_atomic(path, seal(buf.getvalue()))


def checkpoint_repair(path: Path) -> str:
    """What to do about a damaged checkpoint: the newest epoch checkpoint beside it, or retraining."""
    path = Path(path)
    older = sorted(p for p in path.parent.glob("epoch-*.pt") if p != path)
    run = path.parent.parent
    retrain = f"retrain into a new folder: python cli.py train ... --out NEW_RUN (config: {run / 'config.json'})"
    if older and path.name == "last.pt":
        return f"restore an earlier checkpoint (cp {older[-1]} {path}, then train --resume) or {retrain}"
    return retrain


def load_checkpoint(path: Path) -> dict:
    """A checkpoint, its sha256 checked first (VLPError naming the file and the repair otherwise)."""
    import io

    path = Path(path)
    if not path.exists():
        raise VLPError(f"no checkpoint at {path}")
    data = unseal(path, checkpoint_repair(path))
    try:
        return torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - verified bytes that still do not load: another torch version?
        raise VLPError(f"cannot read checkpoint {path}: {e}") from None


def _trim_metrics(path: Path, step: int) -> None:
    """On resume, drop metrics rows past the checkpoint's step (they will be redone). A torn last line (a
    crash mid-write) is dropped with a warning naming it; a damaged line before it is an error."""
    if not path.exists():
        return
    lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    keep = []
    for i, ln in enumerate(lines):
        if not ln.strip():
            continue
        try:
            row = json.loads(ln)
            if not isinstance(row, dict):
                raise ValueError("not an object")
        except ValueError:
            if all(not rest.strip() for rest in lines[i + 1:]):
                log.warning(f"{path}: line {i + 1} is torn (a crash while it was written: {ln[:60]!r}); dropped it, "
                            "the resumed run writes it again")
                break
            raise VLPError(f"{path}: line {i + 1} is not a JSON row ({ln[:60]!r}); the metrics are damaged before "
                           "their end: restore the file, or train into a new --out") from None
        if row.get("step", 0) <= step:
            keep.append(ln)
    write_bytes_atomic(path, ("\n".join(keep) + "\n").encode() if keep else b"")


def kept_note(run: Path) -> str:
    have = ckpt_dir(run) / "last.pt"
    if not have.exists():
        return "no checkpoint had been written yet"
    try:
        step = load_checkpoint(have)["step"]
    except VLPError as e:
        return f"the last checkpoint does not load either: {e}"
    return f"last good checkpoint {have} (step {step}) kept; continue with --resume"


def step_bytes(cfg: Config, cameras: int = 6) -> int:
    """A lower estimate of one training step's memory: the batch's camera images (uint8 as loaded and
    collated, float32 in the model) of the current and `model.history` frames, the stem's activations
    and the Lift-Splat frustum features (depth bins x image channels per feature pixel) of every frame
    (the history frames are encoded together), and their BEVs."""
    m = cfg.model
    frames = cfg.train.batch_size * (m.history + 1) * cameras
    fh, fw = feature_hw((m.image_h, m.image_w), len(m.backbone_channels))
    per_camera = (3 * m.image_h * m.image_w * (2 + 4)  # uint8 sample + collated copy, float32 input
                  + ((m.image_h + 1) // 2) * ((m.image_w + 1) // 2) * m.backbone_channels[0] * 4 * 3  # conv, BN, ReLU
                  + fh * fw * m.depth_bins * m.image_channels * 4)  # the lifted frustum features
    bev = cfg.train.batch_size * (m.history + 1) * m.bev_channels * m.bev_h * m.bev_w * 4
    return frames * per_camera + bev


def check_step_memory(cfg: Config) -> None:
    """Refuse a config whose one step cannot fit in this machine's memory (`model.history` x batch x image
    size), before anything is allocated: VLPError with the estimate instead of the OOM killer."""
    m = cfg.model
    check_fits(step_bytes(cfg), f"a training step (batch {cfg.train.batch_size} x (model.history {m.history} + 1) "
                                f"frames x 6 cameras at {m.image_w}x{m.image_h})",
               "lower --history, --batch-size or model.image_h/image_w")


# ---------------------------------------------------------------------- main loop
def train(cfg: Config, out_dir: str | os.PathLike, resume: bool = False, progress: bool = True,
          verify_cache: bool = True, source: dict | None = None) -> dict:
    """Train; return a summary dict (steps, last losses, checkpoint path, best val). `verify_cache=False`
    skips the sha256 check of the embedding shards (never the default). `source`: where the config came
    from (`{"preset", "config_file": {"path", "sha256"} | None, "set"}`), recorded in config.json's
    `_run` (on resume, the saved one is kept).

    The run folder has one writer: rank 0 holds its lock (`vlp.core.fileio.writer_lock`) from before anything
    is read or deleted until the end, so a second `train` into the same RUN is refused at once."""
    run = check_output_folder(out_dir)
    if int(os.environ.get("RANK", "0")) != 0:  # only rank 0 writes RUN
        return _train(cfg, run, resume, progress, verify_cache, source)
    with writer_lock(run, "RUN", "or train into another --out"):
        return _train(cfg, run, resume, progress, verify_cache, source)


def _train(cfg: Config, out_dir: Path, resume: bool, progress: bool, verify_cache: bool, source: dict | None) -> dict:
    from torch.utils.data import DataLoader

    run = Path(out_dir)
    check_step_memory(cfg)  # before anything is loaded or allocated
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    dist = Dist(cfg.train.device)
    ckpt = None
    if resume:
        ckpt = load_checkpoint(ckpt_dir(run) / "last.pt")
    elif (ckpt_dir(run) / "last.pt").exists():
        raise VLPError(f"{run} already holds a run (checkpoints/last.pt); pass --resume to continue it or choose another --out")

    bank = None
    text_dim = None
    if cfg.use_alp or cfg.use_slp:
        bank = TextBank.load(cfg.data.work, cfg.data.lm, variant=cfg.data.variant, progress=progress and dist.main,
                              verify_sha256=verify_cache)
        text_dim = int(bank.dim)
        record_embeddings(run, bank, resume=ckpt is not None)
    if ckpt is not None:
        saved_dim, saved_lm = ckpt.get("text_dim"), ckpt["config"]["data"]["lm"]
        if (saved_dim or None) != (text_dim or None):
            raise VLPError(f"--resume: LM {cfg.data.lm!r} gives {text_dim}-d embeddings but checkpoint "
                           f"{ckpt_dir(run) / 'last.pt'} was trained with {saved_lm!r} ({saved_dim}-d)")

    seed_all(cfg.train.seed)
    dataset = DrivingDataset(cfg, cfg.data.train_split, bank=bank, verbose=dist.main)
    dataset.cache_enabled = cfg.data.cache_images and cfg.train.num_workers == 0
    per_step = cfg.train.batch_size * dist.world
    spe = len(dataset) // per_step
    if spe == 0:
        raise VLPError(f"split {cfg.data.train_split!r} has {len(dataset)} samples, fewer than one step "
                       f"(batch size {cfg.train.batch_size} x {dist.world} processes)")
    total_steps = cfg.train.epochs * spe
    stop_at = min(total_steps, cfg.train.max_steps) if cfg.train.max_steps > 0 else total_steps
    val_every = cfg.train.val_every
    val_ds, val_idx = val_subset(cfg, bank) if val_every > 0 else (None, [])

    module = TrainModule(cfg, text_dim).to(dist.device)
    base_fit = None
    if module.model.planner.base is not None and ckpt is None:  # (on resume the checkpoint holds it)
        base_fit = fit_planner_base(module.model, dataset, cfg.train.seed)
        log.info(f"planner base (ego-mlp on the ego inputs) fitted on {len(dataset)} train samples: "
                 f"{base_fit['steps']} steps, final L1 {base_fit['final_loss_l1']:.4f}"
                 f"{', then frozen' if cfg.model.planner_base_frozen else ''}")
    if cfg.train.channels_last:
        module.model.channels_last()
    prec = P.resolve(cfg.train.precision, dist.device)
    scaler = P.grad_scaler(prec, dist.device)
    bank_emb = bank.emb.to(dist.device) if bank is not None else None
    module.neg_rank = dist.rank
    if bank is not None:  # the training split's texts of each loss that takes bank negatives
        module.neg_pools = {p: NegativePool.from_items(dataset.items, p).to(dist.device)
                            for p, on in (("alp", cfg.use_alp), ("slp", cfg.use_slp)) if on and cfg.negatives_of(p)}
    opt = make_adamw(param_groups(module, cfg.train), lr=cfg.train.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_lambda(total_steps, cfg.train.warmup_steps, cfg.train.min_lr_ratio))
    step = 0
    best_val = None  # {"step", "l2"} of checkpoints/best.pt
    head_info = None  # train.head_epochs: the head stage's summary once it is done (in the checkpoint)
    if cfg.train.head_epochs > 0 and dist.enabled:
        raise VLPError("train.head_epochs runs in one process: train without torchrun (or with --set train.head_epochs=0)")
    if ckpt is not None:
        module.model.load_state_dict(ckpt["model"])
        for name in ("alp", "slp", "stop"):
            part = getattr(module, name)
            if part is not None:
                part.load_state_dict(ckpt["losses"][name])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        if "scaler" in ckpt and scaler.is_enabled():
            scaler.load_state_dict(ckpt["scaler"])
        step = int(ckpt["step"])
        best_val = ckpt.get("best_val")
        head_info = ckpt.get("head_stage")
        set_rng_state(ckpt["rng"][min(dist.rank, len(ckpt["rng"]) - 1)])
    net = module
    if dist.enabled:
        net = nn.parallel.DistributedDataParallel(module, device_ids=[dist.local_rank] if dist.device.type == "cuda" else None)
    if cfg.train.compile:  # after DDP, as torch recommends; the weights stay `module`'s (checkpoints unchanged)
        net = torch.compile(net)
    gather = bool(cfg.vlp.gather and dist.enabled)

    metrics_path = run / "metrics.jsonl"
    writer = None
    if dist.main:
        run.mkdir(parents=True, exist_ok=True)
        if source is None and resume:  # keep where the run's config came from
            source = {k: v for k, v in _saved_run_info(run).items() if k in ("preset", "config_file", "set")}
        doc = cfg.to_dict()
        doc["_run"] = {"text_dim": text_dim, "world_size": dist.world, "train_samples": len(dataset),
                       "steps_per_epoch": spe, "total_steps": total_steps, "n_params": count_params(module.model),
                       "skipped_missing_images": dataset.n_skipped, "precision": prec,
                       "val_samples": len(val_idx), **({"planner_base_fit": base_fit} if base_fit else {}), **(source or {})}
        write_json_atomic(run / "config.json", doc)
        if resume:
            _trim_metrics(metrics_path, step)
        elif metrics_path.exists():
            metrics_path.unlink()
        if not resume and (run / "tb").exists():  # a killed earlier attempt's events
            shutil.rmtree(run / "tb")
        if cfg.train.tensorboard:
            writer = open_tensorboard(run, purge_step=step if resume else None)
        log.info(f"train: {len(dataset)} samples ({cfg.data.train_split}), {spe} steps/epoch x {cfg.train.epochs} epochs"
                 f"{f', stopping at step {stop_at}' if stop_at < total_steps else ''}; vlp={cfg.vlp.mode}; "
                 f"{count_params(module.model):,} model params; {dist.world} process(es) on {dist.device}, precision {prec}"
                 f"{', channels-last' if cfg.train.channels_last else ''}"
                 f"{f'; val pass every {val_every} steps on {len(val_idx)} samples ({cfg.data.val_split})' if val_every else ''}")

    def make_state(epoch_done: bool) -> dict:
        rngs = [rng_state()]
        if dist.enabled:
            allr = [None] * dist.world
            torch.distributed.all_gather_object(allr, rngs[0])
            rngs = allr
        return {"format": CKPT_FORMAT, "model": module.model.state_dict(),
                "losses": {n: getattr(module, n).state_dict() for n in ("alp", "slp", "stop") if getattr(module, n) is not None},
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "scaler": scaler.state_dict(),
                "rng": rngs, "step": step, "precision": prec, "best_val": best_val, "head_stage": head_info,
                "config": cfg.to_dict(), "text_dim": text_dim, "lm": cfg.data.lm if bank is not None else None,
                "world_size": dist.world, "n_params": count_params(module.model)}

    def log_row(tag: str, row: dict, **tb_only) -> None:
        """One metrics.jsonl line (NaN as null: strict JSON) and its TensorBoard scalars under `tag`
        (plus `tb_only`, e.g. the step time); rank 0 calls it."""
        row = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        tb_scalars(writer, tag, row | tb_only, step)

    def validate_now(epoch: int) -> None:
        """The val pass (on every rank: the same subset and weights, so the same numbers and no collective
        of one rank alone); rank 0 writes the row and, on a new best val L2, checkpoints/best.pt."""
        nonlocal best_val
        t0 = time.perf_counter()
        vals = val_pass(module, val_ds, val_idx, cfg.train.batch_size, bank_emb, prec, dist.device,
                        seed=cfg.train.seed + VAL_SEED_OFFSET)
        l2 = vals["l2"]  # NaN when the subset has no valid future step: never the best
        better = dist.all_true(l2 == l2 and (best_val is None or l2 < best_val["l2"]))  # one decision on all ranks
        if better:
            best_val = {"step": step, "l2": l2}
        state = make_state(False) if better else None  # all ranks: make_state gathers the RNG states
        if dist.main:
            log_row("val", {"step": step, "epoch": epoch + 1, "split": "val", "samples": len(val_idx), **vals,
                            "best": better, "val_s": time.perf_counter() - t0})
            if better:
                save_checkpoint(ckpt_dir(run) / "best.pt", state)
            bar.write(f"val step {step}: l2 {vals['l2']:.3f} m, loss {vals.get('loss', float('nan')):.3f}"
                      f"{' (best)' if better else ''}", file=sys.stderr)
        dist.barrier()

    def checkpoint(epoch: int | None) -> None:
        state = make_state(epoch is not None)
        if dist.main:
            d = ckpt_dir(run)
            if epoch is not None:
                save_checkpoint(d / f"epoch-{epoch + 1:03d}.pt", state)
            save_checkpoint(d / "last.pt", state)
        dist.barrier()

    bar = progress_bar(total=stop_at, initial=step, disable=not (progress and dist.main), desc="train", unit="step",
                       logger=log)
    last_losses: dict = {}
    t_last = time.perf_counter()
    module.train()
    try:
        while step < stop_at:
            epoch, start = divmod(step, spe)
            batches = epoch_batches(len(dataset), cfg.train.batch_size, epoch, cfg.train.seed, dist.world, dist.rank)[start:]
            # its own generator: creating a DataLoader must not draw from the global RNG (resume exactness)
            loader = DataLoader(dataset, batch_sampler=batches, collate_fn=collate, num_workers=cfg.train.num_workers,
                                pin_memory=dist.device.type == "cuda",
                                generator=torch.Generator().manual_seed(cfg.train.seed * 100003 + epoch))
            for batch in loader:
                batch = to_device(batch, dist.device)
                module.neg_step = step  # this step's bank negatives (seeded by it)
                with P.autocast(prec, dist.device):
                    losses = net(batch, bank_emb, gather)
                loss = losses["loss"]
                if not dist.all_true(bool(torch.isfinite(loss).item())):
                    terms = ", ".join(f"{k}={v.item():.4g}" for k, v in losses.items() if k.startswith("loss"))
                    raise VLPError(f"loss is not finite at step {step + 1} ({terms}); training stopped, {kept_note(run)}")
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.unscale_(opt)  # fp16: clip and check the true gradients (a no-op otherwise)
                gnorm = torch.nn.utils.clip_grad_norm_(module.parameters(), cfg.train.grad_clip)
                if not torch.isfinite(gnorm) and not scaler.is_enabled():  # the same on every rank (all-reduced)
                    raise VLPError(f"gradient norm is not finite at step {step + 1} (loss {loss.item():.4g}); "
                                   f"training stopped before the update, {kept_note(run)}")
                scaler.step(opt)  # fp16: skips the update (and lowers the scale) on an inf/nan gradient
                scaler.update()
                sched.step()
                step += 1
                now = time.perf_counter()
                step_s = now - t_last
                rate = per_step / max(step_s, 1e-9)
                t_last = now
                last_losses = dist.mean_of({k: v.detach() for k, v in losses.items()})  # logged: the mean over ranks
                if dist.main:
                    bar.update(1)
                    shown = {k.replace("loss_", ""): f"{v:.3f}" for k, v in last_losses.items() if k.startswith("loss")}
                    bar.set_postfix(shown | {"smp/s": f"{rate:.1f}"})
                    if step % cfg.train.log_every == 0 or step == stop_at:
                        log_row("train", {"step": step, "epoch": epoch + 1, "lr": sched.get_last_lr()[0], **last_losses,
                                          "grad_norm": float(gnorm), "samples_per_s": rate}, step_time_s=step_s)
                if val_every and step % val_every == 0:
                    validate_now(epoch)
                    t_last = time.perf_counter()  # the next step's time and samples/s exclude the val pass
                if step >= stop_at or step % spe == 0:
                    break
            if step % spe == 0:
                checkpoint(step // spe - 1)
            elif step >= stop_at:
                checkpoint(None)
            if writer is not None:
                writer.flush()
        if cfg.train.head_epochs > 0 and head_info is None and step >= stop_at:
            bar.close()
            t0 = time.perf_counter()
            head_info = head_stage(module, dataset, cfg, prec, dist.device, progress=progress and dist.main)
            head_info["wall_s"] = time.perf_counter() - t0
            log.info(f"head stage: {head_info['epochs']} epochs, {head_info['steps']} steps at batch "
                     f"{head_info['batch_size']}; last epoch's planning L1 {head_info['loss_plan']:.4f} "
                     f"({head_info['wall_s']:.0f} s)")
            log_row("head", {"step": step, "split": "head", **head_info})
            if val_every:
                validate_now(step // spe)
            checkpoint(None)  # last.pt now holds the head stage (a run killed before this redoes it on --resume)
    finally:
        bar.close()
        if writer is not None:
            writer.close()
        dist.close()
    return {"step": step, "total_steps": total_steps, "losses": last_losses, "checkpoint": str(ckpt_dir(run) / "last.pt"),
            "best_val": best_val, "head_stage": head_info}


def _saved_run_info(run: Path) -> dict:
    """The `_run` block of an existing RUN/config.json ({} when there is none or it does not parse)."""
    try:
        return json.loads((Path(run) / "config.json").read_text()).get("_run") or {}
    except (OSError, ValueError, AttributeError):
        return {}


def load_run_config(run: str | os.PathLike) -> Config:
    """RUN/config.json -> Config; a missing, unreadable or malformed one is one line naming it."""
    path = Path(run) / "config.json"
    if not path.exists():
        raise VLPError(f"no run at {run} (missing {path})")
    hint = "restore it, or train into a new --out"
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise VLPError(f"{path}: not UTF-8 text (damaged); {hint}") from None
    except ValueError as e:
        raise VLPError(f"{path}: not valid JSON ({e}); {hint}") from None
    if not isinstance(doc, dict):
        raise VLPError(f"{path}: expected a JSON object of config sections, got {type(doc).__name__}; {hint}")
    try:
        return from_dict(doc)
    except VLPError as e:
        raise VLPError(f"{path}: {e}; {hint}") from None
