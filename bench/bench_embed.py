"""Benchmark of the embedding path (one run, everything side by side; medians of --repeats).

    python bench/bench_embed.py                       # 1.5k generated driving prompts
    python bench/bench_embed.py --work WORK           # the prompts of WORK/prompts/prompts.parquet

Measures, on the same prompts:
- our path (dedup, length-bucketed dynamic padding, bf16 where this machine's bf16 matmul is
  faster than fp32) vs a naive loop (one prompt at a time, padded to 77, fp32), with a
  CLIP-RN101-shaped text tower (random weights: speed does not depend on the values);
- the achieved GFLOP/s of our path (useful FLOPs: real tokens, no padding) as a share of a
  2048^3 bf16 matmul's GFLOP/s measured in the same run (and of fp32's);
- minilm (real bundled weights) prompts/s, fp32 and bf16;
- the estimated time to embed all distinct texts of WORK with clip-rn101 and minilm.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LABELS = ["car", "truck", "bus", "trailer", "construction vehicle", "pedestrian", "motorcycle", "bicycle",
          "traffic cone", "barrier"]


def generated_prompts(n: int, seed: int = 0) -> list[str]:
    """Driving prompts shaped like build-prompts' (label, box, motion, future points), with repeats."""
    import numpy as np

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        kind = rng.random()
        fut = " ".join(f"{x:.1f},{y:.1f}" for x, y in np.cumsum(rng.normal([3, 0], [1, 0.3], (int(rng.integers(0, 7)), 2)), 0))
        if kind < 0.6:
            lab = LABELS[int(rng.integers(len(LABELS)))]
            out.append(f"a {lab}, {rng.uniform(0.5, 12):.1f}x{rng.uniform(0.5, 3):.1f}x{rng.uniform(1, 4):.1f} m at "
                       f"{rng.uniform(-30, 30):.1f},{rng.uniform(-15, 15):.1f}, heading {rng.uniform(-3.1, 3.1):.1f} rad, "
                       + (f"moves {fut}" if fut else "future unknown"))
        elif kind < 0.8:
            out.append(f"the ego car, speed {rng.uniform(0, 15):.1f} m/s, going {['left', 'right', 'straight'][int(rng.integers(3))]}, "
                       + (f"moves {fut}" if fut else "future unknown"))
        else:  # map elements repeat across samples
            out.append(f"a {['lane divider', 'road divider', 'ped crossing', 'boundary'][int(rng.integers(4))]} "
                       f"{int(rng.integers(20)) * 1.5:.1f} m to the {'left' if rng.random() < .5 else 'right'}")
    return out


def read_work_prompts(work: Path) -> list[str]:
    import pyarrow.parquet as pq

    return pq.read_table(work / "prompts" / "prompts.parquet", columns=["text"]).column(0).to_pylist()


def median_time(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def matmul_gflops(dtype, n: int = 2048, repeats: int = 5) -> float:
    import torch

    a = torch.randn(n, n).to(dtype)
    b = torch.randn(n, n).to(dtype)
    a @ b  # warm-up
    return 2 * n**3 / median_time(lambda: a @ b, repeats) / 1e9


def naive_loop(lm, texts: list[str]) -> None:
    """One prompt at a time, padded to 77, fp32: what a first implementation does."""
    import torch

    tok = lm.tokenizer
    with torch.inference_mode():
        for t in texts:
            ids, _, _ = tok.encode_batch([t], max_length=77)
            x = torch.zeros(1, 77, dtype=torch.long)  # (1, 77)
            x[0, : len(ids[0])] = torch.tensor(ids[0])
            torch.nn.functional.normalize(lm.model(input_ids=x).text_embeds, dim=-1)  # (1, P)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None, help="use WORK/prompts/prompts.parquet")
    ap.add_argument("--n", type=int, default=1500, help="prompts in the timed sample (default 1500)")
    ap.add_argument("--naive-n", type=int, default=150, help="prompts the naive loop runs (rate extrapolates)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats; medians are reported")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--compile", action="store_true", help="also time our path under torch.compile")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args()

    import numpy as np
    import torch

    from pipeline.embed import EncodeConfig, encode_texts, flops_per_text, tokenize
    from pipeline.lm_loading import load_lm
    from pipeline.lm_registry import get_spec

    if args.threads:
        torch.set_num_threads(args.threads)
    all_texts = read_work_prompts(args.work) if args.work else generated_prompts(args.n)
    rng = np.random.default_rng(0)
    sample = [all_texts[i] for i in rng.choice(len(all_texts), min(args.n, len(all_texts)), replace=False)]
    n_distinct = len(set(sample))
    print(f"prompts: {len(sample)} sampled from {'WORK ' + str(args.work) if args.work else 'generated'} "
          f"({len(all_texts)} rows, {len(set(all_texts))} distinct); sample distinct: {n_distinct}; "
          f"torch threads {torch.get_num_threads()}, device {args.device}", flush=True)

    mm_bf16 = matmul_gflops(torch.bfloat16, repeats=max(3, args.repeats))
    mm_fp32 = matmul_gflops(torch.float32, repeats=max(3, args.repeats))
    fast_dtype = "bf16" if mm_bf16 > 1.2 * mm_fp32 else "fp32"
    print(f"2048^3 matmul: bf16 {mm_bf16:.0f} GFLOP/s, fp32 {mm_fp32:.0f} GFLOP/s -> our path uses {fast_dtype}", flush=True)

    spec = get_spec("clip-rn101")
    lm32 = load_lm(spec, weights="random", dtype="fp32", device=args.device)
    lmfast = load_lm(spec, weights="random", dtype=fast_dtype, device=args.device)
    cfg = EncodeConfig()

    # useful FLOPs: distinct texts, their real token counts
    uniq = sorted(set(sample))
    lengths = [len(x) for x in tokenize(lm32, uniq).ids]
    flops = sum(flops_per_text(spec, L) for L in lengths)
    padded = sum(lengths) / (len(lengths) * 77)

    encode_texts(lmfast, sample[:300], cfg)  # warm-up
    # The machine is shared: measure the matmul right before and after each repeat of our path and
    # take the median of the per-repeat shares, so both see the same load.
    times, shares = [], []
    for r in range(args.repeats):
        before = matmul_gflops(torch.bfloat16, repeats=3)
        t0 = time.perf_counter()
        encode_texts(lmfast, sample, cfg)
        times.append(time.perf_counter() - t0)
        after = matmul_gflops(torch.bfloat16, repeats=3)
        shares.append(flops / times[-1] / 1e9 / ((before + after) / 2))
        print(f"  repeat {r}: ours {len(sample) / times[-1]:.1f} prompts/s, {flops / times[-1] / 1e9:.0f} GFLOP/s, "
              f"bf16 matmul {before:.0f}/{after:.0f} GFLOP/s, share {shares[-1]:.0%}", flush=True)
    t_ours = statistics.median(times)
    t_compiled = None
    if args.compile:
        lmc = load_lm(spec, weights="random", dtype=fast_dtype, device=args.device)
        lmc.model = torch.compile(lmc.model, dynamic=True)
        t0 = time.perf_counter()
        encode_texts(lmc, sample[:300], cfg)
        print(f"  torch.compile + warm-up: {time.perf_counter() - t0:.0f} s", flush=True)
        t_compiled = median_time(lambda: encode_texts(lmc, sample, cfg), args.repeats)
    sub = sample[: max(300, len(sample) // 4)]  # fp32 is slow on CPU: a quarter of the sample gives its rate
    t_ours32 = median_time(lambda: encode_texts(lm32, sub, cfg), max(1, args.repeats - 1)) * len(sample) / len(sub)
    naive_texts = sample[: args.naive_n]
    naive_loop(lm32, naive_texts[:5])  # warm-up
    t_naive = median_time(lambda: naive_loop(lm32, naive_texts), args.repeats)

    # cosine of our fast path vs fp32 (same random weights)
    a, _, _ = encode_texts(lm32, sample[:500], cfg)
    b, _, _ = encode_texts(lmfast, sample[:500], cfg)
    cos_clip = float((a * b).sum(1).min())

    mini32 = load_lm("minilm", dtype="fp32")
    minifast = load_lm("minilm", dtype=fast_dtype)
    encode_texts(minifast, sample[:300], cfg)
    t_mini = median_time(lambda: encode_texts(minifast, sample, cfg), args.repeats)
    t_mini32 = median_time(lambda: encode_texts(mini32, sub, cfg), max(1, args.repeats - 1)) * len(sample) / len(sub)
    a, _, _ = encode_texts(mini32, sample[:500], cfg)
    b, _, _ = encode_texts(minifast, sample[:500], cfg)
    cos_mini = float((a * b).sum(1).min())

    n = len(sample)
    ours_ps, naive_ps = n / t_ours, len(naive_texts) / t_naive
    gflops = flops / t_ours / 1e9
    rows = [
        ("clip-rn101 (random) naive loop, 1 prompt, pad 77, fp32", f"{naive_ps:,.1f}", "1.0x", ""),
        ("clip-rn101 (random) ours, fp32 (on a quarter)", f"{n / t_ours32:,.1f}", f"{n / t_ours32 / naive_ps:.1f}x", ""),
        (f"clip-rn101 (random) ours, {fast_dtype}", f"{ours_ps:,.1f}", f"{ours_ps / naive_ps:.1f}x", "target >= 10x"),
        *([(f"clip-rn101 (random) ours, {fast_dtype}, torch.compile", f"{n / t_compiled:,.1f}",
            f"{n / t_compiled / naive_ps:.1f}x", f"{flops / t_compiled / 1e9:.0f} GFLOP/s")] if t_compiled else []),
        ("minilm (bundled) ours, fp32 (on a quarter)", f"{n / t_mini32:,.1f}", "", ""),
        (f"minilm (bundled) ours, {fast_dtype}", f"{n / t_mini:,.1f}", "", ""),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"\n{'path':<{w}}  {'prompts/s':>10}  {'vs naive':>8}  note")
    for r in rows:
        print(f"{r[0]:<{w}}  {r[1]:>10}  {r[2]:>8}  {r[3]}")
    print(f"\nour clip-rn101 {fast_dtype} path: {gflops:,.0f} GFLOP/s useful (real tokens; mean fill of 77 = {padded:.0%}) "
          f"= {statistics.median(shares):.0%} of the bf16 2048^3 matmul measured around each repeat (median; "
          f"target >= 40%); {gflops / mm_fp32:.0%} of fp32's ({mm_fp32:,.0f} GFLOP/s at start)")
    print(f"min cosine {fast_dtype} vs fp32 over 500 prompts: clip-rn101 (random) {cos_clip:.5f}, minilm {cos_mini:.5f}")
    d_all = len(set(all_texts))
    print(f"estimated time for all {d_all} distinct texts of this set: clip-rn101 {d_all / (n_distinct / t_ours):,.0f} s, "
          f"minilm {d_all / (n_distinct / t_mini):,.0f} s ({fast_dtype}, tokenising included, cache writes not)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
