"""Can the front camera, seen sharper, tell the planner what its ego inputs cannot? A probe for issue 19 (not a test).

    .venv/bin/python bench/bench_frontcrop.py --dataroot D --work W [--seeds 0,1,2] [--epochs 30]

`bench_headroom.py` showed that knowing where the ego must stop (a red light, a busy crossing) would take
`ego-mlp-full` to ~0.89x on val, and `bench_probe.py` that the `small` camera planner's features hold no more
about stopping than its blind twin's. A red lamp is 0.5 x 0.42 m, at the far side of the junction: at the
model's 176x96 input it is 2-3 px at 25 m, at the dataset's 400x225 JPEG 5-6 px. This benchmark asks
whether that pixel budget is the bottleneck, with the least model that could use it: a 4-layer CNN on the
horizon band of CAM_FRONT (the rows where lamps appear from 8 m to far away), max-pooled, feeding a
residual MLP on top of the frozen `ego-mlp-full` (the `small` planner's `planner_base=ego-mlp` recipe),
its last layer zero-initialised. Rows, all on the same base and seeds:

- `+ residual, blank band`: the same head and training with the band zeroed (the probe's blind twin: what
  the extra training alone buys);
- `+ residual, band at 176x96`: the band cut from the image the model sees, upsampled back to the full-res
  band's size (the same CNN; only the information differs);
- `+ residual, band at 400x225`: the band at the JPEG's resolution;
- `+ residual, band at 400x225 + stop target` (`--stop-target`): the same, with the image path *told what to
  look for*: during training only, a linear head on the band's features also predicts the simulated ego's
  stop point (a red-light stop line or busy crossing within 60 m: its flag, BCE, and its gap, L1), the
  simulator's own input to the ego's IDM (the samples table's `stop_gap_m`, or for a dataset written before the
  synthetic world wrote it, `bench_headroom.ego_idm_inputs` re-simulated from `--data-seed`).
  At val only the image is read. Its row also gives how well the band alone tells the stop flag on val
  (accuracy and AUC) and the privileged reference: the same residual fed the true stop point instead of an image.

Each row: stp3 L2 avg on val and on the scene-dependent split, its ratio to `ego-mlp-full`, and the paired
scene-clustered bootstrap against the base and against the blind band (seeds pooled). CPU and wall time printed.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_drive import cpu_name  # noqa: E402
from bench.bench_headroom import planning_arrays, stp3_per_sample  # noqa: E402
from bench.bench_probe import auc  # noqa: E402

MODEL_HW = (96, 176)  # the `small` preset's image_h, image_w
SHIFT_PX = 24  # augmentation: horizontal shift of the band
BOTTLENECK = 8  # image features handed to the residual head
STOP_ROW = "band at 400x225 + stop target"
TRUE_STOP_ROW = "true stop point (privileged)"
ROW_NAMES = ["blank band", "band at 176x96", "band at 400x225", STOP_ROW, TRUE_STOP_ROW]


def band_rows(height: int, cy: float, fy: float, cam_h: float) -> tuple[int, int]:
    """Rows of the horizon band that hold the lamps (3.85 m red to 2.95 m green above the road) from 8 m on."""
    top = cy - fy * (3.85 + 0.3 - cam_h) / 8.0
    bot = cy + 4
    return max(0, int(np.floor(top))), min(height, int(np.ceil(bot)))


def load_bands(dataroot: Path, work: Path, tokens: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple]:
    """(N, 3, h, W) uint8 full-res bands and (N, 3, h, W) bands cut from the 176x96 image, upsampled back."""
    from PIL import Image

    from vlp.eval.evaluate import load_table
    from vlp.eval.metrics import table_column

    cams = load_table(work, "cameras")
    chan = table_column(cams, "channel").astype(str)
    front = np.nonzero(chan == "CAM_FRONT")[0]
    tok = table_column(cams, "sample_token").astype(str)[front]
    fname = table_column(cams, "filename").astype(str)[front]
    K = table_column(cams, "intrinsic", (3, 3))[front]
    h_img = table_column(cams, "height")[front]
    t_s2e = table_column(cams, "sensor2ego_translation", (3,))[front]
    at = {t: i for i, t in enumerate(tok)}
    j0 = at[tokens[0]]
    r0, r1 = band_rows(int(h_img[j0]), float(K[j0, 1, 2]), float(K[j0, 1, 1]), float(t_s2e[j0, 2]))
    full, low = [], []
    for t in tokens:
        j = at[t]
        with Image.open(dataroot / fname[j]) as im:
            im = im.convert("RGB")
            W, H = im.size
            small = im.resize((MODEL_HW[1], MODEL_HW[0]), Image.BILINEAR).resize((W, H), Image.BILINEAR)
            full.append(np.asarray(im)[r0:r1].transpose(2, 0, 1))
            low.append(np.asarray(small)[r0:r1].transpose(2, 0, 1))
    return np.stack(full), np.stack(low), (r0, r1)


def augment(ib, gen):
    """Train-time augmentation of a uint8 batch (B, 3, h, W) as float: a horizontal shift of up to SHIFT_PX
    (where a lamp sits across the road varies; its colour and height do not) and a brightness gain."""
    import torch

    x = ib.float()
    k = int(torch.randint(-SHIFT_PX, SHIFT_PX + 1, (1,), generator=gen))
    x = torch.roll(x, k, dims=3)
    gain = 0.8 + 0.4 * torch.rand(len(x), 1, 1, 1, generator=gen)
    return (x * gain).clamp(0, 255)


def fit_residual(feats, bands, base_pred, fut, mask, tr, seed: int, epochs: int, stop=None, stop_w: float = 1.0):
    """The CNN + residual head, trained with L1 on the train rows; -> predict(rows) -> ((n, 6, 2) plans,
    (n,) the stop head's logits: meaningful only when trained with `stop`), and the last train loss.
    `stop` (N, 2): [gap to the stop point / GAP_CLIP_M, flag], a training-only target of a linear head on the
    band's features (before the dropout), weighted `stop_w`: BCE on the flag, L1 on the gap where flagged.
    The image path ends in a BOTTLENECK-wide layer with dropout: what a lamp tells is a few numbers, and with
    28 train scenes a wide path memorises the scenes (v1 of this probe, 64 features, no augmentation: the
    400x225 band was 0.050 m worse on val than the blank band while 0.12 lower in train loss)."""
    import torch
    import torch.nn as nn

    torch.manual_seed(seed)
    mean, std = feats[tr].mean(0), feats[tr].std(0)
    std = np.where(std > 1e-6, std, 1.0)
    x = torch.from_numpy(((feats - mean) / std).astype(np.float32))
    img = torch.from_numpy(bands)  # uint8
    base = torch.from_numpy(base_pred.astype(np.float32))
    y = torch.from_numpy(np.where(mask[..., None], np.nan_to_num(fut), 0.0).astype(np.float32))
    m = torch.from_numpy(mask.astype(np.float32))[..., None]
    st = None if stop is None else torch.from_numpy(stop.astype(np.float32))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.cnn = nn.Sequential(
                nn.Conv2d(3, 16, 5, 2, 2), nn.ReLU(), nn.Conv2d(16, 32, 3, 2, 1), nn.ReLU(),
                nn.Conv2d(32, 32, 3, 2, 1), nn.ReLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.ReLU())
            self.neck = nn.Linear(64, BOTTLENECK)
            self.drop = nn.Dropout(0.2)
            self.stop = nn.Linear(BOTTLENECK, 2)  # [gap, flag logit]; trained only with a `stop` target
            self.head = nn.Sequential(nn.Linear(x.shape[1] + BOTTLENECK, 128), nn.ReLU(), nn.Linear(128, 128),
                                      nn.ReLU(), nn.Linear(128, 12))
            nn.init.zeros_(self.head[-1].weight)
            nn.init.zeros_(self.head[-1].bias)

        def forward(self, xb, ib):
            f = self.neck(self.cnn(ib / 255.0 - 0.5).amax(dim=(2, 3)))  # max-pool: a lamp is a few pixels
            return self.head(torch.cat([xb, self.drop(f)], 1)).reshape(-1, 6, 2), self.stop(f)

    net = Net()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    bs = 32
    steps = epochs * ((len(tr) + bs - 1) // bs)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=steps, pct_start=0.1)
    gen = torch.Generator().manual_seed(seed)
    tr_t = torch.from_numpy(tr)
    net.train()
    loss = torch.tensor(0.0)
    for _ in range(epochs):
        perm = tr_t[torch.randperm(len(tr_t), generator=gen)]
        for k in range(0, len(perm), bs):
            b = perm[k:k + bs]
            res, sp = net(x[b], augment(img[b], gen))
            loss = (((base[b] + res) - y[b]).abs() * m[b]).sum() / m[b].sum().clamp(min=1)
            if st is not None:
                flag = st[b, 1]
                aux = nn.functional.binary_cross_entropy_with_logits(sp[:, 1], flag)
                aux = aux + ((sp[:, 0] - st[b, 0]).abs() * flag).sum() / flag.sum().clamp(min=1)
                loss = loss + stop_w * aux
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    net.eval()

    def predict(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            r = torch.from_numpy(rows)
            out = [net(x[r[k:k + 128]], img[r[k:k + 128]].float()) for k in range(0, len(r), 128)]
            return (base[r] + torch.cat([o[0] for o in out])).numpy(), torch.cat([o[1] for o in out])[:, 1].numpy()

    return predict, loss.item()



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataroot", required=True, help="the default benchmark dataset (synth --scenes 44 --val-scenes 16 --seed 0)")
    ap.add_argument("--work", required=True, help="its WORK folder (tables)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train-scenes", default="all",
                    help="comma-separated numbers of train scenes (the first K by scene name) for a data-size trend; "
                         "every size is fitted on the same val split (default: all)")
    ap.add_argument("--rows", default="blank band,band at 176x96,band at 400x225",
                    help=f"which rows, comma-separated, of: {', '.join(ROW_NAMES)}")
    ap.add_argument("--stop-target", action="store_true",
                    help=f"add the rows '{STOP_ROW}' and '{TRUE_STOP_ROW}' (training-only stop-point target)")
    ap.add_argument("--stop-weight", type=float, default=1.0, help="weight of the stop target's loss")
    ap.add_argument("--data-seed", type=int, default=0, help="the synthetic dataset's seed (re-simulated for the stop target)")
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]

    import torch

    from vlp.eval.baselines import EgoMLPConfig, train_ego_mlp
    from vlp.eval.evaluate import load_table
    from vlp.eval.metrics import l2_per_step, table_column
    from vlp.eval.stats import cluster_bootstrap

    torch.set_num_threads(args.threads)
    t0, c0 = time.perf_counter(), time.process_time()
    samples = load_table(Path(args.work), "samples")
    tokens = table_column(samples, "sample_token").astype(str)
    feats, fut, mask, scene, tr_all, va, dep = planning_arrays(samples)
    names = table_column(samples, "scene_name").astype(str)
    train_names = sorted(set(names[tr_all]))
    sizes = [len(train_names)] if args.train_scenes == "all" else [int(k) for k in args.train_scenes.split(",")]
    if max(sizes) > len(train_names):
        raise SystemExit(f"--train-scenes: the dataset has {len(train_names)} train scenes, asked for {max(sizes)}")
    full, low, (r0, r1) = load_bands(Path(args.dataroot), Path(args.work), tokens)
    t_load = time.perf_counter() - t0
    blank = np.zeros_like(full)
    every_band = {"blank band": blank, "band at 176x96": low, "band at 400x225": full, STOP_ROW: full,
                  TRUE_STOP_ROW: blank}
    names_asked = [r.strip() for r in args.rows.split(",") if r.strip()]
    names_asked += [r for r in (STOP_ROW, TRUE_STOP_ROW) if args.stop_target and r not in names_asked]
    unknown = [r for r in names_asked if r not in every_band]
    if unknown:
        raise SystemExit(f"--rows: unknown row(s) {unknown}; known: {ROW_NAMES}")
    bands = {k: every_band[k] for k in names_asked}
    stop = None
    if STOP_ROW in bands or TRUE_STOP_ROW in bands:
        from vlp.model.data import STOP_CLIP_M, stop_target

        if "stop_gap_m" in samples.column_names and not samples.column("stop_gap_m").null_count:
            # the dataset's own (data.synth writes it; the model's train.w_stop target, the same rule)
            stop = np.stack([stop_target(g) for g in samples.column("stop_gap_m").to_numpy()])
            source = "samples.stop_gap_m"
        else:  # a dataset written before the synthetic world wrote its stop points
            from bench.bench_headroom import GAP_CLIP_M, GROUPS, ego_idm_inputs

            idm = ego_idm_inputs(samples, args.data_seed)[:, GROUPS["stop"]]  # [gap clipped at GAP_CLIP_M, flag]
            stop = np.stack([idm[:, 0] / GAP_CLIP_M, idm[:, 1]], 1).astype(np.float32)
            source = f"re-simulated, dataset seed {args.data_seed}"
        print(f"# stop target: a stop point within {STOP_CLIP_M:.0f} m on {stop[tr_all, 1].mean():.1%} of train and "
              f"{stop[va, 1].mean():.1%} of val samples ({source})", flush=True)
    print(f"# bench_frontcrop: {len(train_names)} train scenes ({len(tr_all)} samples), {len(va)} val samples, "
          f"{int(dep.sum())} scene-dependent; CAM_FRONT rows {r0}-{r1} of the JPEG; seeds {seeds}, {args.epochs} "
          f"epochs, band features {BOTTLENECK} (dropout 0.2), shift +-{SHIFT_PX} px; {args.threads} thread(s); "
          f"CPU {cpu_name()}", flush=True)

    def stp3(pred: np.ndarray) -> np.ndarray:
        return stp3_per_sample(l2_per_step(pred, fut[va]))

    cl = np.tile(scene[va], len(seeds))
    cld = np.tile(scene[va][dep], len(seeds))

    def ci(a, b, sel, c):
        r = cluster_bootstrap((a[:, sel] - b[:, sel]).ravel(), c)
        return f"{r['mean']:+.4f} [{r['lo']:+.4f}, {r['hi']:+.4f}]"

    every = np.ones(len(va), bool)
    trend = []
    for n_sc in sizes:
        tr = tr_all[np.isin(names[tr_all], train_names[:n_sc])]
        res = {"ego-mlp-full": []}
        res.update({k: [] for k in bands})
        times = {k: [] for k in bands}
        reads = {k: [] for k in bands}
        for s in seeds:
            mlp = train_ego_mlp(feats[tr], fut[tr], mask[tr], EgoMLPConfig(seed=s))
            base_pred = mlp.predict(feats)
            res["ego-mlp-full"].append(stp3(base_pred[va]))
            for k, b in bands.items():
                t1 = time.perf_counter()
                f_in = np.concatenate([feats, stop], 1) if k == TRUE_STOP_ROW else feats
                predict, last = fit_residual(f_in, b, base_pred, fut, mask, tr, s, args.epochs,
                                             stop=stop if k == STOP_ROW else None, stop_w=args.stop_weight)
                plan, lg = predict(va)
                res[k].append(stp3(plan))
                times[k].append(time.perf_counter() - t1)
                read = ""
                if k == STOP_ROW:  # does the band alone tell the stop flag on val?
                    lab = stop[va, 1]
                    reads[k].append((float(((lg > 0) == (lab > 0.5)).mean()), auc(lg, lab)))
                    read = f", val stop flag from the band: accuracy {reads[k][-1][0]:.3f}, AUC {reads[k][-1][1]:.3f}"
                print(f"  {n_sc} scenes, seed {s}, {k}: val {res[k][-1].mean():.4f} (base "
                      f"{res['ego-mlp-full'][-1].mean():.4f}), last train loss {last:.4f}, {times[k][-1]:.0f} s{read}",
                      flush=True)
        R = {k: np.stack(v) for k, v in res.items()}  # (S, n)
        print(f"\n## {n_sc} train scenes ({len(tr)} samples)")
        print("| row | L2 avg val (m) | x ego-mlp-full | diff to base [95 %] | diff to blank band [95 %] | "
              "L2 scene-dep. (m) | x ego-mlp-full | diff to base [95 %] | diff to blank band [95 %] | fit s (median) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        b0 = R["ego-mlp-full"]
        for k, v in R.items():
            blank_row = R.get("blank band")
            base_row, no_blank = k == "ego-mlp-full", k == "ego-mlp-full" or blank_row is None or k == "blank band"
            fit = f"{np.median(times[k]):.0f}" if k in times else ""
            print(f"| {k if base_row else '+ residual, ' + k} | {v.mean():.4f} | {v.mean() / b0.mean():.3f} | "
                  f"{'' if base_row else ci(v, b0, every, cl)} | {'' if no_blank else ci(v, blank_row, every, cl)} | "
                  f"{v[:, dep].mean():.4f} | {v[:, dep].mean() / b0[:, dep].mean():.3f} | "
                  f"{'' if base_row else ci(v, b0, dep, cld)} | {'' if no_blank else ci(v, blank_row, dep, cld)} | {fit} |")
        for k, v in reads.items():
            if v:
                a = np.array(v)
                print(f"{k}: val stop flag read from the band alone: accuracy {a[:, 0].mean():.3f}, AUC "
                      f"{np.nanmean(a[:, 1]):.3f} (seed mean; always the majority class: "
                      f"{max(stop[va, 1].mean(), 1 - stop[va, 1].mean()):.3f})")
        trend.append((n_sc, len(tr), {k: (v.mean(), v[:, dep].mean()) for k, v in R.items()}))
        print(f"targets (issue 19, for the camera+ego planner): <= 0.90 x ego-mlp-full on val = {0.9 * b0.mean():.4f} m; "
              f"<= 0.80 x on the scene-dependent split = {0.8 * b0[:, dep].mean():.4f} m", flush=True)
    if len(trend) > 1:
        keys = list(trend[0][2])
        print("\n## data-size trend: L2 avg val / scene-dep. (m)")
        print("| train scenes | samples | " + " | ".join(keys) + " |")
        print("|---|---|" + "---|" * len(keys))
        for n_sc, n_s, v in trend:
            print(f"| {n_sc} | {n_s} | " + " | ".join(f"{v[k][0]:.4f} / {v[k][1]:.4f}" for k in keys) + " |")
    print(f"wall {time.perf_counter() - t0:.0f} s (images {t_load:.0f} s), CPU {time.process_time() - c0:.0f} s")


if __name__ == "__main__":
    main()
