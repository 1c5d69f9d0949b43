"""Benchmark of closed-loop driving (`cli.py drive`, vlp/eval/drive.py) in one run.

    python bench/bench_drive.py [--routes-per-city 25] [--seconds 20] [--camera-routes 50]
        [--run LABEL=RUN ... --work WORK] [--threads 1[,2]] [--plain-too]

Draws 2 x `--routes-per-city` routes (50 by default) of `--seconds` and drives them with the
rule-based expert (privileged), const-vel, ego-mlp and ego-mlp-full (trained on `--work`'s train
split, else on a small synthetic dataset's), then each camera planner (`--run LABEL=RUN`,
repeatable: e.g. camera+ego, camera-only and blind twin runs of one dataset; else a `tiny` run
trained here for a few steps on that dataset: its score means nothing, its timing is the figure)
on the same `--camera-routes` routes (spread over both cities), one row each. Prints each
planner's driving score, route completion, success rate and infractions; for each camera row its
time per planning step split into render / inputs (sample + JPEG round trip) / model (batch +
forward) / sim, wall and process CPU time, and the time extrapolated to all routes; then the
determinism check (the expert and const-vel on 4 routes twice: the same driving scores to the last
digit). `--threads 1,2` drives each camera run once per torch thread count; `--plain-too` also
without the planner's reuse of history frames (RunPlanner(reuse=False): every frame through the
cameras each step), for the side-by-side. The dataset images are 400x225 (synth's default), so the
render time is the dataset's.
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
    ap.add_argument("--run", action="append", default=[], metavar="LABEL=RUN",
                    help="a trained camera run and its row's label (repeatable; a bare RUN is labelled 'camera'; "
                         "default: train a tiny one here)")
    ap.add_argument("--work", default=None, help="WORK of the runs' dataset (for the ego MLPs)")
    ap.add_argument("--threads", default="1", help="torch threads of the camera planners, a comma list (default 1)")
    ap.add_argument("--plain-too", action="store_true", help="also drive each camera run without history reuse")
    ap.add_argument("--train-steps", type=int, default=20, help="steps of the tiny run (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--non-reactive", action="store_true")
    a = ap.parse_args()

    import torch

    from data.synth_world import WorldConfig
    from vlp.eval import drive as D

    runs = [(r.split("=", 1) if "=" in r else ("camera", r)) for r in a.run]
    threads = [int(t) for t in a.threads.split(",")]
    torch.set_num_threads(threads[0])
    print(f"CPU: {cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start "
          f"(the machine is shared with other jobs: timings are upper bounds)")
    tmp = tempfile.TemporaryDirectory(prefix="bench_drive_")
    t0 = time.perf_counter()
    if runs:
        if not a.work:
            raise SystemExit("--run needs --work")
        work = Path(a.work)
    else:
        _, work, run = tiny_run(Path(tmp.name), a.train_steps)
        runs = [("camera (tiny)", run)]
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
    full_steps = len(routes) * (a.seconds / 0.5)
    split = []
    print(f"\n{'camera planner':<34}{'routes':>7}{'DS':>9}{'RC %':>12}{'success %':>10}{'wall s':>9}  infractions")
    for label, run in runs:
        for th in threads:
            for reuse in ((True, False) if a.plain_too else (True,)):
                torch.set_num_threads(th)
                name = label + (f", {th} threads" if len(threads) > 1 else "") + ("" if reuse else ", plain")
                res = D.drive(D.RunPlanner(run, reuse=reuse), cam_routes, wcfg, (400, 225), progress=False)
                print(line(name.ljust(34), res["summary"]), flush=True)
                split.append((name, res["summary"]))
    torch.set_num_threads(threads[0])
    print(f"\ncamera planners, ms per planning step on {n_cam} routes (6 cameras at 400x225), wall / process CPU "
          f"(all threads); render 0 = a blind twin (no pixel read, no camera rendered)")
    print(f"{'camera planner':<34}{'steps':>6}{'render':>13}{'inputs':>13}{'model':>13}{'sim':>13}{'total':>13}"
          f"{f'{len(routes)} routes, min':>17}")
    for name, s in split:
        ms, cpu = s["ms_per_step"], s["cpu_ms_per_step"]
        inp, cinp = s["inputs_ms_per_step"], cpu["inputs"]
        parts = [(ms["render"], cpu["render"]), (inp, cinp), (ms["model"] - inp, cpu["model"] - cinp), (ms["sim"], cpu["sim"])]
        tot = (sum(ms.values()), sum(cpu[k] for k in ("render", "model", "sim")))
        cells = "".join(f"{w:>7.0f} /{c:>4.0f}" for w, c in parts + [tot])
        print(f"{name[:34]:<34}{s['steps']:>6}{cells}{full_steps * tot[0] / 60000:>10.1f} /{full_steps * tot[1] / 60000:>5.1f}")
    print(f"(the last column: {len(routes)} routes x {a.seconds:g} s = {full_steps:.0f} steps, every route driven to "
          f"its end, at the wall / CPU time per step measured here; goal <= 15 min on 2 cores)")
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
