"""Is the camera baseline a credible planner? Issue 10's targets on the default benchmark dataset (not a test).

    .venv/bin/python bench/bench_planner.py                       # builds the default benchmark world first
    .venv/bin/python bench/bench_planner.py --data D --work W --jobs 2 --out out/bench-planner

Trains the *baseline* (no VLP) in both regimes, `camera+ego` (the hosts' inputs: CAN bus into the
BEV, ego status into the planner, history aligned by the ego poses) and `camera-only` (nothing
derived from the ego poses), with the same preset, seed and schedule; evaluates them on val beside
the reference baselines (constant velocity, the ego-status MLP) and prints the targets:

- camera+ego L2 avg <= the ego-status MLP's x 1.10, and its collision rate below the MLP's;
- camera-only L2 avg below constant velocity's;
- baseline vehicle IoU@0.5 >= 0.30 and pedestrian IoU@0.5 > 0 (camera+ego run);
- the cost of each history frame per training step (ratio to history 0), measured side by side.

Runs resume (`train --resume` semantics: a finished run is reused), so a rerun only evaluates.

`--references-only` (issue 19) trains no camera model: the reference rows every planning table carries
(const-vel, const-vel-yaw, ego-mlp, ego-mlp-full; the MLPs over `--mlp-seeds`) on val and on the
scene-dependent split, the GT trajectory's own collision steps under the default (turned) and the
axis-aligned footprint, and the location prior's perception AP (vehicle / pedestrian, all and visible
agents, centre-distance AP), all on the same data.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def sh(argv: list[str], log: Path | None = None, env=None) -> None:
    print("$ python cli.py " + " ".join(argv), file=sys.stderr, flush=True)
    out = open(log, "a") if log else None
    try:
        subprocess.run([sys.executable, str(REPO / "cli.py"), *argv], check=True, cwd=REPO, stdout=out, stderr=out, env=env)
    finally:
        if out:
            out.close()


def interleaved_step_cpu(cfgs: dict, steps: int) -> dict:
    """{name: median CPU seconds of one training step} for each built config in `cfgs` ({name: Config}):
    1 thread, each model on the same 3 train batches, the models interleaved step by step so that machine
    noise falls on all of them alike; the first round is not timed."""
    import numpy as np
    import torch

    from vlp.model import precision as P
    from vlp.model.data import DrivingDataset, collate
    from vlp.train.train import TrainModule, make_adamw

    torch.set_num_threads(1)
    mods = {}
    for name, cfg in cfgs.items():
        ds = DrivingDataset(cfg, "train", verbose=False)
        idx = np.random.default_rng(0).permutation(len(ds))[: 3 * cfg.train.batch_size]
        bs = cfg.train.batch_size
        batches = [collate([ds[int(i)] for i in idx[j * bs:(j + 1) * bs]]) for j in range(3)]
        torch.manual_seed(0)
        m = TrainModule(cfg, None)
        m.model.channels_last()
        mods[name] = (m, make_adamw([p for p in m.parameters() if p.requires_grad], lr=2e-4), batches,
                      P.resolve(cfg.train.precision, "cpu"))
    cpu = {name: [] for name in mods}
    for r in range(steps + 1):
        for name, (m, opt, batches, prec) in mods.items():
            b = batches[r % 3]
            c0 = time.process_time()
            with P.autocast(prec, "cpu"):
                loss = m(b, None)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if r:
                cpu[name].append(time.process_time() - c0)
    return {name: statistics.median(v) for name, v in cpu.items()}


def history_cost(data: Path, work: Path, preset: str, ks: list[int], steps: int, regime: str) -> dict:
    """Median CPU seconds of one training step (1 thread) per history length, interleaved on the same batches."""
    from vlp.model import config as C
    from vlp.model.config import REGIMES

    return interleaved_step_cpu({k: C.build(preset, {"data": {"dataroot": str(data), "work": str(work)}, "vlp": {"mode": "none"},
                                                    "model": {**REGIMES[regime], "history": k}}) for k in ks}, steps)


def reference_table(work: Path, seeds: list[int], presets=("small", "base")) -> None:
    """Print the references on val and the scene-dependent split, the GT's collision steps and the prior's AP."""
    import numpy as np

    from vlp.eval import evaluate as ev
    from vlp.eval.baselines import EgoMLPConfig, baseline_predict
    from vlp.model.config import build
    from vlp.eval.metrics import CollisionConfig, table_column, collisions, obstacles_from_agents
    from vlp.model.model import grid_of
    from vlp.eval.occupancy import (AGENT_CLASSES, agent_occupancy, best_thresholds, centre_distance_ap, location_prior,
                               occupancy_metrics)

    S, A, L = ev.load_table(work, "samples"), ev.load_table(work, "agents"), ev.load_table(work, "lanes")
    tr, va = ev.split_rows(S, "train"), ev.split_rows(S, "val")
    print(f"\nreferences on val ({len(va)} samples), the MLPs over seeds {seeds} (mean +- std; per seed in brackets)")
    print(f"{'row':<14} {'L2 avg':>14} {'Col% avg':>14} {'L2 avg dyn':>14} {'Col% avg dyn':>14}  n / n dyn")
    for name in ("const-vel", "const-vel-yaw", "ego-mlp", "ego-mlp-full"):
        runs = []
        for sd in (seeds if name.startswith("ego-mlp") else seeds[:1]):
            pred, _ = baseline_predict(name, S, tr, va, EgoMLPConfig(seed=sd))
            runs.append(ev.evaluate_predictions(pred, S, A, ev.EvalConfig(), "val", lanes=L))
        cells = []
        for get in (lambda r: r["L2"]["avg"], lambda r: r["col"]["avg"], lambda r: r["scene_dependent"]["L2"]["avg"],
                    lambda r: r["scene_dependent"]["col"]["avg"]):
            v = [get(r) for r in runs]
            cells.append(f"{np.mean(v):.3f}" + (f" +- {np.std(v, ddof=1):.3f}" if len(v) > 1 else ""))
        r0 = runs[0]
        print(f"{name:<14} " + " ".join(f"{c:>14}" for c in cells) + f"  {r0['n_evaluated']} / {r0['scene_dependent']['n_evaluated']}"
              + (f"  L2 per seed {[round(r['L2']['avg'], 3) for r in runs]}" if len(runs) > 1 else ""))
    d = runs[0]["scene_dependent"]
    print(f"scene-dependent split: {d['n_samples']} of {runs[0]['n_evaluated']} val samples ({100 * d['share_of_evaluated']:.1f} %): {d['rule']}")
    tok = table_column(S, "sample_token").astype(str)[va].tolist()
    fut = table_column(S, "ego_fut_traj", (6, 2)).astype(np.float64)[va]
    mask = table_column(S, "ego_fut_mask", (6,)).astype(bool)[va] & np.isfinite(fut).all(-1)
    gt = np.where(mask[..., None], fut, 0.0)
    obs, full = obstacles_from_agents(A, tok), mask.all(1)
    for label, cfg in (("turned with the planned heading (default)", CollisionConfig()),
                       ("axis-aligned", CollisionConfig(rotate_footprint=False))):
        c = collisions(gt, obs, cfg, step_mask=mask)
        print(f"GT trajectory collision steps on val, footprint {label}: {int((c & full[:, None]).sum())} "
              f"(samples with a full future; {int(c.sum())} over every valid step)")
    ttok = table_column(S, "sample_token").astype(str)[tr].tolist()
    for preset in presets:
        g = grid_of(build(preset).model)
        otr, ova = agent_occupancy(A, ttok, g), agent_occupancy(A, tok, g)
        for who, gtr, gva, ign in (("all agents", otr["visible"] | otr["hidden"], ova["visible"] | ova["hidden"], None),
                                   ("visible agents", otr["visible"], ova["visible"], ova["hidden"])):
            prior = location_prior(gtr)
            p = np.broadcast_to(prior, gva.shape)
            m = occupancy_metrics(p, gva, AGENT_CLASSES, best_thresholds(np.broadcast_to(prior, gtr.shape), gtr), ignore=ign)
            cap = {c: centre_distance_ap(p[:, k], ova["centres"][c], g) for k, c in enumerate(AGENT_CLASSES)}
            print(f"location prior, grid {g.bev_h}x{g.bev_w} ({preset}), {who}: " + "; ".join(
                f"{c} AP {m[c]['ap']:.3f} IoU@best {m[c]['iou@best']:.3f} cAP@0.5/1/2 m "
                f"{cap[c]['ap@0.5m']:.3f}/{cap[c]['ap@1m']:.3f}/{cap[c]['ap@2m']:.3f}" for c in AGENT_CLASSES))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="out/bench-planner/data", help="dataroot (built with the default benchmark size if missing)")
    ap.add_argument("--work", default="out/bench-planner/work")
    ap.add_argument("--out", default="out/bench-planner/runs")
    ap.add_argument("--scenes", type=int, default=0, help="scenes to synthesise when --data is missing (0: the default benchmark)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--epochs", type=int, default=0, help="0: the preset's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="trainings side by side (cpu/jobs threads each)")
    ap.add_argument("--set", dest="set_items", action="append", default=[], help="extra train --set items for both runs")
    ap.add_argument("--cost-steps", type=int, default=5, help="timed steps per history length (0: skip)")
    ap.add_argument("--history-costs", default="0,1,2", help="history lengths whose step cost is measured")
    ap.add_argument("--references-only", action="store_true",
                    help="train nothing: the reference rows on val and the scene-dependent split, the GT's own "
                         "collision steps and the location prior's AP (issue 19)")
    ap.add_argument("--mlp-seeds", default="0,1,2", help="seeds of the ego-mlp / ego-mlp-full references")
    args = ap.parse_args()

    data, work, out = Path(args.data), Path(args.work), Path(args.out)
    if not (data / "v1.0-trainval").exists() and not any(data.glob("v1.0-*")):
        synth = ["--scenes", "44", "--val-scenes", "16", "--seed", "0"]  # the default benchmark (experiment --help)
        if args.scenes:
            synth = ["--scenes", str(args.scenes), "--seed", "0"]
        sh(["synth", "--out", str(data), *synth])
    sh(["build-tables", "--dataroot", str(data), "--work", str(work)])
    if args.references_only:
        import platform

        print(f"CPU: {_cpu_name() or platform.processor()}")
        reference_table(work, [int(s) for s in args.mlp_seeds.split(",")])
        return

    runs = {}
    threads = max(1, (os.cpu_count() or 1) // max(1, args.jobs))
    procs = []
    for regime in ("camera+ego", "camera-only"):
        run = out / f"baseline-{regime.replace('+', '-')}-seed{args.seed}"
        runs[regime] = run
        if (run / "checkpoints" / "last.pt").exists() and (run / "done").exists():
            continue
        argv = ["train", "--dataroot", str(data), "--work", str(work), "--vlp", "none", "--preset", args.preset,
                "--regime", regime, "--seed", str(args.seed), "--out", str(run), "--no-progress",
                "--set", f"train.threads={threads}", *[x for s in args.set_items for x in ("--set", s)]]
        if args.epochs:
            argv += ["--epochs", str(args.epochs)]
        if (run / "checkpoints" / "last.pt").exists():
            argv.append("--resume")
        run.mkdir(parents=True, exist_ok=True)
        print("$ python cli.py " + " ".join(argv), file=sys.stderr, flush=True)
        log = open(run / "train.log", "a")
        procs.append((run, time.perf_counter(), subprocess.Popen([sys.executable, str(REPO / "cli.py"), *argv], cwd=REPO,
                                                                stdout=log, stderr=log)))
        if len(procs) >= args.jobs:
            _wait(procs.pop(0))
    for p in procs:
        _wait(p)

    from vlp.eval.evaluate import evaluate_baseline, evaluate_run, load_result

    res = {}
    for regime, run in runs.items():
        res[regime] = evaluate_run(run, "val", work=str(work), dataroot=str(data))
    for name in ("const-vel", "const-vel-yaw", "ego-mlp", "ego-mlp-full"):
        res[name] = evaluate_baseline(name, str(work), "val", out=out / "reference" / name)
    cfg = json.loads((runs["camera+ego"] / "config.json").read_text())

    def l2(n):
        return res[n]["L2"]["avg"]

    def col(n):
        return res[n]["col"]["avg"]

    print(f"\nbaseline (no VLP), preset {args.preset}, seed {args.seed}, history {cfg['model']['history']}, "
          f"{cfg['_run']['train_samples']} train samples x {cfg['train']['epochs']} epochs, val {res['camera+ego']['n_evaluated']} samples")
    print(f"{'row':<14} {'regime':<12} {'L2 avg (m)':>10} {'Col avg (%)':>11} {'IoU veh@.5':>10} {'IoU ped@.5':>10} "
          f"{'veh best/AP':>12}")
    for n in ("camera+ego", "camera-only", "ego-mlp-full", "ego-mlp", "const-vel-yaw", "const-vel"):
        occ = res[n].get("occupancy") or {}
        veh, ped = occ.get("vehicle", {}), occ.get("pedestrian", {})
        reg = n if n in runs else "ego only"  # the reference baselines read the ego status, no camera
        print(f"{n:<14} {reg:<12} {l2(n):>10.3f} {col(n):>11.3f} {veh.get('iou@0.5', float('nan')):>10.3f} "
              f"{ped.get('iou@0.5', float('nan')):>10.3f} "
              f"{veh.get('iou@best', float('nan')):>6.3f}/{veh.get('ap', float('nan')):.3f}")
    occ = res["camera+ego"].get("occupancy", {})
    checks = [
        ("camera+ego L2 <= 1.10 x ego-mlp", l2("camera+ego") <= 1.10 * l2("ego-mlp"), f"{l2('camera+ego'):.3f} vs {1.10 * l2('ego-mlp'):.3f}"),
        ("camera+ego Col < ego-mlp Col", col("camera+ego") < col("ego-mlp"), f"{col('camera+ego'):.3f} vs {col('ego-mlp'):.3f}"),
        ("camera-only L2 < const-vel L2", l2("camera-only") < l2("const-vel"), f"{l2('camera-only'):.3f} vs {l2('const-vel'):.3f}"),
        ("vehicle IoU@0.5 >= 0.30", occ.get("vehicle", {}).get("iou@0.5", 0) >= 0.30, f"{occ.get('vehicle', {}).get('iou@0.5', float('nan')):.3f}"),
        ("pedestrian IoU@0.5 > 0", occ.get("pedestrian", {}).get("iou@0.5", 0) > 0, f"{occ.get('pedestrian', {}).get('iou@0.5', float('nan')):.4f}"),
    ]
    print()
    for name, ok, detail in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}")
    if args.cost_steps:
        ks = [int(k) for k in args.history_costs.split(",")]
        cost = history_cost(data, work, args.preset, ks, args.cost_steps, "camera+ego")
        print(f"\ntraining step CPU time (1 thread, preset {args.preset}, batch from the preset, median of {args.cost_steps}):")
        for k in ks:
            print(f"  history {k}: {cost[k] * 1000:7.1f} ms  ({cost[k] / cost[ks[0]]:.2f}x history {ks[0]})")


def _cpu_name() -> str:
    try:
        return next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        return ""


def _wait(p) -> None:
    run, t0, proc = p
    rc = proc.wait()
    if rc != 0:
        raise SystemExit(f"training {run} failed (exit {rc}); see {run / 'train.log'}")
    (run / "done").write_text(f"{time.perf_counter() - t0:.1f} s\n")
    print(f"trained {run} in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
