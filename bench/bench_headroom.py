"""How much could seeing help on this data? Privileged-information references for issue 19 (not a test).

    .venv/bin/python bench/bench_headroom.py [--scenes 44 --val-scenes 16 --seed 0] [--mlp-seeds 0,1,2]

The camera+ego targets of issue 19 are ratios to `ego-mlp-full` (an MLP on every ego input the camera
planner reads: status, command, CAN bus, the 2 s past trajectory). What the cameras can add is what the
scene ahead decides about the ego's next 3 s: a lead vehicle, a red light or an occupied crossing to stop
at, a curve to slow for. The synthetic ego *is* an IDM driver whose inputs at each keyframe are exactly
these; this benchmark re-simulates every scene of the default benchmark dataset (`synth --scenes 44
--val-scenes 16 --seed 0`, written here without images: a scene's content does not depend on them) and
records, at each keyframe, the simulator's own inputs to the ego's IDM (`TrafficSim.step()`'s aux):

- `lead`: the gap to the vehicle it follows (lane leader, merge leader) and that vehicle's speed;
- `stop`: the gap to the nearest red-light stop line or busy crossing it can still stop for;
- `curve`: the speed cap of the curves within 30 m;
- `idm-acc`: the IDM acceleration the simulator applied at that instant (a function of all the above).

Each row is `ego-mlp-full` with some of these appended, fitted with the reference recipe
(`vlp.eval.baselines.train_ego_mlp`, seeds `--mlp-seeds`), evaluated on val and on the scene-dependent split
(stp3 L2 avg), with the paired scene-clustered bootstrap against `ego-mlp-full` (seeds pooled). A row with
perfect perception of the scene is a *reference*, not a bound: a better learner could do better (and the
future also holds events that start after t0, e.g. a light that turns red within the 3 s), but it says
how much of each target a planner could reach by seeing the things that drive the simulated ego.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.bench_drive import cpu_name  # noqa: E402
from vlp.model.data import STOP_CLIP_M  # noqa: E402

GAP_CLIP_M = STOP_CLIP_M  # gaps beyond this (or no leader / stop point) read as "nothing ahead" (the model's stop target's clip)
GROUPS = {"lead": [0, 1, 2], "stop": [3, 4], "curve": [5], "idm-acc": [6]}
ROWS = [("lead", ["lead"]), ("stop", ["stop"]), ("curve", ["curve"]), ("lead+stop+curve", ["lead", "stop", "curve"]),
        ("idm-acc", ["idm-acc"]), ("all", ["lead", "stop", "curve", "idm-acc"])]


def ego_idm_inputs(samples, seed: int) -> np.ndarray:
    """(N, 7) the simulated ego's IDM inputs at each samples row's keyframe, re-simulated from the dataset seed."""
    from data.synth_map import build_city
    from data.synth_sim import SimConfig, TrafficSim
    from vlp.eval.metrics import table_column

    names = table_column(samples, "scene_name").astype(str)
    locs = table_column(samples, "location").astype(str)
    frame = table_column(samples, "frame_idx").astype(np.int64)
    maps, aux = {}, {}
    for name in sorted(set(names)):
        i = int(name.split("-")[1]) - 1  # data.synth names scene i "scene-{i+1:04d}"
        loc = locs[names == name][0]
        sim = TrafficSim(maps.setdefault(loc, build_city(loc)), np.random.default_rng([seed, i, 0]), SimConfig())
        rec = [sim.step() for _ in range(sim.n_steps)]
        aux[name] = [rec[k] for k in sim.key_steps]

    def feats(a: dict) -> list:
        lead = a["gap_lead"] < GAP_CLIP_M
        stop = a["gap_stop"] < GAP_CLIP_M
        return [min(a["gap_lead"], GAP_CLIP_M), float(lead), a["v_lead"] if lead else 0.0,
                min(a["gap_stop"], GAP_CLIP_M), float(stop), a["v_cap"], a["acc"]]

    return np.array([feats(aux[n][k]) for n, k in zip(names, frame)], dtype=np.float32)


def stp3_per_sample(l2: np.ndarray) -> np.ndarray:
    """(n, 6) per-step L2 -> (n,) each sample's stp3 L2 avg (the mean over the 1 / 2 / 3 s horizons of the
    mean over each horizon's steps), what the benchmarks pair per sample."""
    from vlp.eval.stats import HORIZON_STEPS

    return np.mean([l2[:, :k].mean(1) for k in HORIZON_STEPS], axis=0)


def planning_arrays(samples) -> tuple:
    """What the reference-MLP benchmarks fit and score on, from the samples table: `ego-mlp-full`'s inputs
    (N, F), the GT future (N, 6, 2) and its mask (N, 6), the scene tokens (N,), the train rows, the val rows
    with a full future, and which of those are in the scene-dependent split."""
    from vlp.eval.baselines import ego_mlp_full_features
    from vlp.eval.metrics import departs_from_constant_velocity, table_column

    fut = table_column(samples, "ego_fut_traj", (6, 2)).astype(np.float32)
    mask = table_column(samples, "ego_fut_mask", (6,)).astype(bool) & np.isfinite(fut).all(-1)
    split = table_column(samples, "split").astype(str)
    tr = np.nonzero(split == "train")[0]
    va = np.nonzero((split == "val") & mask.all(1))[0]
    return (ego_mlp_full_features(samples), fut, mask, table_column(samples, "scene_token").astype(str), tr, va,
            departs_from_constant_velocity(fut[va], mask[va]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=44)
    ap.add_argument("--val-scenes", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0, help="the synthetic dataset's seed")
    ap.add_argument("--mlp-seeds", default="0,1,2")
    ap.add_argument("--tmp", default=None, help="folder for the no-image dataset (default: a temporary one)")
    args = ap.parse_args()
    mlp_seeds = [int(s) for s in args.mlp_seeds.split(",")]

    from data.synth import generate
    from data.tables import build_tables
    from vlp.eval.baselines import EgoMLPConfig, train_ego_mlp
    from vlp.eval.evaluate import load_table
    from vlp.eval.metrics import l2_per_step
    from vlp.eval.stats import cluster_bootstrap

    t0 = time.perf_counter()
    tmp = Path(args.tmp) if args.tmp else Path(tempfile.mkdtemp(prefix="vlp-headroom-"))
    data, work = tmp / "data", tmp / "work"
    if not (work / "tables" / "manifest.json").exists():
        generate(data, scenes=args.scenes, seed=args.seed, val_scenes=args.val_scenes, images=False, progress=False)
        build_tables(data, None, work, progress=False)
    samples = load_table(work, "samples")
    idm = ego_idm_inputs(samples, args.seed)
    base, fut, mask, scene, tr, va, dep = planning_arrays(samples)

    def per_sample(feats: np.ndarray, s: int) -> np.ndarray:
        m = train_ego_mlp(feats[tr], fut[tr], mask[tr], EgoMLPConfig(seed=s))
        return stp3_per_sample(l2_per_step(m.predict(feats[va]), fut[va]))

    ref = np.stack([per_sample(base, s) for s in mlp_seeds])  # (S, n)
    print(f"# bench_headroom: default benchmark dataset synth --scenes {args.scenes} --val-scenes {args.val_scenes} "
          f"--seed {args.seed} (no images); {len(tr)} train, {len(va)} val samples with a full future, {int(dep.sum())} "
          f"in the scene-dependent split; MLP seeds {mlp_seeds}; CPU {cpu_name()}")
    print("| row | L2 avg val (m) | x ego-mlp-full | paired diff val [95 %] | L2 scene-dep. (m) | x ego-mlp-full | paired diff scene-dep. [95 %] |")
    print("|---|---|---|---|---|---|---|")
    print(f"| ego-mlp-full | {ref.mean():.3f} | 1.000 | | {ref[:, dep].mean():.3f} | 1.000 | |")
    for label, groups in ROWS:
        cols = sum((GROUPS[g] for g in groups), [])
        feats = np.concatenate([base, idm[:, cols]], axis=1)
        row = np.stack([per_sample(feats, s) for s in mlp_seeds])
        d = (row - ref).ravel()
        cl = np.tile(scene[va], len(mlp_seeds))
        dd = (row - ref)[:, dep].ravel()
        cld = np.tile(scene[va][dep], len(mlp_seeds))
        bv, bd = cluster_bootstrap(d, cl), cluster_bootstrap(dd, cld)
        print(f"| + {label} | {row.mean():.3f} | {row.mean() / ref.mean():.3f} | {bv['mean']:+.3f} [{bv['lo']:+.3f}, "
              f"{bv['hi']:+.3f}] | {row[:, dep].mean():.3f} | {row[:, dep].mean() / ref[:, dep].mean():.3f} | "
              f"{bd['mean']:+.3f} [{bd['lo']:+.3f}, {bd['hi']:+.3f}] |", flush=True)
    print(f"targets (issue 19): camera+ego <= 0.90 x ego-mlp-full on val = {0.9 * ref.mean():.3f} m; "
          f"<= 0.80 x on the scene-dependent split = {0.8 * ref[:, dep].mean():.3f} m")
    print(f"wall {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
