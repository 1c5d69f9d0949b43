"""Does bf16 autocast change results beyond seed noise? The same short run in fp32 and bf16 (not a test).

    .venv/bin/python bench/bench_precision.py --data D --work W --max-steps 400 --out out/bench-precision

Trainings of the same preset and schedule (VLP off, so no embedding cache is needed), fp32 and
bf16 for each of `--seeds` seeds: bf16 - fp32 with the same seed is the precision effect, fp32 seed
s - fp32 seed 0 the seed effect (the yardstick).
Printed: the loss curves' mean absolute difference (per logged step, smoothed over 20 steps), the
final smoothed loss, and val L2 avg / collision avg / vehicle IoU of each run. bf16 "does not
change results beyond seed noise" when |bf16 - fp32| (same seed) is within |fp32 seed 1 - fp32 seed 0|.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def smooth(x: np.ndarray, k: int = 20) -> np.ndarray:
    return np.convolve(x, np.ones(k) / k, mode="valid") if len(x) >= k else x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", default="out/bench-precision")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--epochs", type=int, default=0, help="0: the preset's (the cosine spans them; --max-steps stops early)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=2, help="seeds, each trained in fp32 and bf16")
    ap.add_argument("--set", dest="set_items", action="append", default=[])
    args = ap.parse_args()

    out = Path(args.out)
    runs = {f"{p} s{s}": (p, s) for s in range(args.seeds) for p in ("fp32", "bf16")}
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    pending = []
    for name, (prec, seed) in runs.items():
        run = out / name.replace(" ", "-")
        if (run / "eval-val.json").exists():
            continue
        argv = [sys.executable, str(REPO / "cli.py"), "train", "--dataroot", args.data, "--work", args.work, "--vlp", "none",
                "--preset", args.preset, "--precision", prec, "--seed", str(seed), "--max-steps", str(args.max_steps),
                "--out", str(run), "--no-progress", "--set", f"train.threads={threads}",
                *[x for s in args.set_items for x in ("--set", s)]]
        if args.epochs:
            argv += ["--epochs", str(args.epochs)]
        if (run / "checkpoints" / "last.pt").exists():
            argv.append("--resume")
        run.mkdir(parents=True, exist_ok=True)
        pending.append((run, argv))
    while pending:
        batch, pending = pending[: args.jobs], pending[args.jobs:]
        procs = [(run, subprocess.Popen(argv, cwd=REPO, stdout=open(run / "train.log", "a"), stderr=subprocess.STDOUT))
                 for run, argv in batch]
        for run, p in procs:
            if p.wait() != 0:
                raise SystemExit(f"training {run} failed; see {run / 'train.log'}")
            subprocess.run([sys.executable, str(REPO / "cli.py"), "evaluate", "--run", str(run), "--split", "val",
                            "--dataroot", args.data, "--work", args.work], cwd=REPO, check=True,
                           stdout=open(run / "eval.log", "w"), stderr=subprocess.STDOUT)

    curves, evals = {}, {}
    for name in runs:
        run = out / name.replace(" ", "-")
        rows = [r for r in (json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip())
                if r.get("split", "train") == "train"]  # not the val pass's rows
        curves[name] = np.array([r["loss"] for r in rows])
        evals[name] = json.loads((run / "eval-val.json").read_text())
    n = min(len(c) for c in curves.values())
    sm = {k: smooth(v[:n]) for k, v in curves.items()}

    def gap(a, b):
        return float(np.mean(np.abs(sm[a] - sm[b])))

    print(f"\npreset {args.preset}, {n} steps, VLP off; loss smoothed over 20 steps")
    print(f"{'run':<8} {'final loss':>10} {'L2 avg (m)':>10} {'Col avg (%)':>11} {'IoU veh@.5':>10} {'precision':>9}")
    for name in runs:
        e = evals[name]
        veh = (e.get("occupancy") or {}).get("vehicle", {}).get("iou@0.5", e.get("iou", {}).get("vehicle"))
        prec = json.loads((out / name.replace(" ", "-") / "config.json").read_text())["_run"].get("precision")
        print(f"{name:<8} {sm[name][-1]:>10.4f} {e['L2']['avg']:>10.3f} {e['col']['avg']:>11.3f} "
              f"{veh if veh is not None else float('nan'):>10.3f} {prec:>9}")
    seeds = range(args.seeds)
    l2 = {k: e["L2"]["avg"] for k, e in evals.items()}
    prec_gap = [gap(f"bf16 s{s}", f"fp32 s{s}") for s in seeds]
    seed_gap = [gap(f"fp32 s{s}", "fp32 s0") for s in seeds if s]
    prec_l2 = [l2[f"bf16 s{s}"] - l2[f"fp32 s{s}"] for s in seeds]
    seed_l2 = [l2[f"fp32 s{s}"] - l2["fp32 s0"] for s in seeds if s] + [l2[f"bf16 s{s}"] - l2["bf16 s0"] for s in seeds if s]
    print("\nloss curves, mean |difference|: bf16 vs fp32, same seed: " + ", ".join(f"{x:.4f}" for x in prec_gap)
          + "; fp32 seed s vs seed 0: " + ", ".join(f"{x:.4f}" for x in seed_gap))
    print("val L2 avg difference: bf16 - fp32, same seed: " + ", ".join(f"{x:+.3f}" for x in prec_l2)
          + " m; seed s - seed 0 (fp32, bf16): " + ", ".join(f"{x:+.3f}" for x in seed_l2) + " m")
    if seed_l2:
        within = max(map(abs, prec_l2)) <= max(map(abs, seed_l2)) and max(prec_gap) <= max(seed_gap)
        print(f"bf16 within seed noise on both: {'yes' if within else 'no'} ({args.seeds} seeds: a yardstick, not a test)")


if __name__ == "__main__":
    main()
