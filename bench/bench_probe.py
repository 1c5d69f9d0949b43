"""Do the camera planner's features see what drives the ego? Linear probes for issue 19 (not a test).

    .venv/bin/python bench/bench_probe.py --camera RUN[,RUN...] --blind RUN[,RUN...] [--seed 0]

The runs must be trained on the synthetic default benchmark dataset (or any `cli.py synth` dataset whose
`--seed` is given): the targets are the simulated ego's own IDM inputs at each keyframe, re-simulated as in
`bench/bench_headroom.py` (`ego_idm_inputs`): is a red-light stop line or busy crossing ahead to stop for
(`stop < 60 m`), its gap, the IDM acceleration applied. For each run, the model (eval mode, the run's
precision) gives every train and val sample's

- `ego`: the planner's ego feature (the query after its BEV cross-attention, before the waypoint head);
- `bev-ahead`: the final BEV averaged over the cells ahead of the ego (x 0 - 30 m, |y| < 7.5 m);

a ridge probe (closed form, standardised features, lambda chosen on the train split by 5-fold scene CV)
is fitted on train and scored on val (what a planner trained on train faces), and, as `(val CV)`, fitted
and scored within val by 4-fold cross-validation over val scenes (whether the features hold it at all on
scenes the model never trained on, a train / val shift of the features aside): AUC of "stop ahead", R^2 of the stop gap (samples with one) and of
the IDM acceleration. The blind twin's features know the ego's motion only (a braking ego has a stop
ahead), so `camera - blind` is what the images add to the features, whether or not the planner uses it.
The difference's interval is a scene-clustered bootstrap over val scenes (runs paired by seed).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_headroom import GAP_CLIP_M, cpu_name, ego_idm_inputs  # noqa: E402

LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)
N_BOOT = 1000


def features(run: str, split: str) -> tuple[list, dict]:
    """(sample tokens, {"ego": (N, C), "bev-ahead": (N, C)}) of one run over one split."""
    import torch

    from vlp.model import precision as P
    from vlp.model.data import DrivingDataset, collate
    from vlp.train.infer import load_model

    model, cfg = load_model(run)
    prec = P.resolve(cfg.train.precision, "cpu")
    ds = DrivingDataset(cfg, split, bank=None, use_alp=False, use_slp=False)
    ds.cache_enabled = False
    g = model.grid
    xs = g.x_range[0] + (np.arange(g.bev_h) + 0.5) * (g.x_range[1] - g.x_range[0]) / g.bev_h
    ys = g.y_range[0] + (np.arange(g.bev_w) + 0.5) * (g.y_range[1] - g.y_range[0]) / g.bev_w
    ahead = torch.from_numpy(((xs[:, None] >= 0) & (xs[:, None] <= 30) & (np.abs(ys[None, :]) < 7.5)).astype(np.float32))
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=False, collate_fn=collate)
    toks, ego, bev = [], [], []
    with torch.inference_mode():
        for b in loader:
            with P.autocast(prec, "cpu"):
                out = model(b)
            toks += b["sample_token"]
            ego.append(out["ego_feat"].float().numpy())
            bev.append((out["bev"].float() * ahead).sum((2, 3)).numpy() / float(ahead.sum()))
    return toks, {"ego": np.concatenate(ego), "bev-ahead": np.concatenate(bev)}


def ridge(X: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    Xb = np.c_[X, np.ones(len(X))]
    reg = lam * np.eye(Xb.shape[1])
    reg[-1, -1] = 0.0
    return np.linalg.solve(Xb.T @ Xb + reg, Xb.T @ y)


def predict(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.c_[X, np.ones(len(X))] @ w


def fit_probe(Xtr, ytr, groups) -> np.ndarray:
    """Ridge weights with lambda picked by 5-fold CV over scenes of the train split."""
    ids = np.unique(groups)
    fold = {s: i % 5 for i, s in enumerate(ids)}
    f = np.array([fold[s] for s in groups])
    best, best_lam = np.inf, LAMBDAS[0]
    for lam in LAMBDAS:
        err = 0.0
        for k in range(5):
            tr, te = f != k, f == k
            if te.sum() == 0 or tr.sum() == 0:
                continue
            err += float(((predict(Xtr[te], ridge(Xtr[tr], ytr[tr], lam)) - ytr[te]) ** 2).sum())
        if err < best:
            best, best_lam = err, lam
    return ridge(Xtr, ytr, best_lam)


def auc(score: np.ndarray, label: np.ndarray) -> float:
    """ROC AUC by the rank statistic, tied scores sharing their mean rank; nan with one class."""
    pos = label.astype(bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(score, kind="stable")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    _, tie = np.unique(score, return_inverse=True)
    ranks = (np.bincount(tie, ranks) / np.bincount(tie))[tie]  # the mean rank of each group of ties
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def r2(pred: np.ndarray, y: np.ndarray) -> float:
    return float(1 - ((pred - y) ** 2).sum() / max(((y - y.mean()) ** 2).sum(), 1e-12))


def scores(pred: dict, y: dict, sel: np.ndarray) -> dict:
    st = y["stop"][sel]
    out = {"AUC stop ahead": auc(pred["stop"][sel], st), "R2 IDM acc": r2(pred["acc"][sel], y["acc"][sel])}
    gs = sel & y["stop"]
    out["R2 stop gap"] = r2(pred["gap"][gs], y["gap"][gs]) if gs.sum() > 2 else float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--camera", required=True, help="comma-separated camera runs (one per seed)")
    ap.add_argument("--blind", required=True, help="comma-separated blind-twin runs, seeds in the same order")
    ap.add_argument("--seed", type=int, default=0, help="the synthetic dataset's --seed")
    args = ap.parse_args()

    from vlp.eval.evaluate import load_table
    from vlp.eval.metrics import table_column
    from vlp.train.train import load_run_config

    cams, blinds = args.camera.split(","), args.blind.split(",")
    if len(cams) != len(blinds):
        raise SystemExit("--camera and --blind need the same number of runs (paired by seed)")
    cfg = load_run_config(Path(cams[0]))
    samples = load_table(cfg.data.work, "samples")
    idm = ego_idm_inputs(samples, args.seed)
    tok = table_column(samples, "sample_token").astype(str)
    scene = dict(zip(tok, table_column(samples, "scene_token").astype(str)))
    row = {t: i for i, t in enumerate(tok)}

    def targets(tokens):
        a = idm[[row[t] for t in tokens]]
        return {"stop": a[:, 4] > 0.5, "gap": a[:, 3], "acc": a[:, 6]}

    results = {}  # (kind, feat) -> list over seeds of (val tokens, {metric: per-bootstrap-ready preds})
    for kind, runs in (("camera", cams), ("blind", blinds)):
        for run in runs:
            ttr, ftr = features(run, "train")
            tva, fva = features(run, "val")
            ytr, yva = targets(ttr), targets(tva)
            gtr = np.array([scene[t] for t in ttr])
            for name in ftr:
                mu, sd = ftr[name].mean(0), ftr[name].std(0) + 1e-6
                Xtr, Xva = (ftr[name] - mu) / sd, (fva[name] - mu) / sd
                pred = {}
                for key, yt in (("stop", ytr["stop"].astype(np.float64)), ("acc", ytr["acc"]), ("gap", ytr["gap"])):
                    sel = ytr["stop"] if key == "gap" else np.ones(len(ttr), bool)
                    pred[key] = predict(Xva, fit_probe(Xtr[sel], yt[sel], gtr[sel]))
                results.setdefault((kind, name), []).append((tva, pred, yva))
                # the same probe fitted within val (4-fold over val scenes): is it decodable at all, train/val shift aside
                gva = np.array([scene[t] for t in tva])
                ids = np.unique(gva)
                fold = np.array([{s: i % 4 for i, s in enumerate(ids)}[g] for g in gva])
                cv = {k: np.zeros(len(tva)) for k in ("stop", "acc", "gap")}
                Xv = (fva[name] - fva[name].mean(0)) / (fva[name].std(0) + 1e-6)
                for k in range(4):
                    tr_, te_ = fold != k, fold == k
                    for key, yt in (("stop", yva["stop"].astype(np.float64)), ("acc", yva["acc"]), ("gap", yva["gap"])):
                        sel = tr_ & yva["stop"] if key == "gap" else tr_
                        cv[key][te_] = predict(Xv[te_], fit_probe(Xv[sel], yt[sel], gva[sel]))
                results.setdefault((kind, name + " (val CV)"), []).append((tva, cv, yva))

    print(f"# bench_probe: CPU {cpu_name()}; camera {cams}; blind {blinds}; targets: the simulated ego's IDM inputs "
          f"(stop ahead = a red-light stop line or busy crossing within {GAP_CLIP_M:.0f} m)")
    metrics = ("AUC stop ahead", "R2 stop gap", "R2 IDM acc")
    print("| features | run | " + " | ".join(metrics) + " |")
    print("|---|---|" + "---|" * len(metrics))
    for (kind, name), per_seed in results.items():
        vals = [scores(p, y, np.ones(len(t), bool)) for t, p, y in per_seed]
        cells = [" / ".join(f"{v[m]:.3f}" for v in vals) for m in metrics]
        print(f"| {name} | {kind} | " + " | ".join(cells) + " |")
    # camera - blind, scene-clustered bootstrap over val scenes, seeds paired
    rng = np.random.default_rng(0)
    for name in ("ego", "bev-ahead", "ego (val CV)", "bev-ahead (val CV)"):
        cam, bl = results[("camera", name)], results[("blind", name)]
        tv = cam[0][0]
        scn = np.array([scene[t] for t in tv])
        ids = np.unique(scn)
        diffs = {m: [] for m in metrics}
        point = {m: np.mean([scores(c[1], c[2], np.ones(len(tv), bool))[m] - scores(b[1], b[2], np.ones(len(tv), bool))[m]
                             for c, b in zip(cam, bl)]) for m in metrics}
        for _ in range(N_BOOT):
            pick = rng.choice(ids, len(ids))
            sel = np.concatenate([np.nonzero(scn == s)[0] for s in pick])
            for m in metrics:
                d = []
                for c, b in zip(cam, bl):
                    yc = {k: v[sel] for k, v in c[2].items()}
                    pc = {k: v[sel] for k, v in c[1].items()}
                    pb = {k: v[sel] for k, v in b[1].items()}
                    d.append(scores(pc, yc, np.ones(len(sel), bool))[m] - scores(pb, yc, np.ones(len(sel), bool))[m])
                diffs[m].append(np.mean(d))
        cells = [f"{point[m]:+.3f} [{np.nanquantile(diffs[m], 0.025):+.3f}, {np.nanquantile(diffs[m], 0.975):+.3f}]" for m in metrics]
        print(f"| {name} | camera - blind | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
