"""Benchmark the control "LMs" against a real LM (not a test; prints a table).

    nice .venv/bin/python bench/bench_controls.py                  # 1,000,000 distinct texts
    nice .venv/bin/python bench/bench_controls.py --n 100000 --lm-sample 300

Writes a synthetic WORK into a temp folder: tables (samples / agents / lanes with the contract's
columns; 20 prompts per sample: alp/ego, slp/ego, 16 alp/fg, 2 alp/lane) and prompts.parquet
with `--n` distinct texts, then times, side by side in one run:
- `cli.py embed --lm random` and `--lm fields` end to end (read prompts, make the vectors, write
  and commit the float16 shards), in-process, no LM loaded (the script checks that `torch` and
  `transformers` are still not imported after both);
- the vector generation alone (`random_vectors`, `fields_table`);
- `minilm` (the bundled LM, bf16, batched as `cli.py embed` does) on `--lm-sample` realistic
  prompt texts, and its rate extrapolated to `--n` texts.
Each row shows wall time and the process's CPU time (all threads): on a shared machine the CPU
time is the steadier of the two.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
LABELS = ("car", "pedestrian", "truck", "barrier", "bus", "bicycle", "traffic_cone", "trailer", "motorcycle",
          "construction_vehicle")
LANE_KINDS = ("lane_divider", "road_divider", "ped_crossing", "boundary")


def synthesise(work: Path, n: int, seed: int = 0) -> None:
    import pyarrow as pa

    from data.io import write_parquet_atomic

    rng = np.random.default_rng(seed)
    n_s = max(1, n // 20)
    fsl = lambda a, k: pa.FixedSizeListArray.from_arrays(pa.array(a.ravel()), k)  # noqa: E731
    stok = np.char.add("s", np.arange(n_s).astype(str))
    fut = rng.uniform(0, 30, (n_s, 6, 2)).astype(np.float32)
    write_parquet_atomic(work / "tables" / "samples.parquet", pa.table({
        "sample_token": stok.tolist(), "ego_fut_traj": pa.FixedSizeListArray.from_arrays(fsl(fut, 2), 6),
        "ego_fut_mask": fsl(np.ones((n_s, 6), bool), 6), "command": rng.choice(["left", "right", "straight"], n_s).tolist(),
        "ego_status": fsl(rng.uniform(0, 10, (n_s, 6)).astype(np.float32), 6)}))
    n_a, n_l = 16 * n_s, 2 * n_s
    atok = np.char.add("a", np.arange(n_a).astype(str))
    cols = {c: rng.uniform(-30, 30, n_a) for c in ("x", "y")} | {c: rng.uniform(0.5, 5, n_a) for c in ("l", "w", "h")}
    write_parquet_atomic(work / "tables" / "agents.parquet", pa.table({
        "token": atok.tolist(), "label": rng.choice(LABELS, n_a).tolist(), **cols, "yaw": rng.uniform(-3, 3, n_a),
        "fut_traj": pa.FixedSizeListArray.from_arrays(fsl(rng.uniform(-30, 30, (n_a, 6, 2)).astype(np.float32), 2), 6),
        "fut_mask": fsl(rng.random((n_a, 6)) > 0.1, 6)}))
    ltok = np.char.add("l", np.arange(n_l).astype(str))
    pts = pa.ListArray.from_arrays(pa.array(np.arange(0, 5 * n_l + 1, 5, dtype=np.int32)),
                                   fsl(rng.uniform(-30, 30, (5 * n_l, 2)).astype(np.float32), 2))
    write_parquet_atomic(work / "tables" / "lanes.parquet", pa.table({
        "token": ltok.tolist(), "kind": rng.choice(LANE_KINDS, n_l).tolist(), "points": pts}))
    par = ["alp"] * n_s + ["slp"] * n_s + ["alp"] * (n_a + n_l)
    kind = ["ego"] * (2 * n_s) + ["fg"] * n_a + ["lane"] * n_l
    tok = stok.tolist() * 2 + atok.tolist() + ltok.tolist()
    texts = [f"prompt {i} {k} {t}" for i, (k, t) in enumerate(zip(kind, tok))]
    write_parquet_atomic(work / "prompts" / "prompts.parquet", pa.table({
        "key": [f"{p}/{k}/full/{t}" for p, k, t in zip(par, kind, tok)], "paradigm": par, "kind": kind,
        "token": tok, "variant": ["full"] * len(tok), "text": texts,
        "text_hash": [hashlib.sha256(x.encode()).hexdigest() for x in texts]}))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from artifacts import commit_prompts, commit_tables  # manifests with the sha256 every reader checks

    commit_tables(work)
    commit_prompts(work)


def realistic_texts(k: int, seed: int = 0) -> list[str]:
    rng = np.random.default_rng(seed)
    return [f"a {rng.choice(LABELS).replace('_', ' ')} at {rng.uniform(-30, 30):.1f},{rng.uniform(-15, 15):.1f} size "
            f"4.{rng.integers(10)}x1.9x1.6 heading {rng.integers(-179, 180)}° moves "
            + " ".join(f"{0.6 * j:.1f},{0.1 * j:.1f}" for j in range(1, 7)) for _ in range(k)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="distinct prompt texts (default 1,000,000)")
    ap.add_argument("--lm-sample", type=int, default=500, help="texts embedded with minilm for its rate")
    ap.add_argument("--keep", action="store_true", help="keep the temp WORK")
    args = ap.parse_args()
    import cli
    from pipeline.controls import fields_table, random_vectors

    tmp = Path(tempfile.mkdtemp(prefix="vlp-bench-controls-"))
    work = tmp / "work"
    rows = []
    try:
        t0 = time.perf_counter()
        synthesise(work, args.n)
        n = len(__import__("vlp.fileio", fromlist=["x"]).read_parquet(work / "prompts" / "prompts.parquet",
                                                                          columns=["text_hash"]))
        print(f"synthetic WORK with {n:,} distinct texts in {time.perf_counter() - t0:.1f} s ({tmp}); "
              f"load average {os.getloadavg()[0]:.1f}", file=sys.stderr)
        from vlp.core.fileio import read_parquet, write_parquet

        hashes = read_parquet(work / "prompts" / "prompts.parquet", columns=["text_hash"]).column(0).to_pylist()
        def timed(name, fn, k=n, scale=1.0):
            t, c = time.perf_counter(), time.process_time()
            fn()
            rows.append((name, (time.perf_counter() - t) * scale, (time.process_time() - c) * scale, k))

        timed("random: vectors only (384-d)", lambda: random_vectors(hashes, 384))
        timed("fields: vectors only (56-d, tables joined)", lambda: fields_table(work))
        for lm in ("random", "fields"):
            argv = ["embed", "--work", str(work), "--lm", lm, "--no-progress", "--commit-every", "65536"]
            timed(f"cli.py embed --lm {lm} (end to end, float16 shards)", lambda: cli.main(argv) == 0 or sys.exit(1))
        lm_modules = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "transformers"))
        print(f"modules of an LM imported after the controls: {lm_modules or 'none'}", file=sys.stderr)
        from pipeline.embed import EncodeConfig, encode_texts
        from pipeline.lm_loading import load_lm

        lm = load_lm("minilm", dtype="bf16")
        texts = realistic_texts(args.lm_sample)
        encode_texts(lm, texts[:32])  # warm-up
        timed(f"minilm bf16 ({args.lm_sample} texts measured, extrapolated)",
              lambda: encode_texts(lm, texts, EncodeConfig(batch_tokens=2048)), scale=n / args.lm_sample)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    lm_s, lm_c = rows[-1][1], rows[-1][2]
    print("\n| path | texts | wall (s) | CPU (s) | texts/s (wall) | LM / this (wall) | LM / this (CPU) |")
    print("|---|---|---|---|---|---|---|")
    for name, s, c, k in rows:
        print(f"| {name} | {k:,} | {s:.1f} | {c:.1f} | {k / s:,.0f} | {lm_s / s:,.0f}x | {lm_c / c:,.0f}x |")
    print(f"\nload average after: {os.getloadavg()[0]:.1f} (2 cores)")


if __name__ == "__main__":
    main()
