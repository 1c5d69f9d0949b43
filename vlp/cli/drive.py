"""`cli.py drive`: closed-loop driving in the synthetic world (vlp/eval/drive.py, data/synth_world.py).

    python cli.py drive --run RUN --work WORK --dataroot DATAROOT --routes 25 --seed 0 --out DIR
    python cli.py drive --baseline expert --work WORK --dataroot DATAROOT --routes 25 --out DIR
    python cli.py drive --baseline ego-mlp --work WORK --dataroot DATAROOT --routes 25 --out DIR --non-reactive

Writes DIR/drive.json (driving score 0-100, route completion %, success rate %, infractions by
kind, the routes) and DIR/drive.routes.parquet (one row per route), prints the table and the worst
routes with their infractions; `--gif N` also writes DIR/drive.route-N.gif (BEV with the plan, the
front camera). `--routes N` is per city of the dataset (WORK's samples table); the routes come from
scene seeds no training scene has. The world must be the dataset's: each city's map expansion in
DATAROOT/maps/expansion/ must be the one the world builds.
"""
from __future__ import annotations

import argparse

from vlp.core.errors import VLPError
from vlp.eval.choices import DRIVE_PLANNERS
from vlp.core.fileio import sha256_file, write_json_atomic, write_parquet_atomic



def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--run", help="a trained run folder (its checkpoints/last.pt unless --checkpoint names another)")
    src.add_argument("--baseline", choices=DRIVE_PLANNERS,
                     help="expert: the simulator's IDM driver with privileged state; const-vel; ego-mlp / "
                          "ego-mlp-full: MLPs on the ego status (+ CAN bus and past trajectory), trained on "
                          "WORK's train split")
    p.add_argument("--checkpoint", metavar="PATH", help="a checkpoint file of the run to drive with")
    p.add_argument("--work", required=True, help="the work folder of the dataset (its tables)")
    p.add_argument("--dataroot", required=True, help="the synthetic dataroot the tables were built from")
    p.add_argument("--routes", type=int, default=10, help="routes per city (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the route draw (default 0)")
    p.add_argument("--seconds", type=float, default=20.0,
                   help="route length as seconds of the simulator's own drive (default 20; the route may take "
                        "10 s more before it times out)")
    p.add_argument("--slack-seconds", type=float, default=10.0,
                   help="seconds beyond --seconds a route may take before it times out (default 10)")
    p.add_argument("--cities", default=None, help="comma-separated locations to drive in (default: the dataset's)")
    p.add_argument("--non-reactive", action="store_true", help="the other vehicles replay the log instead of "
                                                                 "reacting to the driven ego")
    p.add_argument("--out", required=True, help="output folder (drive.json, drive.routes.parquet)")
    p.add_argument("--gif", type=int, default=None, metavar="ROUTE", help="also write a GIF of this route")
    p.add_argument("--device", default="cpu", help="torch device of the run's model (default cpu)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads of the run's model (default 1: a batch of one frame gains little from a "
                        "second thread, and on a busy machine two threads wait on each other; see docs/benchmarks.md)")
    p.add_argument("--worst", type=int, default=5, help="worst routes listed (default 5)")


def _dataset_info(work, dataroot) -> tuple[list, tuple, int]:
    """(cities, image size (W, H), JPEG quality) of the dataset, its maps checked against the world's."""
    from pathlib import Path

    import numpy as np

    from data.synth_map import build_city
    from vlp.eval.metrics import table_column
    from vlp.model.data import load_table

    samples = load_table(work, "samples")
    locs = sorted(set(table_column(samples, "location").astype(str).tolist()))
    cams = load_table(work, "cameras")
    w, h = table_column(cams, "width").astype(np.int64), table_column(cams, "height").astype(np.int64)
    if not len(w):
        raise VLPError(f"{work}: the cameras table has no rows")
    import hashlib

    for loc in locs:
        f = Path(dataroot) / "maps" / "expansion" / f"{loc}.json"
        if not f.exists():
            raise VLPError(f"{f}: no map expansion for {loc}; --dataroot must be the synthetic dataroot of --work")
        try:
            cm = build_city(loc)
        except KeyError:
            raise VLPError(f"drive: location {loc!r} (WORK samples table) is not a synthetic city") from None
        if sha256_file(f) != hashlib.sha256(cm.expansion_bytes()).hexdigest():
            raise VLPError(f"{f}: not the map the synthetic world builds for {loc} (another generator version?)")
    return locs, (int(w[0]), int(h[0])), 88


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from data.synth_world import INFRACTIONS, WorldConfig
    from vlp.eval import drive as D

    if not (args.run or args.baseline):
        raise VLPError("drive needs --run RUN or --baseline NAME")
    if args.checkpoint and not args.run:
        raise VLPError("--checkpoint goes with --run")
    if args.routes < 1:
        raise VLPError(f"--routes must be >= 1, got {args.routes}")
    if not (1.0 <= args.seconds <= 120.0):
        raise VLPError(f"--seconds must be in [1, 120], got {args.seconds}")
    if not (0.0 <= args.slack_seconds <= 600.0):
        raise VLPError(f"--slack-seconds must be in [0, 600], got {args.slack_seconds}")
    cities, size, _ = _dataset_info(args.work, args.dataroot)
    if args.cities:
        want = [c.strip() for c in args.cities.split(",") if c.strip()]
        bad = [c for c in want if c not in cities]
        if bad or not want:
            raise VLPError(f"--cities: {bad[0] if bad else '(none)'!r} is not a city of the dataset "
                           f"({', '.join(cities)})")
        cities = want
    wcfg = WorldConfig(route_s=args.seconds, slack_s=args.slack_seconds, reactive=not args.non_reactive)
    if args.run:
        import torch

        torch.set_num_threads(args.threads)
        planner = D.RunPlanner(args.run, args.device, checkpoint=args.checkpoint)
    elif args.baseline == "expert":
        planner = D.ExpertPlanner()
    elif args.baseline == "const-vel":
        planner = D.ConstVelPlanner()
    else:
        planner = D.EgoMLPPlanner(args.work, full=args.baseline == "ego-mlp-full")
    routes = D.make_routes(args.routes, args.seed, cities, wcfg)
    if args.gif is not None and not (0 <= args.gif < len(routes)):
        raise VLPError(f"--gif {args.gif}: routes are 0..{len(routes) - 1}")
    res = D.drive(planner, routes, wcfg, size, gif_route=args.gif)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = res["routes"]
    if args.gif is not None:
        D.write_gif(out / f"drive.route-{args.gif}.gif", rows[args.gif].pop("_frames"))
    table = _routes_table(rows)
    write_parquet_atomic(out / "drive.routes.parquet", table)
    summary = res["summary"]
    doc = {"planner": planner.name, "reactive": wcfg.reactive, "seed": args.seed, "routes_per_city": args.routes,
           "cities": cities, "route_seconds": args.seconds, "slack_seconds": args.slack_seconds, "image_size": list(size), "penalty": D.PENALTY,
           **summary, "per_route": rows}
    write_json_atomic(out / "drive.json", _finite(doc))
    print(_table(planner.name, wcfg, summary))
    print(_worst(rows, args.worst, INFRACTIONS))
    print(f"wrote {out / 'drive.json'} and {out / 'drive.routes.parquet'}")
    return 0


def _finite(x):
    import math

    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _routes_table(rows: list):
    import json

    import pyarrow as pa

    cols = {}
    for k in rows[0]:
        if k == "_frames":
            continue
        vals = [r[k] for r in rows]
        if k in ("events", "seed"):
            vals = [json.dumps(v) for v in vals]
        cols[k] = vals
    return pa.table(cols)


def _table(name: str, wcfg, s: dict) -> str:
    inf = s["infractions"]
    lines = [f"closed loop: {name} ({'reactive' if wcfg.reactive else 'non-reactive'} agents), {s['routes']} routes "
             f"of {wcfg.route_s:g} s, {s['km_driven']:.2f} km",
             f"{'driving score':>16} {'completion %':>13} {'success %':>10}",
             f"{s['driving_score']:16.2f} {s['route_completion']:13.2f} {s['success_rate']:10.2f}",
             "infractions (count, per km): " + ", ".join(f"{k} {v} ({s['infractions_per_km'][k]:.2f})"
                                                         for k, v in inf.items() if v) or "none",
             f"collisions not at fault (ego at rest / hit from behind; no penalty): {s['collision_not_at_fault']}",
             "ms per planning step (wall): " + ", ".join(f"{k} {v:.1f}" for k, v in s["ms_per_step"].items())
             + f" (of the model: inputs {s['inputs_ms_per_step']:.1f}); CPU: "
             + ", ".join(f"{k} {s['cpu_ms_per_step'][k]:.1f}" for k in s["ms_per_step"])]
    return "\n".join(lines)


def _worst(rows: list, n: int, kinds) -> str:
    worst = sorted(rows, key=lambda r: (r["driving_score"], r["route"]))[:n]
    out = ["worst routes:"]
    for r in worst:
        inf = ", ".join(f"{e['kind']} at {e['t']:.1f} s{(' (' + e['what'] + ')') if e['what'] else ''}"
                        for e in r["events"]) or "no infraction"
        out.append(f"  route {r['route']:3d} {r['location']:<19} DS {r['driving_score']:6.2f} "
                   f"completion {100 * r['completion']:5.1f}% ended by {r['ended_by']}: {inf}")
    return "\n".join(out)
