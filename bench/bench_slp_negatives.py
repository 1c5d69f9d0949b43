"""Benchmark the cost of SLP's bank negatives (`vlp.negatives`, issue 23) in a training step (not a test).

    nice .venv/bin/python bench/bench_slp_negatives.py --threads 1            # builds a 2-scene synthetic WORK first
    nice .venv/bin/python bench/bench_slp_negatives.py --dataroot out/demo/dataroot --work out/demo/work --threads 1

What is timed: one optimizer step of the `TrainModule` (the demo's `--vlp alp,slp`, preset `tiny`,
batch 2 by default) on an already-collated batch in memory (forward, losses, backward, grad
clipping, AdamW), with `vlp.negatives` = 0 (in-batch only) and each K given, the K rows drawn as
training draws them (`NegativePool` of the training split, seeded by the step) inside the timed
step. The modes run interleaved (one step of each per round), so machine load affects them alike;
medians of wall-clock and process CPU time (run with `--threads 1` on a shared machine: the CPU
time is then the work itself).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    from bench_vlp_step import add_world_arguments, in_world

    add_world_arguments(ap)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--ks", default="16,64,256", help="the K values timed beside K = 0")
    ap.add_argument("--steps", type=int, default=30, help="timed rounds (one step of each mode per round)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batches", type=int, default=4, help="distinct real batches cycled")
    args = ap.parse_args()
    in_world(args, run_bench)


def run_bench(args, dataroot: Path, work: Path) -> None:
    import os
    import platform

    import numpy as np
    import torch

    from vlp.core.bank import NegativePool, TextBank
    from vlp.model import config as C
    from vlp.model import precision as P
    from vlp.model.data import DrivingDataset, collate
    from vlp.train.train import TrainModule

    if args.threads:
        torch.set_num_threads(args.threads)
    ks = [0] + [int(k) for k in args.ks.split(",") if k]
    base = {"data": {"dataroot": str(dataroot), "work": str(work), "lm": args.lm},
            "train": {"batch_size": args.batch_size}, "vlp": {"mode": "alp,slp"}}
    cfg = C.build(args.preset, base)
    bank = TextBank.load(work, args.lm, progress=False)
    ds = DrivingDataset(cfg, cfg.data.train_split, bank=bank, verbose=False)
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(ds))[: args.batches * args.batch_size]
    batches = [collate([ds[int(i)] for i in idx[k * args.batch_size:(k + 1) * args.batch_size]]) for k in range(args.batches)]
    pool = NegativePool.from_items(ds.items, "slp")
    device = torch.device("cpu")
    prec = P.resolve(cfg.train.precision, device)  # as training: bf16 autocast where the CPU runs it natively
    emb = bank.emb

    modes = {}
    for k in ks:
        torch.manual_seed(0)
        mcfg = C.build(args.preset, {**base, "vlp": {"mode": "alp,slp", "negatives": k, "negatives_for": "slp"}})
        module = TrainModule(mcfg, bank.dim)
        module.neg_pools = {"slp": pool} if k else {}
        opt = torch.optim.AdamW(module.parameters(), lr=2e-4, weight_decay=0.01)
        modes[k] = (module, opt)

    def step(k: int, batch: dict, r: int) -> tuple[float, float]:
        module, opt = modes[k]
        module.neg_step = r
        t0, c0 = time.perf_counter(), time.process_time()
        with P.autocast(prec, device):
            losses = module(batch, emb)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 35.0)
        opt.step()
        return time.perf_counter() - t0, time.process_time() - c0

    wall: dict[int, list[float]] = {k: [] for k in ks}
    cpu: dict[int, list[float]] = {k: [] for k in ks}
    for r in range(args.warmup + args.steps):
        b = batches[r % len(batches)]
        for k in ks:
            w, c = step(k, b, r)
            if r >= args.warmup:
                wall[k].append(w)
                cpu[k].append(c)
    mw = {k: statistics.median(v) for k, v in wall.items()}
    mc = {k: statistics.median(v) for k, v in cpu.items()}
    cpu_name = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
                    platform.processor()) if os.path.exists("/proc/cpuinfo") else platform.processor()
    print(f"training step, preset {args.preset}, --vlp alp,slp, batch {args.batch_size} x 6 cameras, SLP pool "
          f"{len(pool)} training texts, text dim {bank.dim}; medians of {args.steps} interleaved rounds after "
          f"{args.warmup} warm-up; precision {prec}; data loading not timed; torch threads {torch.get_num_threads()}; {cpu_name}; "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"{'vlp.negatives':<14} {'wall ms':>9} {'vs K=0':>8} | {'cpu ms':>9} {'vs K=0':>8}")
    for k in ks:
        print(f"{k:<14} {mw[k] * 1000:>9.1f} {mw[k] / mw[0]:>7.3f}x | {mc[k] * 1000:>9.1f} {mc[k] / mc[0]:>7.3f}x")


if __name__ == "__main__":
    main()
