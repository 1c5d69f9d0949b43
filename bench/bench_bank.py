"""Benchmark the text bank on a synthetic 1M-prompt cache (not a test; prints a table).

    nice .venv/bin/python bench/bench_bank.py                 # 1M prompts, D=512 float16 shards
    nice .venv/bin/python bench/bench_bank.py --prompts 100000 --step-ms 120

Writes WORK/prompts/prompts.parquet (key, paradigm, kind, variant, token, text_hash) and
WORK/embeddings/bench-lm/part-*.parquet + manifest.json in the contract's format into a temp
folder, then measures, each load in a fresh subprocess (so peak RSS is the bank's own):
- `TextBank.load` wall time and peak RSS (float32 and float16 banks; DuckDB vs pyarrow shard reader;
  with the default sha256 verification of every shard vs `verify_sha256=False`: column `...:noverify`);
- resolving all prompt keys to rows (`bank.rows`, one vectorised call) vs a plain Python dict;
- the per-step lookup `bank.emb[rows]` for a batch (default 8 samples x 60 agents + 8 SLP rows),
  in microseconds, and its share of a training step of `--step-ms` (a placeholder: pass the
  measured step time of your model).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
LM = "bench-lm"


def synthesise(work: Path, n_prompts: int, distinct_frac: float, dim: int, shard_rows: int, seed: int = 0) -> dict:
    import pyarrow as pa

    from data.io import sha256_file, write_parquet_atomic

    rng = np.random.default_rng(seed)
    n_text = max(1, int(n_prompts * distinct_frac))
    # text hashes: 64 hex chars from random bytes (vectorised)
    raw = rng.integers(0, 256, size=(n_text, 32), dtype=np.uint8)
    hexd = np.frombuffer(b"0123456789abcdef", dtype=np.uint8)
    chars = np.empty((n_text, 64), dtype=np.uint8)
    chars[:, 0::2], chars[:, 1::2] = hexd[raw >> 4], hexd[raw & 15]
    hashes = chars.view("S64").ravel().astype(str)
    text_of = np.concatenate([np.arange(n_text), rng.integers(0, n_text, n_prompts - n_text)])  # every text used
    rng.shuffle(text_of)
    n_fg, n_lane = int(n_prompts * 0.7), int(n_prompts * 0.2)
    kind = np.array(["fg"] * n_fg + ["lane"] * n_lane + ["ego"] * (n_prompts - n_fg - n_lane))
    kinds = np.char.add("alp/", kind)
    tokens = np.char.add("tok", np.arange(n_prompts).astype(str))
    keys = np.char.add(np.char.add(kinds, "/full/"), tokens)
    write_parquet_atomic(work / "prompts" / "prompts.parquet", pa.table({
        "key": pa.array(keys.tolist(), pa.string()),
        "paradigm": pa.array(["alp"] * n_prompts), "kind": pa.array(kind.tolist()),
        "variant": pa.array(["full"] * n_prompts), "token": pa.array(tokens.tolist()),
        "text_hash": pa.array(hashes[text_of].tolist(), pa.string()),
    }))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from artifacts import commit_prompts  # a manifest with the sha256 every reader checks

    commit_prompts(work)
    cache = work / "embeddings" / LM
    shards = []
    for s, start in enumerate(range(0, n_text, shard_rows)):
        stop = min(n_text, start + shard_rows)
        vecs = rng.standard_normal((stop - start, dim), dtype=np.float32).astype(np.float16)
        emb = pa.FixedSizeListArray.from_arrays(pa.array(vecs.ravel(), pa.float16()), dim)
        name = f"part-{s:05d}.parquet"
        write_parquet_atomic(cache / name, pa.table({
            "text_hash": pa.array(hashes[start:stop].tolist(), pa.string()), "embedding": emb,
            "n_tokens": pa.array(np.full(stop - start, 30, np.int32)), "truncated": pa.array(np.zeros(stop - start, bool)),
        }))
        shards.append({"file": name, "rows": stop - start, "sha256": sha256_file(cache / name)})
    from vlp.core.manifest import EMBEDDINGS_FORMAT, write_manifest

    write_manifest(cache / "manifest.json", {
        "format": EMBEDDINGS_FORMAT, "lm": LM, "spec": {}, "weights": {"source": "synthetic", "sha256": ""}, "dim": dim,
        "dtype": "float16", "pooling": "mean", "normalize": True, "max_length": 77, "software": "bench",
        "rows": n_text, "shards": shards,
    }, "embeddings")
    return {"n_prompts": n_prompts, "n_texts": n_text, "n_shards": len(shards),
            "disk_mb": sum(f.stat().st_size for f in work.rglob("*.parquet")) / 2**20}


def _rss_mb(field: str = "VmHWM") -> float:
    """Peak (VmHWM) or current (VmRSS) resident memory of this process, MiB.

    Not ru_maxrss: Linux keeps that across exec, so a child would report its parent's peak.
    """
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def child(work: str, dtype_name: str, batch: int, agents: int, reps: int, reader: str, verify: bool = True) -> None:
    """One fresh process: load, resolve, look up; print a JSON line."""
    import pyarrow.compute  # noqa: F401  (a training process has pyarrow loaded: time the bank, not the import)
    from vlp.core.fileio import read_parquet, write_parquet
    import torch

    from vlp.core.bank import TextBank

    torch.set_num_threads(1)
    rss0 = _rss_mb()
    t = time.perf_counter()
    bank = TextBank.load(work, LM, dtype=getattr(torch, dtype_name), progress=False, reader=reader, verify_sha256=verify)
    load_s = time.perf_counter() - t
    rss_load, rss_now = _rss_mb(), _rss_mb("VmRSS")
    keys = read_parquet(Path(work) / "prompts" / "prompts.parquet", columns=["key"]).column("key").to_pylist()
    res = []
    for _ in range(3):
        t = time.perf_counter()
        rows = bank.rows(keys)
        res.append(time.perf_counter() - t)
    t = time.perf_counter()
    d = dict(zip(keys, rows.tolist()))
    dict_build = time.perf_counter() - t
    t = time.perf_counter()
    rows_d = np.fromiter((d[k] for k in keys), np.int64, len(keys))
    dict_lookup = time.perf_counter() - t
    assert (rows_d == rows).all()
    del d
    rng = np.random.default_rng(0)
    n_look = batch * agents + batch
    idx = torch.as_tensor(rows[rng.integers(0, len(rows), (reps, n_look))])  # (reps, n) batch rows, precomputed as the dataset does
    emb = bank.emb
    times = []
    for r in range(reps):
        t = time.perf_counter()
        x = emb[idx[r]].float()  # (n, D) the whole per-step cost of the cache
        times.append(time.perf_counter() - t)
    assert x.shape == (n_look, bank.dim)
    print(json.dumps({
        "dtype": dtype_name, "reader": reader, "verify": verify, "rows": len(bank), "keys": len(bank.keys), "dim": bank.dim, "load_s": load_s,
        "rss_start_mb": rss0, "rss_after_load_mb": rss_load, "rss_now_mb": rss_now, "peak_rss_mb": _rss_mb(),
        "emb_mb": bank.emb.element_size() * bank.emb.nelement() / 2**20,
        "resolve_s": statistics.median(res), "dict_build_s": dict_build, "dict_lookup_s": dict_lookup,
        "lookup_us": statistics.median(times) * 1e6, "lookup_p90_us": float(np.percentile(times, 90) * 1e6), "n_lookup": n_look,
    }))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--prompts", type=int, default=1_000_000, help="prompt rows in prompts.parquet")
    ap.add_argument("--distinct", type=float, default=0.6, help="fraction of prompts with a distinct text (= embedding rows)")
    ap.add_argument("--dim", type=int, default=512, help="embedding width (CLIP-RN101: 512)")
    ap.add_argument("--shard-rows", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=8, help="samples per training step")
    ap.add_argument("--agents", type=int, default=60, help="ALP agents per sample (ego + boxes + lanes)")
    ap.add_argument("--reps", type=int, default=2000)
    ap.add_argument("--step-ms", type=float, default=250.0, help="placeholder training step time to compare the lookup with")
    ap.add_argument("--repeat", type=int, default=3, help="fresh-process runs per bank dtype (medians)")
    ap.add_argument("--work", default=None, help="reuse / keep this folder instead of a temp one")
    ap.add_argument("--configs", default="float32:duckdb,float32:duckdb:noverify,float16:duckdb,float32:pyarrow",
                    help="bank dtype:shard reader[:noverify] columns (the first is the reference for ratios)")
    ap.add_argument("--child", nargs=4, metavar=("WORK", "DTYPE", "READER", "VERIFY"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if not 0 < a.distinct <= 1:  # a count here (--distinct 10000) would ask for 10,000x the prompts' texts
        ap.error(f"--distinct {a.distinct}: a fraction of --prompts in (0, 1], e.g. 0.6")
    if a.prompts < 1:
        ap.error(f"--prompts {a.prompts}: at least 1")
    if a.child:
        child(a.child[0], a.child[1], a.batch, a.agents, a.reps, a.child[2], a.child[3] == "verify")
        return
    tmp = None
    if a.work:
        work = Path(a.work)
    else:
        tmp = tempfile.mkdtemp(prefix="bench_bank_")
        work = Path(tmp) / "work"
    try:
        if not (work / "embeddings" / LM / "manifest.json").exists():
            t = time.perf_counter()
            info = synthesise(work, a.prompts, a.distinct, a.dim, a.shard_rows)
            print(f"synthesised {info['n_prompts']:,} prompts, {info['n_texts']:,} distinct texts x {a.dim} float16 in "
                  f"{info['n_shards']} shards ({info['disk_mb']:.0f} MiB) in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        from data.io import sha256_file

        shard_files = sorted((work / "embeddings" / LM).glob("part-*.parquet"))
        hash_s = []
        for _ in range(3):  # what verification adds at most: hashing every shard (page cache hot), one thread
            t = time.perf_counter()
            for f in shard_files:
                sha256_file(f)
            hash_s.append(time.perf_counter() - t)
        shard_mb = sum(f.stat().st_size for f in shard_files) / 2**20
        runs: dict[str, list[dict]] = {c: [] for c in a.configs.split(",")}
        for _ in range(a.repeat):  # interleaved, each in a fresh process; medians reported
            for conf in runs:
                dt, reader, *flag = conf.split(":")
                verify = "noverify" if flag == ["noverify"] else "verify"
                cmd = [sys.executable, __file__, "--child", str(work), dt, reader, verify, "--batch", str(a.batch), "--agents", str(a.agents), "--reps", str(a.reps)]
                out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
                if out.returncode:
                    sys.exit(out.stderr)
                runs[conf].append(json.loads(out.stdout.strip().splitlines()[-1]))
        results = [{k: (statistics.median(r[k] for r in rs) if isinstance(rs[0][k], float) else rs[0][k]) for k in rs[0]} for rs in runs.values()]
        r0 = results[0]
        print(f"\ntext bank, {r0['keys']:,} prompt keys -> {r0['rows']:,} rows x D={r0['dim']} (cache float16; torch 1 thread; "
              f"medians of {a.repeat} fresh processes per column)")
        print(f"{'metric':<48}" + "".join(f"{c:>24}" for c in runs))
        rows = [
            ("TextBank.load wall (s)", "load_s", "{:.2f}"),
            ("emb tensor (MiB)", "emb_mb", "{:.0f}"),
            ("RSS before load (MiB: torch, pyarrow loaded)", "rss_start_mb", "{:.0f}"),
            ("peak RSS during load (MiB)", "rss_after_load_mb", "{:.0f}"),
            ("RSS after load (MiB)", "rss_now_mb", "{:.0f}"),
            ("peak RSS incl. resolve (MiB)", "peak_rss_mb", "{:.0f}"),
            ("bank.rows(all keys), Arrow join (s)", "resolve_s", "{:.3f}"),
            ("  vs Python dict: build (s)", "dict_build_s", "{:.3f}"),
            ("  vs Python dict: lookup all keys (s)", "dict_lookup_s", "{:.3f}"),
            (f"per-step emb[rows].float(), {r0['n_lookup']} rows (us, median)", "lookup_us", "{:.1f}"),
            ("  p90 (us)", "lookup_p90_us", "{:.1f}"),
        ]
        for label, k, fmt in rows:
            print(f"{label:<48}" + "".join(f"{fmt.format(r[k]):>24}" for r in results))
        print(f"{'load time / first column':<48}" + "".join(f"{r['load_s'] / r0['load_s']:>23.2f}x" for r in results))
        print(f"{'dict (build+lookup) / Arrow join':<48}" + "".join(f"{(r['dict_build_s'] + r['dict_lookup_s']) / r['resolve_s']:>23.1f}x" for r in results))
        print(f"{'lookup share of a ' + format(a.step_ms, 'g') + ' ms step (placeholder)':<48}" + "".join(f"{r['lookup_us'] / (a.step_ms * 1e3) * 100:>23.3f}%" for r in results))
        print(f"sha256 of the {len(shard_files)} shards ({shard_mb:.0f} MiB), one thread, page cache hot: "
              f"{statistics.median(hash_s):.2f} s (median of 3): the most verification adds; the bank hashes "
              f"two shards at a time, in the threads that decode them")
        print(f"machine load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", file=sys.stderr)
    finally:
        if tmp and not a.work:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
