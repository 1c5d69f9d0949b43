"""The cost of integrity on every read (issue 22), each check against the same read without it, side by side.

    nice .venv/bin/python bench/bench_integrity.py --dataroot D --work W      # the benchmark dataset:
    #   cli.py synth --out D --scenes 44 --val-scenes 16 --seed 0; build-tables; build-prompts; embed --lm minilm
    nice .venv/bin/python bench/bench_integrity.py --scenes 2                 # builds a small world first

Rounds interleave the checked and the unchecked variant of each measurement (so machine load hits both
alike); medians are printed with their ratio. Measured:
- train step: one `default`-path optimizer step of the preset (bench/bench_train.py's step) on real
  batches; the per-step integrity work is the CRC32 of the batch's images read from the image cache
  (`ImageCache.get`: copy + CRC vs the copy alone); its share of the step is the target (< 2 %).
- train start, once per process: the sha256 of the four tables and prompts.parquet (first use) and
  the page CRCs of reading the tables (read_parquet vs the same read with verification off).
- `sql` over every view: `SELECT count(*)` and a full `SELECT *` of each view through `run_query`,
  verified (sha256 of what the query names; results: page CRCs) vs `verify=False`.
- bank load: `load_bank_file` of an exported .safetensors bank, format 2 (arrays_sha256 checked) vs the
  same arrays as format 1 (no checksum); and `TextBank.load` with vs without the shards' sha256.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        return next(line.split(":", 1)[1].strip() for line in out.splitlines() if line.startswith("Model name"))
    except (OSError, StopIteration):
        return "unknown CPU"


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def pairs(rounds: int, a, b) -> tuple[float, float]:
    """Medians (s) of `a` and `b` run alternately `rounds` times (after one warm-up each)."""
    a(), b()
    ta, tb = [], []
    for _ in range(rounds):
        ta.append(timed(a))
        tb.append(timed(b))
    return statistics.median(ta), statistics.median(tb)


def row(name: str, checked: float, unchecked: float | None) -> None:
    if unchecked is None:
        print(f"  {name:<44} {checked * 1e3:>10.3f} {'-':>10}")
        return
    print(f"  {name:<44} {checked * 1e3:>10.3f} {unchecked * 1e3:>10.3f}   {checked / unchecked:6.3f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    from bench_vlp_step import add_world_arguments, in_world

    add_world_arguments(ap)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds per measurement (medians)")
    ap.add_argument("--steps", type=int, default=5, help="timed train steps")
    args = ap.parse_args()
    in_world(args, run_bench)


def run_bench(args, dataroot: Path, work: Path) -> None:
    import numpy as np
    import pyarrow.parquet as raw_pq  # integrity-baseline: the unverified read this bench compares against
    import torch
    import zlib

    from vlp.core import fileio
    from vlp.core.bank import TextBank, load_bank_file
    from vlp.core.bank_file import write_safetensors, bank_arrays, save_bank_file
    from vlp.model import config as C
    from vlp.model.data import DrivingDataset, collate
    from vlp.train.train import TrainModule, make_adamw
    from data.tables import TABLE_NAMES, load_table
    from pipeline.sql import VIEWS, run_query

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"CPU: {cpu_name()} ({os.cpu_count()} cores, shared with other processes; load average "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} at the start); torch threads {torch.get_num_threads()}")
    print(f"WORK: {work}")
    print(f"  {'measurement (median of ' + str(args.rounds) + ')':<44} {'checked':>10} {'unchecked':>10}   ratio")

    # ---- train start: the tables' and prompts' sha256 (once per process) and the page CRCs of reading them
    tdir = work / "tables"
    files = [tdir / f"{n}.parquet" for n in TABLE_NAMES] + [work / "prompts" / "prompts.parquet"]
    sizes = sum(p.stat().st_size for p in files)

    def sha_all():
        for p in files:
            fileio.sha256_file(p)

    t_sha = statistics.median(timed(sha_all) for _ in range(args.rounds))

    def read_checked():
        for n in TABLE_NAMES:
            fileio.read_parquet(tdir / f"{n}.parquet")

    def read_raw():
        for n in TABLE_NAMES:
            raw_pq.read_table(tdir / f"{n}.parquet")  # integrity-baseline

    rc, ru = pairs(args.rounds, read_checked, read_raw)
    print(f"train start (once per process): {len(files)} files, {sizes / 2**20:.1f} MiB")
    row("sha256 of the 4 tables + prompts.parquet", t_sha, None)
    row("read the 4 tables: page CRCs on vs off", rc, ru)

    # ---- train step vs the per-step CRCs of the image cache
    base = {"data": {"dataroot": str(dataroot), "work": str(work), "lm": args.lm, "train_split": "all"}}
    cfg = C.build(args.preset, base)
    bs = cfg.train.batch_size
    bank = TextBank.load(work, args.lm, progress=False)
    ds = DrivingDataset(cfg, "all", bank=bank, verbose=False)
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(ds))[: 3 * bs]
    batches = [collate([ds[int(i)] for i in idx[k * bs:(k + 1) * bs]]) for k in range(3)]
    torch.manual_seed(0)
    module = TrainModule(cfg, bank.dim)
    module.model.channels_last()
    opt = make_adamw(module.parameters(), lr=2e-4, fused=True)
    from vlp.model import precision as P

    prec = P.resolve("auto", torch.device("cpu"))
    emb = bank.emb

    def step(batch):
        with P.autocast(prec, torch.device("cpu")):
            loss = module(batch, emb)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 35.0)
        opt.step()

    step(batches[0])
    t_step = statistics.median(timed(lambda b=batches[i % 3]: step(b)) for i in range(args.steps))
    cache = ds.image_cache
    rows = np.concatenate([ds.image_rows[int(i)].ravel() for i in idx[:bs]])
    if getattr(ds, "hist_idx", None) is not None and cfg.model.history:
        rows = np.concatenate([rows] + [ds.image_rows[int(h)].ravel() for i in idx[:bs] for h in ds.hist_idx[int(i)]])
    n_img = len(rows)
    shards = cache.read_manifest()["shards"]  # the same memory-mapped shards, read without the CRCs
    maps = [np.load(cache.root / sh["file"], mmap_mode="r") for sh in shards]
    offs = np.r_[0, np.cumsum([sh["rows"] for sh in shards])].astype(np.int64)

    def copy_only():
        shard = np.searchsorted(offs, rows, side="right") - 1
        out = np.empty((len(rows), 3, cache.image_h, cache.image_w), np.uint8)
        for i, (s, r) in enumerate(zip(shard, rows)):
            out[i] = maps[s][r - offs[s]]

    gc, gu = pairs(args.rounds * 5, lambda: cache.get(rows), copy_only)
    imgs = cache.get(rows)
    t_crc = statistics.median(timed(lambda: [zlib.crc32(a) for a in imgs]) for _ in range(args.rounds * 5))
    print(f"train step ({args.preset}, batch {bs}, {n_img} cached images of {cache.image_h}x{cache.image_w} per batch):")
    print(f"  {'one optimizer step (default path)':<44} {t_step * 1e3:>10.1f}")
    row("image-cache read of a batch: CRC32 vs copy", gc, gu)
    print(f"  -> per-step integrity work: {t_crc * 1e3:.3f} ms of CRC32 = {100 * t_crc / t_step:.3f} % of the step "
          f"(read with CRCs minus the copy alone: {100 * (gc - gu) / t_step:.3f} %); train start once: "
          f"{t_sha * 1e3:.0f} ms sha256 = {100 * t_sha / t_step:.2f} % of one step")

    # ---- sql over every view (results: one evaluation's per-sample file of the size `evaluate` writes)
    import logging

    import pyarrow as pa

    logging.getLogger("vlp").setLevel(logging.ERROR)  # the --no-verify warning of every unchecked query
    res_dir = Path(tempfile.mkdtemp(prefix="bench-integrity-results-"))
    n = len(ds) * 6
    fileio.write_parquet(res_dir / "eval-val.samples.parquet", pa.table({
        "run": ["bench"] * n, "split": ["val"] * n, "protocol": ["stp3"] * n, "sample_token": [f"s{i // 6}" for i in range(n)],
        "step": pa.array(np.tile(np.arange(6), len(ds)), pa.int32()), "t_s": pa.array(np.tile(np.arange(1, 7) * 0.5, len(ds)), pa.float32()),
        "l2": pa.array(rng.random(n), pa.float32()), "col": rng.random(n) < 0.01}))
    print(f"sql over every view (run_query, in process; verified: the files each query names; results: {n:,} rows):")
    tot_c = tot_u = 0.0
    for v in VIEWS:
        for q in (f"SELECT count(*) FROM {v}", f"SELECT * FROM {v}"):
            c, u = pairs(args.rounds, lambda q=q: run_query(work, q, results=(res_dir,)),
                         lambda q=q: run_query(work, q, verify=False, results=(res_dir,)))
            tot_c, tot_u = tot_c + c, tot_u + u
            row(q, c, u)
    row("all 14 queries", tot_c, tot_u)

    # ---- bank load
    tmp = Path(tempfile.mkdtemp(prefix="bench-integrity-"))
    try:
        new, old = tmp / "bank2.safetensors", tmp / "bank1.safetensors"
        save_bank_file(bank, new, {"lm": args.lm, "variant": "full", "split": "all"})
        meta = dict(load_bank_file(new).manifest, format=1)
        meta.pop("arrays_sha256")
        write_safetensors(old, bank_arrays(bank), {"vlp_bank": json.dumps(meta, sort_keys=True)})
        print(f"bank load ({bank.emb.shape[0]:,} x {bank.dim} rows, {new.stat().st_size / 2**20:.1f} MiB file):")
        row("load_bank_file: format 2 (sha256) vs format 1", *pairs(args.rounds, lambda: load_bank_file(new),
                                                                      lambda: load_bank_file(old)))
        row("TextBank.load: shard sha256 on vs off", *pairs(args.rounds, lambda: TextBank.load(work, args.lm, progress=False),
                                                              lambda: TextBank.load(work, args.lm, progress=False,
                                                                                    verify_sha256=False)))
    finally:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(res_dir, ignore_errors=True)
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
