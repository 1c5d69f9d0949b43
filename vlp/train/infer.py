"""Inference from a trained run: the driving model alone (no bank, no adapters, no LM).

`predict(run_dir, split)` loads `RUN/config.json` and `RUN/checkpoints/last.pt` (or the sealed
`checkpoint=` file given, e.g. `RUN/checkpoints/best.pt`), builds the
`DrivingModel` (whose parameters are exactly the baseline's: the VLP adapters and logit
scales live in the training-only losses and are not loaded), and returns, per sample of
the split, the GT command's trajectory, all three commands' trajectories and the
occupancy prediction with its ground truth (see docs/contracts.md).
"""
from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.model.data import DrivingDataset, collate, to_device
from vlp.core.log import progress as progress_bar


def load_model(run_dir: str | os.PathLike, device: str = "cpu", checkpoint: str | os.PathLike | None = None):
    """(DrivingModel in eval mode, Config) from a run folder: its checkpoints/last.pt, or `checkpoint`
    (a sealed checkpoint file of that run; one whose weights do not fit the run's model is refused)."""
    import torch

    from vlp.model.model import DrivingModel
    from vlp.train.train import ckpt_dir, load_checkpoint, load_run_config

    cfg = load_run_config(run_dir)
    path = Path(checkpoint) if checkpoint else ckpt_dir(Path(run_dir)) / "last.pt"
    ckpt = load_checkpoint(path)
    model = DrivingModel(cfg.model)
    try:
        model.load_state_dict(ckpt["model"])
    except (RuntimeError, KeyError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise VLPError(f"checkpoint {path} does not fit the model of {Path(run_dir) / 'config.json'} ({first}); "
                       f"pass --run with the checkpoint's own run folder") from None
    model = model.to(torch.device(device)).eval()
    if cfg.train.channels_last:
        model.channels_last()
    return model, cfg


def predict(run_dir, split: str, dataroot=None, work=None, batch_size: int = 8, device: str = "cpu",
            progress: bool = True, precision: str | None = None, limit: int | None = None,
            checkpoint=None) -> dict:
    """Predict over `split`. `latency_ms`: median model forward time per sample (batched), data loading excluded.
    `precision` (auto | fp32 | bf16 | fp16; default: the run's `train.precision`) is the autocast of the forward."""
    import torch

    from vlp.model import precision as P
    from vlp.model.model import count_params, select_command

    model, cfg = load_model(run_dir, device, checkpoint=checkpoint)
    prec = P.resolve(precision or cfg.train.precision, device)
    # the model's inputs only: no training-only target (the depth bins' lidar, the stop point nuScenes lacks)
    ds_cfg = replace(cfg, train=replace(cfg.train, w_depth=0.0, w_stop=0.0))
    ds = DrivingDataset(ds_cfg, split, bank=None, use_alp=False, use_slp=False, dataroot=dataroot, work=work)
    ds.cache_enabled = False  # one pass: do not hold the images
    subset = ds if not limit or limit >= len(ds) else torch.utils.data.Subset(ds, np.linspace(0, len(ds) - 1, limit).astype(int).tolist())
    loader = torch.utils.data.DataLoader(subset, batch_size=batch_size, shuffle=False, collate_fn=collate)
    tokens, traj, traj_all, occ_pred, occ_prob, occ_gt, per_sample_ms = [], [], [], [], [], [], []
    with torch.inference_mode():
        for batch in progress_bar(loader, desc=f"predict {split}", unit="batch", disable=not progress):
            batch = to_device(batch, device)
            t0 = time.perf_counter()
            with P.autocast(prec, device):
                out = model(batch)
            if device == "cuda":
                torch.cuda.synchronize()
            per_sample_ms.append((time.perf_counter() - t0) * 1000 / len(batch["sample_token"]))
            tokens += batch["sample_token"]
            traj.append(select_command(out["traj"], batch["command"]).float().cpu().numpy())  # (B, 6, 2)
            traj_all.append(out["traj"].float().cpu().numpy())  # (B, 3, 6, 2)
            occ_pred.append((out["occ_logits"] > 0).cpu().numpy())  # (B, K, H, W): sigmoid > 0.5
            occ_prob.append(out["occ_logits"].float().sigmoid().half().cpu().numpy())  # (B, K, H, W) for AP / thresholds
            occ_gt.append(batch["occ"].cpu().numpy())
    return {
        "sample_token": tokens,
        "traj": np.concatenate(traj).astype(np.float32),
        "traj_all": np.concatenate(traj_all).astype(np.float32),
        "occ_pred": np.concatenate(occ_pred).astype(bool),
        "occ_prob": np.concatenate(occ_prob),
        "occ_gt": np.concatenate(occ_gt).astype(bool),
        "n_params": count_params(model),
        "latency_ms": float(np.median(per_sample_ms)),
        "precision": prec,
    }
