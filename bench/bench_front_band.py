"""What `model.front_band` costs a training step (issue 19; not a test).

    .venv/bin/python bench/bench_front_band.py --dataroot D --work W [--threads 1] [--steps 20] [--set KEY=VALUE ...]

Two models of the same preset (`small` by default) and `--set` items, trained on the same real batches of the
train split, round by round so machine load hits both alike (bf16 autocast where `--precision auto` picks it,
channels-last, fused AdamW: what `train` runs):
- `without`: the preset as it is, with the stop head on the ego query's feature (`train.w_stop=1`);
- `front band`: + `model.front_band` (CAM_FRONT's horizon band at the JPEG's width, vlp/model/band.py), the
  stop head on the band's features.
Printed: median ms per step and CPU ms per step of each, their ratio, the parameters each adds, and the data
path apart: one sample's band decoded from its JPEG against its 6 images read from the image cache.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_drive import cpu_name  # noqa: E402
from bench.bench_train import timed_step  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--set", dest="set_items", action="append", default=[])
    args = ap.parse_args()

    import numpy as np
    import torch

    from vlp.model import config as C
    from vlp.model import precision as P
    from vlp.model.data import DrivingDataset, collate, to_device
    from vlp.model.model import count_params
    from vlp.train.train import TrainModule, make_adamw

    torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    prec = P.resolve("auto", device)
    base = {"data": {"dataroot": str(args.dataroot), "work": str(args.work), "train_split": "train"},
            "vlp": {"mode": "none"}, "train": {"w_stop": 1.0}}
    cfgs = {"without": C.build(args.preset, base, args.set_items),
            "front band": C.apply(C.build(args.preset, base, args.set_items), {"model": {"front_band": True}})}
    ds = DrivingDataset(cfgs["front band"], "train", verbose=False)
    bs = cfgs["without"].train.batch_size
    H, r0, r1 = ds.band_geom
    dec, img = [], []
    for i in range(24):
        t0 = time.perf_counter()
        ds.load_band(ds.items[i])
        dec.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ds.images(i)
        img.append(time.perf_counter() - t0)
    idx = np.random.default_rng(0).permutation(len(ds))[: args.batches * bs]
    batches = [to_device(collate([ds[int(i)] for i in idx[k * bs:(k + 1) * bs]]), device) for k in range(args.batches)]

    mods = {}
    for name, cfg in cfgs.items():
        torch.manual_seed(0)
        m = TrainModule(cfg, None).to(device)
        m.model.channels_last()
        m.train()
        mods[name] = (m, make_adamw(m.parameters(), lr=2e-4), P.grad_scaler(prec, device))

    def step(name, batch):
        m, opt, scaler = mods[name]
        return timed_step(m, opt, prec, scaler, batch, None, device)

    wall = {k: [] for k in mods}
    cpu = {k: [] for k in mods}
    for r in range(args.warmup + args.steps):
        b = batches[r % len(batches)]
        for name in mods:
            t, c = step(name, b)
            if r >= args.warmup:
                wall[name].append(t)
                cpu[name].append(c)
    med = {k: statistics.median(v) * 1000 for k, v in wall.items()}
    mcpu = {k: statistics.median(v) * 1000 for k, v in cpu.items()}
    n_par = {k: count_params(m.model) for k, (m, _, _) in mods.items()}
    print(f"training step, preset {args.preset}{' ' + ' '.join(args.set_items) if args.set_items else ''}, batch {bs}, "
          f"precision {prec}; CPU {cpu_name()}, {args.threads} thread(s), torch {torch.__version__}; medians of "
          f"{args.steps} interleaved rounds after {args.warmup} warm-up; load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"band: rows {r0}-{r1} of the {H}-row image at {cfgs['front band'].model.front_band_w} px wide "
          f"({r1 - r0}x{cfgs['front band'].model.front_band_w} px per sample)")
    print(f"{'model':<12} {'params':>9} {'ms/step':>9} {'cpu ms/step':>12} {'wall ratio':>11} {'cpu ratio':>10}")
    for k in mods:
        print(f"{k:<12} {n_par[k]:>9,} {med[k]:>9.1f} {mcpu[k]:>12.1f} {med[k] / med['without']:>11.3f} "
              f"{mcpu[k] / mcpu['without']:>10.3f}")
    print(f"data, per sample (median of 24): the band from its JPEG {statistics.median(dec) * 1000:.2f} ms; the 6 images "
          f"from the image cache {statistics.median(img) * 1000:.2f} ms")


if __name__ == "__main__":
    main()
