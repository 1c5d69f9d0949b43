"""Benchmark: rendering + writing ALP/SLP prompts for ~1M annotations, and the no-op rerun.

    nice .venv/bin/python bench/bench_prompts.py [--agents 1000000] [--repeats 3] [--check 20000]

Builds synthetic derived tables of that size in a temp WORK (nuScenes-like mix: ~30 agents and
20 map elements per sample, 40% static agents, partial futures, speeds by class; not timed),
then times `build_prompts` (load tables, render all 5 variants of every kind, hash, write
prompts.parquet + manifest) and a rerun with unchanged inputs (must be a no-op, < 2 s).
Prints the timings (median of --repeats), the CLIP token length per kind and variant (max / p99,
counted exactly; --check texts per kind re-counted with the real CLIP BPE tokenizer) and the
share of distinct texts. Targets (issue 3): build <= 30 s on 2 cores, no-op < 2 s.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LABELS = ["car", "pedestrian", "barrier", "traffic_cone", "truck", "bus", "trailer", "construction_vehicle",
          "motorcycle", "bicycle"]
LABEL_P = [0.45, 0.2, 0.12, 0.08, 0.07, 0.02, 0.02, 0.01, 0.015, 0.015]
SIZE = {"car": (4.6, 1.9, 1.7), "pedestrian": (0.7, 0.7, 1.8), "barrier": (2.5, 0.5, 1.0),
        "traffic_cone": (0.4, 0.4, 1.0), "truck": (7.0, 2.5, 3.0), "bus": (11.0, 2.9, 3.5),
        "trailer": (10.0, 2.6, 3.8), "construction_vehicle": (6.5, 2.8, 3.2), "motorcycle": (2.1, 0.8, 1.5),
        "bicycle": (1.7, 0.6, 1.3)}
SPEED = {"car": 8.0, "pedestrian": 1.3, "barrier": 0.0, "traffic_cone": 0.0, "truck": 7.0, "bus": 7.0,
         "trailer": 6.0, "construction_vehicle": 3.0, "motorcycle": 8.0, "bicycle": 4.0}


def _fsl(values: np.ndarray, *shape):
    import pyarrow as pa

    arr = pa.array(np.ascontiguousarray(values).reshape(-1))
    for n in reversed(shape):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def make_tables(work: Path, n_agents: int, per_sample: int = 30, lanes_per_sample: int = 20, seed: int = 0):
    """Synthetic samples / agents / lanes / cameras tables with the contract's columns."""
    import pyarrow as pa
    from vlp.core.fileio import read_parquet, write_parquet

    rng = np.random.default_rng(seed)
    n_s = max(1, n_agents // per_sample)
    d = work / "tables"
    d.mkdir(parents=True, exist_ok=True)
    stok = np.char.add("s", np.arange(n_s).astype(str)).astype(object)
    scene = (np.arange(n_s) // 40)
    city = np.where(scene % 2 == 0, "boston", "singapore").astype(object)
    v = np.abs(rng.normal(6, 4, n_s))
    yawrate = rng.normal(0, 0.08, n_s)
    t = np.arange(1, 7) * 0.5
    ego = np.stack([v[:, None] * t, 0.5 * v[:, None] * yawrate[:, None] * t ** 2], -1).astype(np.float32)
    ego_mask = np.ones((n_s, 6), bool)
    ego_mask[rng.random(n_s) < 0.03, 3:] = False
    last_y = ego[:, -1, 1]
    cmd = np.where(last_y >= 2, "left", np.where(last_y <= -2, "right", "straight")).astype(object)
    status = np.zeros((n_s, 6), np.float32)
    status[:, 0] = status[:, 5] = v
    samples = pa.table({
        "sample_token": pa.array(stok, pa.string()), "scene_token": pa.array(np.char.add("sc", scene.astype(str))),
        "scene_name": pa.array(np.char.add("scene-", scene.astype(str))),
        "location": pa.array(np.where(city == "boston", "boston-seaport", "singapore-onenorth")),
        "city": pa.array(city, pa.string()), "split": pa.array(np.where(scene % 7 == 0, "val", "train")),
        "timestamp": pa.array(np.arange(n_s, dtype=np.int64) * 500_000),
        "frame_idx": pa.array((np.arange(n_s) % 40).astype(np.int32)),
        "ego_translation": _fsl(np.zeros((n_s, 3)), 3), "ego_rotation": _fsl(np.tile([1.0, 0, 0, 0], (n_s, 1)), 4),
        "ego_fut_traj": _fsl(ego, 6, 2), "ego_fut_mask": _fsl(ego_mask, 6), "command": pa.array(cmd, pa.string()),
        "command_id": pa.array(np.where(cmd == "right", 0, np.where(cmd == "left", 1, 2)).astype(np.int32)),
        "fut_valid": pa.array(ego_mask.all(1)), "ego_status": _fsl(status, 6),
        "prev_sample_token": pa.array([""] * n_s), "next_sample_token": pa.array([""] * n_s),
    })
    n = n_agents
    lab = rng.choice(len(LABELS), n, p=LABEL_P)
    labels = np.array(LABELS, dtype=object)[lab]
    size = np.array([SIZE[l] for l in LABELS])[lab] * rng.uniform(0.85, 1.15, (n, 3))
    x, y = rng.uniform(-32, 32, n), rng.uniform(-16, 16, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    speed = np.array([SPEED[l] for l in LABELS])[lab] * np.abs(rng.normal(1, 0.5, n)) * (rng.random(n) > 0.4)
    vel = speed[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    fut = (np.stack([x, y], -1)[:, None, :] + t[None, :, None] * vel[:, None, :]).astype(np.float32)
    fmask = np.ones((n, 6), bool)
    ends = rng.random(n) < 0.15
    fmask[ends] = np.arange(6)[None, :] < rng.integers(0, 6, ends.sum())[:, None]
    from vlp.core.contracts import AGENT_X_RANGE_M, AGENT_Y_RANGE_M, in_box

    in_range = in_box(x, y, AGENT_X_RANGE_M, AGENT_Y_RANGE_M)
    labels[rng.random(n) < 0.01] = ""  # no detection class
    f32 = lambda a: pa.array(np.asarray(a, np.float32))
    agents = pa.table({
        "token": pa.array(np.char.add("a", np.arange(n).astype(str))), "sample_token": pa.array(stok[np.arange(n) % n_s], pa.string()),
        "instance_token": pa.array(np.char.add("i", np.arange(n).astype(str))), "category": pa.array(labels, pa.string()),
        "label": pa.array(labels, pa.string()), "x": f32(x), "y": f32(y), "z": f32(np.zeros(n)),
        "l": f32(size[:, 0]), "w": f32(size[:, 1]), "h": f32(size[:, 2]), "yaw": f32(yaw),
        "vx": f32(vel[:, 0]), "vy": f32(vel[:, 1]), "num_lidar_pts": pa.array(np.full(n, 10, np.int32)),
        "num_radar_pts": pa.array(np.zeros(n, np.int32)), "visibility": pa.array(["4"] * n),
        "fut_traj": _fsl(fut, 6, 2), "fut_yaw": _fsl(np.repeat(yaw[:, None], 6, 1).astype(np.float32), 6),
        "fut_mask": _fsl(fmask, 6), "in_range": pa.array(in_range),
    })
    m = n_s * lanes_per_sample
    k = rng.integers(2, 9, m)
    offs = np.concatenate([[0], np.cumsum(k)]).astype(np.int32)
    start = np.stack([rng.uniform(-30, 30, m), rng.uniform(-15, 15, m)], -1)
    step = rng.normal(0, 5, (m, 2))
    idx = np.arange(offs[-1]) - np.repeat(offs[:-1], k)
    pts = (np.repeat(start, k, 0) + idx[:, None] * np.repeat(step, k, 0)).clip([-30, -15], [30, 15]).astype(np.float32)
    kinds = np.array(["lane_divider", "road_divider", "ped_crossing", "boundary"], dtype=object)[rng.integers(0, 4, m)]
    ls = stok[np.arange(m) % n_s]
    et = np.char.add("e", np.arange(m).astype(str)).astype(object)
    lanes = pa.table({
        "token": pa.array(ls + "/" + et, pa.string()), "sample_token": pa.array(ls, pa.string()),
        "element_token": pa.array(et, pa.string()), "kind": pa.array(kinds, pa.string()),
        "points": pa.ListArray.from_arrays(pa.array(offs), _fsl(pts, 2)),
    })
    cams = pa.table({"sample_token": pa.array([], pa.string()), "channel": pa.array([], pa.string())})
    for name, tab in (("samples", samples), ("agents", agents), ("lanes", lanes), ("cameras", cams)):
        write_parquet(d / f"{name}.parquet", tab)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from artifacts import commit_tables  # a manifest with the sha256 every reader checks

    commit_tables(work, bench=True, agents=n, seed=seed)
    from vlp.core.contracts import gets_prompt

    return {"samples": n_s, "agents": n, "in_range_labelled": int(gets_prompt(labels, in_range).sum()), "lanes": m}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, default=1_000_000, help="annotations (agents rows)")
    ap.add_argument("--lanes-per-sample", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3, help="timed builds (median reported)")
    ap.add_argument("--check", type=int, default=20000, help="texts per kind re-counted with the real CLIP BPE")
    ap.add_argument("--work", default=None, help="work folder (default: a temp folder, removed after)")
    args = ap.parse_args(argv)

    from vlp.core.fileio import read_parquet, write_parquet

    from pipeline import prompts as P

    work = Path(args.work or tempfile.mkdtemp(prefix="vlp-bench-prompts-"))
    try:
        t0 = time.perf_counter()
        sizes = make_tables(work, args.agents, lanes_per_sample=args.lanes_per_sample)
        print(f"synthetic tables: {sizes} ({time.perf_counter() - t0:.1f} s, not timed); "
              f"cpus: {os.cpu_count()}", flush=True)
        cfg = P.PromptConfig()
        builds, noops, cpus = [], [], []
        man = None
        for r in range(args.repeats):
            (work / "prompts" / "manifest.json").unlink(missing_ok=True)  # force a rebuild
            t, c = time.perf_counter(), time.process_time()
            man = P.build_prompts(work, P.PromptConfig(), progress=False, log=lambda *a: None)
            builds.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
            assert not man["noop"]
            t = time.perf_counter()
            again = P.build_prompts(work, P.PromptConfig(), progress=False, log=lambda *a: None)
            noops.append(time.perf_counter() - t)
            assert again["noop"]
        rows = man["rows"]
        size_mb = (work / "prompts" / "prompts.parquet").stat().st_size / 1e6
        b, nb, cb = statistics.median(builds), statistics.median(noops), statistics.median(cpus)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print()
        print(f"{'step':<34} {'median s':>9} {'runs':>20} {'cpu s':>7} {'target':>7} {'rows/s':>10}")
        print(f"{'build (load+render+hash+write)':<34} {b:9.2f} {' '.join(f'{x:.2f}' for x in builds):>20} "
              f"{cb:7.1f} {'<= 30':>7} {rows / b:10,.0f}")
        print(f"{'rerun, unchanged inputs (no-op)':<34} {nb:9.3f} {' '.join(f'{x:.3f}' for x in noops):>20} "
              f"{'':>7} {'< 2':>7} {'':>10}")
        print(f"(cpu s: this process's CPU time, all threads; load average at the end {load:.1f} "
              f"on {os.cpu_count()} cores: wall times above it ~{os.cpu_count()} are inflated by other work)")
        print(f"prompts.parquet: {rows:,} rows ({sizes['in_range_labelled']:,} fg annotations x 5 variants + "
              f"ego + lanes), {size_mb:.0f} MB")
        print()
        print(P.format_stats(man["stats"]))

        # re-count a sample of the full-variant texts with the real CLIP tokenizer
        if args.check:
            from pipeline.tokenizers import load_clip_tokenizer

            tok = load_clip_tokenizer()
            t = read_parquet(work / "prompts" / "prompts.parquet", columns=["paradigm", "kind", "variant", "text",
                                                                               "clip_tokens"],
                              filters=[("variant", "=", "full")])
            print()
            print(f"{'kind (full)':<10} {'checked':>8} {'max real':>9} {'p99 real':>9} {'est == real':>12}")
            rng = np.random.default_rng(1)
            par, kind = t.column("paradigm").to_numpy(zero_copy_only=False), t.column("kind").to_numpy(zero_copy_only=False)
            for pk in P.KINDS:
                idx = np.flatnonzero((par == pk[0]) & (kind == pk[1]))
                idx = rng.choice(idx, min(args.check, len(idx)), replace=False) if len(idx) else idx
                sub = t.take(idx)
                texts = sub.column("text").to_pylist()
                _, real, _ = tok.encode_batch(texts)
                real = np.array(real)
                est = sub.column("clip_tokens").to_numpy()
                print(f"{pk[0] + '/' + pk[1]:<10} {len(idx):8,} {real.max() if len(real) else 0:9} "
                      f"{int(np.percentile(real, 99, method='higher')) if len(real) else 0:9} "
                      f"{'yes' if np.array_equal(est, real) else 'NO':>12}")
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
