"""PDM score throughput: one planner on a split (default: the benchmark dataset's val split), stage by stage.

    python bench/bench_pdms.py --work out/bench/work [--dataroot DIR] [--split val] [--planner const-vel|gt]
                               [--repeats 3]

Stages: the maps (drivable area, lanes, centrelines of every location), the scenes (objects at 10 Hz, route
centrelines), then `pdm_scores` (the reference planner's 15 proposals tracked and scored, the plan tracked and
scored), whose median over `--repeats` runs is the figure; the goal is <= 60 s for the whole on 2 cores.
Prints the CPU (lscpu's model name) and the core count; the machine may be shared: say so beside the numbers.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from data.tables import load_table  # noqa: E402
from vlp.eval import pdms  # noqa: E402
from vlp.eval.baselines import const_velocity  # noqa: E402
from vlp.eval.metrics import table_column  # noqa: E402
from vlp.model.data import resolve_samples  # noqa: E402


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, subprocess.CalledProcessError, StopIteration):
        return "unknown CPU"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="out/bench/work")
    ap.add_argument("--dataroot", default=None, help="default: the one the tables were built from")
    ap.add_argument("--split", default="val")
    ap.add_argument("--planner", choices=("const-vel", "gt"), default="const-vel")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    samples, agents = load_table(args.work, "samples"), load_table(args.work, "agents")
    rows = resolve_samples(samples, args.split)
    tokens = table_column(samples, "sample_token").astype(str)[rows].tolist()
    dataroot = pdms.dataroot_for(args.work, args.dataroot)
    cfg = pdms.PDMSConfig()

    t0 = time.perf_counter()
    locs = table_column(samples, "location").astype(str)[rows]
    maps = pdms.load_maps(dataroot, locs, cfg)
    t_maps = time.perf_counter() - t0
    _, gt, full = pdms.gt_futures(samples, tokens)
    keep = np.flatnonzero(full)
    t0 = time.perf_counter()
    scn = pdms.build_scenes(samples, agents, [tokens[i] for i in keep], gt[keep], maps, 6, cfg)
    t_scenes = time.perf_counter() - t0
    if args.planner == "gt":
        traj = gt[keep]
    else:
        traj = const_velocity(np.nan_to_num(table_column(samples, "ego_status", (6,)).astype(np.float64)[rows][keep]))
    times = []
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        res = pdms.pdm_scores(traj, scn, cfg)
        times.append(time.perf_counter() - t0)
    t_score = float(np.median(times))
    total = t_maps + t_scenes + t_score
    print(f"PDM score, planner {args.planner}, split {args.split}: {len(keep)} samples scored "
          f"({len(tokens) - len(keep)} without a full GT future excluded), {len(maps)} maps")
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores visible; load average {os.getloadavg()[0]:.1f} (shared machine?)")
    print(f"{'stage':<44} {'s':>8} {'ms/sample':>10}")
    for name, t in (("maps (drivable union, lanes, centrelines)", t_maps), ("scenes (objects at 10 Hz, routes)", t_scenes),
                    (f"pdm_scores (median of {len(times)}: reference + plan)", t_score), ("total", total)):
        print(f"{name:<44} {t:>8.2f} {1000 * t / max(len(keep), 1):>10.2f}")
    print(f"scoring runs: {', '.join(f'{t:.2f}' for t in times)} s; goal <= 60 s in total: "
          f"{'met' if total <= 60 else 'NOT met'}")
    print(f"means: PDMS {100 * res['pdms'].mean():.1f}, NC {100 * res['nc'].mean():.1f}, DAC {100 * res['dac'].mean():.1f}, "
          f"TTC {100 * res['ttc'].mean():.1f}, EP {100 * res['ep'].mean():.1f}, C {100 * res['c'].mean():.1f}; "
          f"reference PDMS {100 * res['ref_pdms'].mean():.1f}")


if __name__ == "__main__":
    main()
