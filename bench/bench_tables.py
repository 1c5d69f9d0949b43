"""Benchmark: derived tables on a trainval-sized nuScenes-format dataset (tables only, no images).

    .venv/bin/python bench/bench_tables.py                      # make /tmp/vlp-trainval once, 3 runs
    .venv/bin/python bench/bench_tables.py --runs 5 --dataroot /tmp/vlp-trainval
    .venv/bin/python bench/bench_tables.py --generator simple   # the built-in bulk generator

The dataset comes from `data.synth.generate(out, scenes=850, images=False)` when the synthetic
generator is installed (`--generator synth`, the default when importable), else from a simple
built-in generator of the same size (`--generator simple`: grid-road maps, straight driving,
~35 tracked objects per keyframe). Each run builds the tables from scratch in a fresh child
process (cold Python, warm page cache) and reports its per-stage wall times and peak RSS; the
table prints medians with min/max. Target (issue 2): <= 60 s and <= 6 GiB on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {repo!r})
from data.tables import build_tables
t = time.perf_counter()
man = build_tables({root!r}, None, {work!r}, progress=False, jobs={jobs!r})
wall = time.perf_counter() - t
ru = resource.getrusage(resource.RUSAGE_SELF)
rc = resource.getrusage(resource.RUSAGE_CHILDREN)  # the agents worker process, when jobs = 2
rss = ru.ru_maxrss / 2**20  # KiB -> GiB
rss_w = rc.ru_maxrss / 2**20
print(json.dumps({{"wall": wall, "cpu": ru.ru_utime + ru.ru_stime + rc.ru_utime + rc.ru_stime,
                  "rss_gib": rss + rss_w, "rss_main": rss, "rss_worker": rss_w, "jobs": man["jobs"],
                  "timings": man["timings_s"],
                  "cpu_s": man["cpu_s"],
                  "rows": {{k: v["rows"] for k, v in man["tables"].items()}}}}))
"""


# -- a simple bulk generator (used when data.synth is not available) -------------------------

def simple_generate(out: Path, scenes: int = 850, objects: int = 35, frames: int = 40, seed: int = 0) -> None:
    """A trainval-sized, valid nuScenes-format dataset: grid-road maps and straight driving."""
    import math

    import numpy as np
    import orjson

    rng = np.random.default_rng(seed)
    version = "v1.0-trainval"
    vdir = out / version
    vdir.mkdir(parents=True, exist_ok=True)
    cams = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
    sensor = [{"token": f"sensor-{c}", "channel": c, "modality": "camera" if c != "LIDAR_TOP" else "lidar"}
              for c in ("LIDAR_TOP",) + cams]
    cs = [{"token": f"cs-{c}", "sensor_token": f"sensor-{c}", "translation": [1.0, 0.0, 1.5],
           "rotation": [0.5, -0.5, 0.5, -0.5] if c != "LIDAR_TOP" else [1.0, 0.0, 0.0, 0.0],
           "camera_intrinsic": [[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]] if c != "LIDAR_TOP" else []}
          for c in ("LIDAR_TOP",) + cams]
    cats = ["vehicle.car"] * 6 + ["human.pedestrian.adult"] * 2 + ["vehicle.truck", "movable_object.barrier",
                                                                   "vehicle.bus.rigid", "animal"]
    category = [{"token": f"cat-{c}", "name": c, "description": ""} for c in sorted(set(cats))]
    visibility = [{"token": str(i), "level": lv, "description": ""}
                  for i, lv in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), 1)]
    attribute = [{"token": "attr-moving", "name": "vehicle.moving", "description": ""}]
    locs = ("boston-seaport", "singapore-onenorth")
    log, scene, sample, sd, ego, inst, ann = [], [], [], [], [], [], []
    block = 100.0
    for si in range(scenes):
        loc = locs[si % 2]
        lt = f"log-{si:04d}"
        log.append({"token": lt, "logfile": lt, "vehicle": "n015", "date_captured": "2018-07-24", "location": loc})
        st = f"scene-{si:04d}"
        row = int(rng.integers(1, 18))
        x0 = float(rng.uniform(100, 1500))
        y0 = row * block - 1.75
        speed = float(rng.uniform(3, 12))
        stoks = [f"s-{si:04d}-{k:02d}" for k in range(frames)]
        t0 = 1_530_000_000_000_000 + si * 30_000_000
        for k, tok in enumerate(stoks):
            ts = t0 + k * 500_000
            sample.append({"token": tok, "timestamp": ts, "scene_token": st, "prev": stoks[k - 1] if k else "",
                           "next": stoks[k + 1] if k + 1 < frames else ""})
            ex = x0 + speed * 0.5 * k
            for c in ("LIDAR_TOP",) + cams:
                et = f"e-{tok}-{c}"
                ego.append({"token": et, "timestamp": ts, "translation": [ex, y0, 0.0],
                            "rotation": [1.0, 0.0, 0.0, 0.0]})
                sd.append({"token": f"sd-{tok}-{c}", "sample_token": tok, "ego_pose_token": et,
                           "calibrated_sensor_token": f"cs-{c}", "timestamp": ts, "fileformat": "jpg",
                           "is_key_frame": True, "height": 900 if c != "LIDAR_TOP" else 0,
                           "width": 1600 if c != "LIDAR_TOP" else 0,
                           "filename": f"samples/{c}/{tok}.jpg", "prev": "", "next": ""})
        scene.append({"token": st, "name": st, "description": "", "log_token": lt, "nbr_samples": frames,
                      "first_sample_token": stoks[0], "last_sample_token": stoks[-1]})
        for oi in range(objects):
            it = f"i-{si:04d}-{oi:02d}"
            a = int(rng.integers(0, frames // 4)) if oi % 5 == 0 else 0
            b = frames - int(rng.integers(0, frames // 4)) if oi % 7 == 0 else frames
            cat = cats[oi % len(cats)]
            ox, oy = x0 + float(rng.uniform(-40, 120)), y0 + float(rng.uniform(-20, 20))
            vx, vy = float(rng.uniform(-8, 8)), float(rng.uniform(-1, 1))
            yaw = math.atan2(vy, vx)
            q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
            toks = [f"a-{it}-{k:02d}" for k in range(a, b)]
            inst.append({"token": it, "category_token": f"cat-{cat}", "nbr_annotations": len(toks),
                         "first_annotation_token": toks[0], "last_annotation_token": toks[-1]})
            for j, k in enumerate(range(a, b)):
                ann.append({"token": toks[j], "sample_token": stoks[k], "instance_token": it,
                            "visibility_token": "4", "attribute_tokens": ["attr-moving"],
                            "translation": [ox + vx * 0.5 * k, oy + vy * 0.5 * k, 0.8],
                            "size": [1.9, 4.5, 1.6], "rotation": q,
                            "prev": toks[j - 1] if j else "", "next": toks[j + 1] if j + 1 < len(toks) else "",
                            "num_lidar_pts": int(rng.integers(0, 200)), "num_radar_pts": 0})
    tables = {"attribute": attribute, "calibrated_sensor": cs, "category": category, "ego_pose": ego,
              "instance": inst, "log": log, "map": [{"token": "m0", "filename": "maps/m0.png", "category":
                                                     "semantic_prior", "log_tokens": [r["token"] for r in log]}],
              "sample": sample, "sample_annotation": ann, "sample_data": sd, "scene": scene, "sensor": sensor,
              "visibility": visibility}
    for name, recs in tables.items():
        (vdir / f"{name}.json").write_bytes(orjson.dumps(recs, option=orjson.OPT_INDENT_2))
    (vdir / "vlp_splits.json").write_text(json.dumps({"train": [s["name"] for s in scene[: scenes * 700 // 850]],
                                                     "val": [s["name"] for s in scene[scenes * 700 // 850:]]}))
    exp = out / "maps" / "expansion"
    exp.mkdir(parents=True, exist_ok=True)
    for loc in locs:
        (exp / f"{loc}.json").write_bytes(orjson.dumps(_grid_map(20, block)))


def _grid_map(n: int, block: float) -> dict:
    """n x n grid of 14 m wide roads `block` m apart: road segments per strip, dividers, crossings."""
    nodes, lines, polys = [], [], []
    segs, dividers, crossings = [], [], []

    def node(x, y):
        nodes.append({"token": f"n{len(nodes)}", "x": x, "y": y})
        return nodes[-1]["token"]

    def poly(xy):
        polys.append({"token": f"p{len(polys)}", "exterior_node_tokens": [node(x, y) for x, y in xy], "holes": []})
        return polys[-1]["token"]

    L = n * block
    for i in range(n):
        c = i * block
        segs.append({"token": f"rs-h{i}", "polygon_token": poly([(0, c - 7), (L, c - 7), (L, c + 7), (0, c + 7)])})
        segs.append({"token": f"rs-v{i}", "polygon_token": poly([(c - 7, 0), (c + 7, 0), (c + 7, L), (c - 7, L)])})
        for j in range(n):
            lines.append({"token": f"l-h{i}-{j}", "node_tokens": [node(j * block + 7 * (j > 0), c),
                                                                   node((j + 1) * block - 7, c)]})
            dividers.append({"token": f"ld-h{i}-{j}", "line_token": lines[-1]["token"]})
            lines.append({"token": f"l-v{i}-{j}", "node_tokens": [node(c, j * block + 7 * (j > 0)),
                                                                   node(c, (j + 1) * block - 7)]})
            dividers.append({"token": f"ld-v{i}-{j}", "line_token": lines[-1]["token"]})
            x = j * block
            crossings.append({"token": f"pc-{i}-{j}", "polygon_token": poly([(x + 8, c - 7), (x + 12, c - 7),
                                                                            (x + 12, c + 7), (x + 8, c + 7)])})
    return {"version": "1.3", "node": nodes, "line": lines, "polygon": polys, "road_segment": segs, "lane": [],
            "road_divider": [], "lane_divider": dividers, "ped_crossing": crossings, "drivable_area": []}


def make_dataset(out: Path, generator: str, scenes: int) -> None:
    t = time.perf_counter()
    if generator == "synth":
        from data.synth import generate

        generate(out, scenes=scenes, seed=0, images=False, version="v1.0-trainval")
    else:
        simple_generate(out, scenes=scenes)
    print(f"generated {out} ({generator}, {scenes} scenes) in {time.perf_counter() - t:.1f} s", file=sys.stderr)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", default="/tmp/vlp-trainval", help="dataset to build from (made when absent)")
    ap.add_argument("--generator", choices=("synth", "simple"), default=None,
                    help="how to make the dataset when absent (default: synth when importable)")
    ap.add_argument("--scenes", type=int, default=850)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=None, help="build_tables jobs (default: its auto choice)")
    args = ap.parse_args()
    import numpy as np

    root = Path(args.dataroot)
    if not root.is_dir():
        gen = args.generator
        if gen is None:
            try:
                import data.synth  # noqa: F401
                gen = "synth"
            except ImportError:
                gen = "simple"
        make_dataset(root, gen, args.scenes)
    from data.nuscenes import resolve_version

    version = resolve_version(root, None)
    size = sum(p.stat().st_size for p in (root / version).glob("*.json")) / 2**20
    size += sum(p.stat().st_size for p in (root / "maps" / "expansion").glob("*.json")) / 2**20
    runs = []
    load_before = os.getloadavg()
    for r in range(args.runs):
        work = Path(tempfile.mkdtemp(prefix="vlp-bench-tables-"))
        try:
            code = CHILD.format(repo=str(REPO), root=str(root), work=str(work), jobs=args.jobs)
            p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
            if p.returncode != 0:
                print(p.stderr, file=sys.stderr)
                return 1
            runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
            print(f"run {r + 1}/{args.runs}: {runs[-1]['wall']:.1f} s, peak RSS {runs[-1]['rss_gib']:.2f} GiB, "
                  f"load avg {os.getloadavg()[0]:.2f}", file=sys.stderr)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    load_after = os.getloadavg()
    rows = runs[0]["rows"]
    print(f"\ndataset {root} ({version}): {size:.0f} MiB of JSON; rows: "
          + ", ".join(f"{k} {v:,}" for k, v in rows.items()))
    print(f"cores: {os.cpu_count()}, load avg (1 min) before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    stages = list(dict.fromkeys(k for r in runs for k in r["timings"]))
    print("\nwall = elapsed seconds; cpu = CPU seconds of the stage's process (all threads), which a loaded "
          "machine inflates less; 'worker:' stages run in the agents process, in parallel with the main one")
    print(f"{'stage':<16}{'wall med':>10}{'min':>8}{'max':>8}{'share':>7}{'cpu med':>10}{'min':>8}{'max':>8}")
    tot = float(np.median([r["wall"] for r in runs]))
    for s in stages:
        v = [r["timings"].get(s, 0.0) for r in runs]
        c = [r["cpu_s"].get(s, 0.0) for r in runs]
        print(f"{s:<16}{np.median(v):>10.2f}{min(v):>8.2f}{max(v):>8.2f}{np.median(v) / tot:>7.0%}"
              f"{np.median(c):>10.2f}{min(c):>8.2f}{max(c):>8.2f}")
    w = [r["wall"] for r in runs]
    c = [r["cpu"] for r in runs]
    m = [r["rss_gib"] for r in runs]
    print(f"{'total':<16}{np.median(w):>10.2f}{min(w):>8.2f}{max(w):>8.2f}{'':>7}"
          f"{np.median(c):>10.2f}{min(c):>8.2f}{max(c):>8.2f}")
    print(f"{'peak RSS GiB':<16}{np.median(m):>10.2f}{min(m):>8.2f}{max(m):>8.2f}   (main + worker peaks summed: "
          f"main {np.median([r['rss_main'] for r in runs]):.2f}, worker {np.median([r['rss_worker'] for r in runs]):.2f};"
          f" jobs {runs[0]['jobs']})")
    ok = np.median(w) <= 60 and max(m) <= 6
    print(f"\ntarget <= 60 s and <= 6 GiB: {'met' if ok else 'NOT met'} "
          f"(median {np.median(w):.1f} s = {np.median(w) / 60:.2f}x of budget, peak {max(m):.2f} GiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
