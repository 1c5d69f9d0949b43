"""Watching a training run: the validation pass and the TensorBoard writer (used by `vlp/train/train.py`).

- `val_pass`: planning L2 and the losses over a fixed subset of the val split (`val_subset`), in eval
  mode without gradients, drawing from its own seeded RNG with the global states saved and restored
  (`vlp.train.rng.rng_preserved`), so a run with the pass on trains the same numbers and `--resume` stays exact.
- `open_tensorboard` / `tb_scalars`: RUN/tb/ events equal to the metrics.jsonl rows (rank 0 only; one
  warning and no events when the tensorboard package is missing).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from vlp.model.config import Config
from vlp.core.errors import VLPError
from vlp.core.log import get_logger
from vlp.model.model import select_command
from vlp.train.rng import rng_preserved
from vlp.model.data import DrivingDataset, collate, to_device
from vlp.model import precision as P

log = get_logger(__name__)


VAL_SEED_OFFSET = 7919  # the val pass's own RNG seed is train.seed + this (bank negatives, dropout: none in eval)


def val_subset(cfg: Config, bank) -> tuple:
    """(dataset of data.val_split, the fixed indices: train.val_samples evenly spaced) for the val pass."""
    spec = cfg.data.val_split
    fix = f"choose another with --val-split, or turn the pass off with --set train.val_every=0"
    try:
        with rng_preserved():  # building the dataset must not move the training RNG
            ds = DrivingDataset(cfg, spec, bank=bank, verbose=False)
    except VLPError as e:
        raise VLPError(f"train.val_every={cfg.train.val_every}: the val split {spec!r} cannot be read ({e}); {fix}") from None
    if len(ds) == 0:
        raise VLPError(f"train.val_every={cfg.train.val_every}: the val split {spec!r} has no samples; {fix}")
    n = min(len(ds), cfg.train.val_samples)
    idx = np.unique(np.linspace(0, len(ds) - 1, n).round().astype(np.int64)).tolist()
    ds.cache_enabled = cfg.data.cache_images and cfg.train.num_workers == 0  # the same samples every pass
    return ds, idx


def planning_l2(traj_all, command, gt, mask) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum of L2 errors (m) of the GT command's waypoints over valid steps, number of valid steps)."""
    pred = select_command(traj_all, command).float()  # (B, 6, 2)
    d = (pred - gt.float()).norm(dim=-1)  # (B, 6)
    m = mask.float()  # (B, 6)
    return (d * m).sum(), m.sum()


def val_pass(module: "TrainModule", dataset, indices: list[int], batch_size: int, bank_emb, prec, device,
             seed: int) -> dict:
    """Mean losses and planning L2 (m, over valid future steps) on the fixed val subset: eval mode, no
    gradients, the module back in its former mode afterwards, the global RNG states untouched."""
    outputs: dict = {}
    hook = module.model.register_forward_hook(lambda _m, _i, out: outputs.update(out))  # the traj, unchanged forward
    was_training = module.training
    sums: dict = {}
    l2_sum = l2_n = 0.0
    module.eval()
    try:
        with rng_preserved(seed), torch.no_grad():
            for i in range(0, len(indices), batch_size):
                batch = to_device(collate([dataset[j] for j in indices[i:i + batch_size]]), device)
                with P.autocast(prec, device):
                    losses = module(batch, bank_emb)
                b = len(batch["sample_token"])
                for k, v in losses.items():
                    if k.startswith("loss") or k == "stop_acc":  # (the stop head's flag accuracy: does the feature hold it?)
                        sums[k] = sums.get(k, 0.0) + float(v) * b
                s, n = planning_l2(outputs["traj"], batch["command"], batch["traj"], batch["traj_mask"])
                l2_sum, l2_n = l2_sum + float(s), l2_n + float(n)
    finally:
        hook.remove()
        module.train(was_training)
    out = {k: v / len(indices) for k, v in sums.items()}
    out["l2"] = l2_sum / l2_n if l2_n else float("nan")
    return out


# ---------------------------------------------------------------------- tensorboard
def open_tensorboard(run: Path, purge_step: int | None):
    """A SummaryWriter on RUN/tb/ (`purge_step` on resume: events past the checkpoint are dropped), or
    None with one warning when the tensorboard package is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as e:
        log.warning("train.tensorboard: %s; writing metrics.jsonl only (pip install tensorboard, or "
                    "--set train.tensorboard=false to silence this)", e)
        return None
    return SummaryWriter(log_dir=str(run / "tb"), purge_step=purge_step)


def tb_scalars(writer, prefix: str, row: dict, step: int, skip=("step", "epoch", "split", "samples", "best")) -> None:
    """Every numeric field of a metrics.jsonl row as `<prefix>/<field>` at `step` (None / NaN skipped)."""
    if writer is None:
        return
    for k, v in row.items():
        if k in skip or isinstance(v, bool) or not isinstance(v, (int, float)) or v != v:
            continue
        writer.add_scalar(f"{prefix}/{k}", v, step)
