"""Do the cameras matter? Issue 19's planner comparison over trained, evaluated runs (not a test).

    .venv/bin/python bench/bench_cameras.py --work out/bp/work --camera out/runs/base-s0,out/runs/base-s1 \
        --blind out/runs/blind-s0,out/runs/blind-s1 [--other NAME=RUN,RUN ...]

Each `--camera` / `--blind` / `--other` run must hold `eval-val.json` and its per-sample results
(`cli.py evaluate --run RUN --split val`), one run per seed, seeds in the same order. Rows:

- `const-vel`, `const-vel-yaw`, `ego-mlp` (status + command): `vlp.evaluate.evaluate_baseline`;
- `ego-mlp-full` (status + command + CAN bus + 2 s past trajectory, exactly the camera+ego ego inputs):
  the `EgoBase` inside each `--camera` run (`model.planner_base = ego-mlp`: fitted on the train split with
  the reference recipe before training, then frozen), i.e. the camera planner with its BEV residual
  removed, evaluated on the same val samples;
- the camera runs, their blind twins (`model.blind`: the same network and training, camera branch removed)
  and any `--other` runs.

For each row: L2 avg / collision avg (stp3 protocol) over seeds, vehicle / pedestrian AP, and the
scene-clustered paired bootstrap (`vlp.stats`) of `camera - ego-mlp-full` and `camera - blind` per sample,
seeds pooled, on `val` and on the scene-dependent split (`departing_tokens`: the GT 3 s future brakes,
starts, stops or turns), its size printed.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def ego_mlp_full(run: Path, work: str, out: Path) -> dict:
    """Evaluate the frozen EgoBase of `run` (its BEV residual removed) on val; returns the public result."""
    import torch

    from vlp.eval.evaluate import table_or_none, evaluate_predictions, load_table, split_rows, write_outputs
    from vlp.eval.evaluate import EvalConfig
    from vlp.eval.metrics import table_column
    from vlp.model.model import EgoBase, ego_features
    from vlp.train.train import load_checkpoint

    ck = load_checkpoint(run / "checkpoints" / "last.pt")
    base = EgoBase(6)
    base.load_state_dict({k[len("planner.base."):]: v for k, v in ck["model"].items() if k.startswith("planner.base.")})
    samples, agents = load_table(work, "samples"), load_table(work, "agents")
    rows = split_rows(samples, "val")
    f = ego_features(torch.from_numpy(table_column(samples, "command_id").astype(np.int64)[rows]),
                     torch.from_numpy(table_column(samples, "ego_status", (6,)).astype(np.float32)[rows]),
                     torch.from_numpy(table_column(samples, "can_bus", (9,)).astype(np.float32)[rows]),
                     torch.from_numpy(table_column(samples, "ego_hist_traj", (4, 2)).astype(np.float32)[rows]),
                     torch.from_numpy(table_column(samples, "ego_hist_mask", (4,)).astype(bool)[rows]))
    with torch.no_grad():
        traj = base.eval()(f).numpy()
    pred = {"sample_token": [str(t) for t in table_column(samples, "sample_token")[rows]], "traj": traj.astype(np.float32),
            "n_params": sum(p.numel() for p in base.net.parameters()), "latency_ms": float("nan")}
    cfg = EvalConfig()
    res = evaluate_predictions(pred, samples, agents, cfg, "val", lanes=table_or_none(work, "lanes"))
    res["baseline"], res["regime"] = "ego-mlp-full", "ego inputs only"
    return write_outputs(out, "ego-mlp-full", "val", res, samples, agents, work, cfg)


COST_VARIANTS = {  # name -> model / train changes on top of preset small, camera+ego
    "default (issue 10)": {"model": {"planner_base": "none", "use_ego_hist": False}},
    "+ use_ego_hist": {"model": {"planner_base": "none", "use_ego_hist": True}},
    "+ planner_base=ego-mlp": {"model": {"use_ego_hist": True, "planner_base": "ego-mlp"}},
    "+ blind (the twin)": {"model": {"use_ego_hist": True, "planner_base": "ego-mlp", "blind": True}},
    "+ occ_norm=positives": {"model": {"use_ego_hist": True, "planner_base": "ego-mlp"}, "train": {"occ_norm": "positives"}},
}


def step_cost(data: str, work: str, steps: int) -> dict:
    """Median CPU seconds of one training step (1 thread, bf16, not compiled) per variant, interleaved
    on the same 3 batches (`bench_planner.interleaved_step_cpu`)."""
    from bench.bench_planner import interleaved_step_cpu
    from vlp.model import config as C
    from vlp.model.config import REGIMES

    return interleaved_step_cpu({name: C.build("small", {"data": {"dataroot": data, "work": work}, "vlp": {"mode": "none"},
                                                         "model": {**REGIMES["camera+ego"], **ch.get("model", {})},
                                                         "train": ch.get("train", {})})
                                 for name, ch in COST_VARIANTS.items()}, steps)


def per_sample(json_path: Path) -> dict:
    from vlp.core.fileio import read_parquet

    from vlp.eval.evaluate import samples_path
    from vlp.eval.stats import per_sample_values

    return per_sample_values(read_parquet(samples_path(json_path)).to_pydict(), "stp3")


def departing_tokens(work: str) -> set:
    """The scene-dependent split on val (`vlp.eval.metrics.departs_from_constant_velocity`: a complete 3 s
    GT future that brakes, starts, stops or turns)."""
    from vlp.eval.evaluate import load_table, split_rows
    from vlp.eval.metrics import departs_from_constant_velocity, table_column

    samples = load_table(work, "samples")
    rows = split_rows(samples, "val")
    fut = table_column(samples, "ego_fut_traj", (6, 2)).astype(np.float64)[rows]
    mask = table_column(samples, "ego_fut_mask", (6,)).astype(bool)[rows] & np.isfinite(fut).all(-1)
    keep = departs_from_constant_velocity(np.nan_to_num(fut), mask)
    return {str(t) for t in table_column(samples, "sample_token")[rows][keep]}


def mean_over(vals: dict, metric: str, keep: set | None) -> float:
    xs = [v[metric] for tok, (_, v) in vals.items() if (keep is None or tok in keep) and np.isfinite(v[metric])]
    return float(np.mean(xs)) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default="out/bp/work")
    ap.add_argument("--data", default="out/bp/data", help="dataroot (for --cost-steps)")
    ap.add_argument("--cost-steps", type=int, default=0, help="timed training steps per model variant (0: skip)")
    ap.add_argument("--cost-only", action="store_true", help="only the step costs")
    ap.add_argument("--camera", default="", help="comma-separated runs (planner_base=ego-mlp), one per seed")
    ap.add_argument("--blind", default="", help="their blind twins, the same seeds in the same order")
    ap.add_argument("--other", action="append", default=[], help="NAME=RUN,RUN: more rows")
    ap.add_argument("--pair", action="append", default=[], help="A=B: also the paired difference of row A minus row B "
                    "(e.g. an --other camera-only row and its blind twin)")
    ap.add_argument("--out", default="out/runs/ref")
    args = ap.parse_args()
    from vlp.eval.evaluate import evaluate_baseline
    from vlp.eval.stats import paired_interval

    if args.cost_steps:
        cost = step_cost(args.data, args.work, args.cost_steps)
        first = next(iter(cost.values()))
        print(f"training step CPU time (1 thread, preset small, camera+ego, bf16, not compiled, median of {args.cost_steps}):")
        for name, c in cost.items():
            print(f"  {name:<26} {c * 1000:7.1f} ms  ({c / first:.2f}x)")
        if args.cost_only:
            return
    out = Path(args.out)
    rows: dict[str, list[Path]] = {}
    for name in ("const-vel", "const-vel-yaw", "ego-mlp"):  # (reused when already evaluated)
        if not (out / name / "eval-val.json").exists():
            evaluate_baseline(name, args.work, "val", out=out / name)
        rows[name] = [out / name / "eval-val.json"]
    cams = [Path(r) for r in args.camera.split(",")]
    rows["ego-mlp-full"] = []
    for r in cams:
        d = out / f"ego-mlp-full-{r.name}"
        if not (d / "eval-val.json").exists():
            ego_mlp_full(r, args.work, d)
        rows["ego-mlp-full"].append(d / "eval-val.json")
    rows["camera+ego"] = [r / "eval-val.json" for r in cams]
    if args.blind:
        rows["blind twin"] = [Path(r) / "eval-val.json" for r in args.blind.split(",")]
    for item in args.other:
        name, runs = item.split("=", 1)
        rows[name] = [Path(r) / "eval-val.json" for r in runs.split(",")]
    for r in [r for paths in rows.values() for r in paths]:
        if not r.exists():
            raise SystemExit(f"{r}: missing (cli.py evaluate --run RUN --split val writes it)")

    dep = departing_tokens(args.work)
    vals = {name: [per_sample(p) for p in paths] for name, paths in rows.items()}
    n_val = len(vals["const-vel"][0])
    print(f"val: {n_val} evaluated samples; scene-dependent (departs from constant velocity): {len(dep)}")
    print(f"{'row':<16} {'seeds':>5} {'L2 val':>12} {'L2 scene-dep':>12} {'Col val %':>12} {'veh AP':>7} {'ped AP':>7}")
    for name, paths in rows.items():
        l2 = [mean_over(v, "L2 avg", None) for v in vals[name]]
        l2d = [mean_over(v, "L2 avg", dep) for v in vals[name]]
        col = [mean_over(v, "Col% avg", None) for v in vals[name]]
        aps = [json.loads(p.read_text()).get("occupancy") or {} for p in paths]
        veh = [a.get("vehicle", {}).get("ap", float("nan")) for a in aps]
        ped = [a.get("pedestrian", {}).get("ap", float("nan")) for a in aps]
        fmt = lambda xs, nd=3: "/".join(f"{x:.{nd}f}" for x in xs)  # noqa: E731
        print(f"{name:<16} {len(paths):>5} {fmt(l2):>12} {fmt(l2d):>12} {fmt(col):>12} {np.nanmean(veh):>7.3f} {np.nanmean(ped):>7.3f}")
    print("\npaired differences (row - reference), scene-clustered bootstrap 95 %, seeds pooled:")
    pairs = [("camera+ego", "ego-mlp-full")] + ([("camera+ego", "blind twin"), ("blind twin", "ego-mlp-full")] if args.blind else [])
    pairs += [(n, "ego-mlp-full") for n in rows if n not in ("const-vel", "const-vel-yaw", "ego-mlp", "ego-mlp-full",
                                                            "camera+ego", "blind twin")]
    for item in args.pair:
        a, b = item.split("=", 1)
        if a not in rows or b not in rows:
            raise SystemExit(f"--pair {item}: rows are {', '.join(rows)}")
        pairs.append((a, b))
    for a, b in pairs:
        for metric in ("L2 avg", "Col% avg"):
            for label, keep in (("val", None), ("scene-dep", dep)):
                ra = [{t: v for t, v in x.items() if keep is None or t in keep} for x in vals[a]]
                n = min(len(ra), len(vals[b]))  # the seeds both rows have
                ra, rb = ra[:n], vals[b][:n]
                iv = paired_interval(ra, rb, metric)
                if iv:
                    ratio = mean_over_all(ra, metric) / mean_over_all(rb, metric, keep)
                    print(f"  {a} - {b} [{metric}, {label}]: {iv['mean']:+.4f} [{iv['lo']:+.4f}, {iv['hi']:+.4f}] "
                          f"p={iv['p']:.3f} ({iv['n_clusters']} scenes); ratio {ratio:.3f}")


def mean_over_all(vals_list: list, metric: str, keep: set | None = None) -> float:
    return float(np.mean([mean_over(v, metric, keep) for v in vals_list]))


if __name__ == "__main__":
    main()
