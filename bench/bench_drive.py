"""Benchmark of closed-loop driving (`cli.py drive`, vlp/eval/drive.py) in one run.

    python bench/bench_drive.py [--routes-per-city 25] [--seconds 20] [--camera-routes 50] [--run RUN]

Draws 2 x `--routes-per-city` routes (50 by default) of `--seconds` and drives them with the
rule-based expert (privileged), const-vel, ego-mlp and ego-mlp-full (trained on a small synthetic
dataset's train split), then the camera planner (`--run`, else a `tiny` run trained here for a
few steps on that dataset: its score means nothing, its timing is the figure) on the first
`--camera-routes` routes. Prints each planner's driving score, route completion, success rate and
infractions, the camera planner's time per planning step split into render / model (inputs +
forward) / sim, the wall time extrapolated to all routes, and the determinism check (the expert
and const-vel on 4 routes twice: the same driving scores to the last digit). The dataset images
are 400x225 (synth's default), so the render time is the dataset's.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(l.split(":", 1)[1].strip() for l in out.splitlines() if l.startswith("Model name"))
    except Exception:  # noqa: BLE001
        return "unknown CPU"


def tiny_run(tmp: Path, steps: int) -> tuple[Path, Path, Path]:
    """(dataroot, work, run): 8 synthetic scenes at 400x225, their tables, a tiny camera run."""
    from data.synth import generate
    from data.tables import build_tables
    from vlp.model import config as C
    from vlp.train.train import train

    root, work, run = tmp / "root", tmp / "work", tmp / "run"
    generate(root, scenes=8, seed=0, image_size=(400, 225), progress=False, lidar=False)
    build_tables(root, None, work, progress=False)
    cfg = C.build("tiny", {"data": {"dataroot": str(root), "work": str(work)}, "vlp": {"mode": "none"},
                           "train": {"epochs": 1, "max_steps": steps}})
    train(cfg, run, progress=False)
    return root, work, run


def line(name: str, s: dict) -> str:
    inf = ", ".join(f"{k} {v}" for k, v in s["infractions"].items() if v) or "none"
    return (f"{name:<14}{s['routes']:>7}{s['driving_score']:>9.2f}{s['route_completion']:>12.2f}"
            f"{s['success_rate']:>10.2f}{s['wall_s']:>9.1f}  {inf}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes-per-city", type=int, default=25)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--camera-routes", type=int, default=None, help="routes the camera planner drives (default all)")
    ap.add_argument("--run", default=None, help="a trained camera run (default: train a tiny one here)")
    ap.add_argument("--work", default=None, help="WORK of --run's dataset (for the ego MLPs)")
    ap.add_argument("--train-steps", type=int, default=20, help="steps of the tiny run (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--non-reactive", action="store_true")
    a = ap.parse_args()

    import torch

    from data.synth_world import WorldConfig
    from vlp.eval import drive as D

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start "
          f"(the machine is shared with other jobs: timings are upper bounds)")
    tmp = tempfile.TemporaryDirectory(prefix="bench_drive_")
    t0 = time.perf_counter()
    if a.run:
        if not a.work:
            raise SystemExit("--run needs --work")
        run, work = Path(a.run), Path(a.work)
    else:
        _, work, run = tiny_run(Path(tmp.name), a.train_steps)
        print(f"tiny run: 8 scenes at 400x225, {a.train_steps} steps, {time.perf_counter() - t0:.0f} s")
    wcfg = WorldConfig(route_s=a.seconds, reactive=not a.non_reactive)
    t1 = time.perf_counter()
    routes = D.make_routes(a.routes_per_city, a.seed, D.CITIES, wcfg)
    info = [r.info for r in routes]
    print(f"{len(routes)} routes of {a.seconds:g} s drawn in {time.perf_counter() - t1:.1f} s: "
          f"mean length {sum(i['length_m'] for i in info) / len(info):.0f} m, "
          f"lights {sum(i['lights'] for i in info)}, with a lead {sum(i['lead'] for i in info)}, "
          f"with a busy crossing {sum(i['busy_crossings'] > 0 for i in info)}, "
          f"where the expert's log stops {sum(i['log_stops'] for i in info)}")
    print(f"\n{'planner':<14}{'routes':>7}{'DS':>9}{'RC %':>12}{'success %':>10}{'wall s':>9}  infractions")
    results = {}
    for name, make in (("expert", D.ExpertPlanner), ("const-vel", D.ConstVelPlanner),
                       ("ego-mlp", lambda: D.EgoMLPPlanner(work)), ("ego-mlp-full", lambda: D.EgoMLPPlanner(work, full=True))):
        res = D.drive(make(), routes, wcfg, (400, 225), progress=False)
        results[name] = res
        print(line(name, res["summary"]), flush=True)
    n_cam = len(routes) if a.camera_routes is None else min(a.camera_routes, len(routes))
    cam_routes = routes[::max(1, len(routes) // n_cam)][:n_cam]  # both cities
    pl = D.RunPlanner(run)
    res = D.drive(pl, cam_routes, wcfg, (400, 225), progress=True)
    s = res["summary"]
    print(line("camera (tiny)", s))
    ms = s["ms_per_step"]
    per_step = sum(ms.values()) / 1000.0
    full_steps = len(routes) * (a.seconds / 0.5)
    print(f"\ncamera planner, per planning step (ms): render {ms['render']:.0f} (6 cameras at 400x225), "
          f"model {ms['model']:.0f} (inputs + forward), sim {ms['sim']:.0f}; {s['steps']} steps in {s['wall_s']:.0f} s")
    print(f"extrapolated to {len(routes)} routes x {a.seconds:g} s ({full_steps:.0f} steps, every route driven to its "
          f"end): {full_steps * per_step / 60:.1f} min (goal <= 15 min on 2 cores)"
          + ("" if n_cam == len(routes) else f"; measured on {n_cam} routes"))
    # determinism
    few = routes[:2] + routes[-2:]
    same = True
    for name, make in (("expert", D.ExpertPlanner), ("const-vel", D.ConstVelPlanner)):
        a1 = [repr(r["driving_score"]) for r in D.drive(make(), few, wcfg, progress=False)["routes"]]
        a2 = [repr(r["driving_score"]) for r in D.drive(make(), few, wcfg, progress=False)["routes"]]
        same &= a1 == a2
    print(f"determinism: expert and const-vel on 4 routes twice: {'identical' if same else 'DIFFERENT'} driving scores")
    worst = sorted(results["expert"]["routes"], key=lambda r: r["driving_score"])[:5]
    print("the expert's worst routes:")
    for r in worst:
        ev = ", ".join(f"{e['kind']} {e['what']} at {e['t']:.1f} s" for e in r["events"]) or "none"
        print(f"  route {r['route']} {r['location']}: DS {r['driving_score']:.1f}, {r['ended_by']}: {ev}")
    print(f"total {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
