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
    from vlp.core.fileio import read_parquet, write_parquet

    return read_parquet(work / "prompts" / "prompts.parquet", columns=["text"]).column(0).to_pylist()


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

    mini32 = load_lm("minilm", dtype="fp32")
    minifast = load_lm("minilm", dtype=fast_dtype)
    lmc = None
    if args.compile:
        lmc = load_lm(spec, weights="random", dtype=fast_dtype, device=args.device)
        lmc.model = torch.compile(lmc.model, dynamic=True)
        t0 = time.perf_counter()
        encode_texts(lmc, sample[:300], cfg)
        print(f"torch.compile + warm-up: {time.perf_counter() - t0:.0f} s", flush=True)
    encode_texts(lmfast, sample[:300], cfg)  # warm-ups
    encode_texts(minifast, sample[:300], cfg)
    naive_texts = sample[: args.naive_n]
    naive_loop(lm32, naive_texts[:5])
    sub = sample[: max(200, len(sample) // 4)]  # fp32 is slow on CPU: a quarter of the sample gives its rate

    def timed(fn):
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    # The machine is shared and its load changes by the minute: every repeat times every path and
    # the bf16 matmul around them, and the table reports medians of the per-repeat numbers.
    n = len(sample)
    per = {k: [] for k in ("naive", "ours", "ours32", "comp", "mini", "mini32", "mm", "share", "share_c")}
    for r in range(args.repeats):
        mm0 = matmul_gflops(torch.bfloat16, repeats=3)
        t_ours = timed(lambda: encode_texts(lmfast, sample, cfg))
        t_comp = timed(lambda: encode_texts(lmc, sample, cfg)) if lmc else None
        t_naive = timed(lambda: naive_loop(lm32, naive_texts))
        t_ours32 = timed(lambda: encode_texts(lm32, sub, cfg)) * n / len(sub)
        t_mini = timed(lambda: encode_texts(minifast, sample, cfg))
        t_mini32 = timed(lambda: encode_texts(mini32, sub, cfg)) * n / len(sub)
        mm = (mm0 + matmul_gflops(torch.bfloat16, repeats=3)) / 2
        naive_ps = len(naive_texts) / t_naive
        per["naive"].append(naive_ps)
        per["ours"].append(n / t_ours)
        per["ours32"].append(n / t_ours32)
        per["mini"].append(n / t_mini)
        per["mini32"].append(n / t_mini32)
        per["mm"].append(mm)
        per["share"].append(flops / t_ours / 1e9 / mm)
        if t_comp:
            per["comp"].append(n / t_comp)
            per["share_c"].append(flops / t_comp / 1e9 / mm)
        print(f"  repeat {r}: naive {naive_ps:.2f}, ours {n / t_ours:.1f} ({n / t_ours / naive_ps:.0f}x), "
              + (f"compiled {n / t_comp:.1f}, " if t_comp else "")
              + f"minilm {n / t_mini:.1f} prompts/s; bf16 matmul {mm:.0f} GFLOP/s, share {per['share'][-1]:.0%}", flush=True)
    med = {k: statistics.median(v) for k, v in per.items() if v}
    ratio = lambda k: statistics.median(a / b for a, b in zip(per[k], per["naive"]))  # noqa: E731

    # cosine of the fast path vs fp32 (same weights)
    a, _, _ = encode_texts(lm32, sample[:300], cfg)
    b, _, _ = encode_texts(lmfast, sample[:300], cfg)
    cos_clip = float((a * b).sum(1).min())
    a, _, _ = encode_texts(mini32, sample[:300], cfg)
    b, _, _ = encode_texts(minifast, sample[:300], cfg)
    cos_mini = float((a * b).sum(1).min())

    gf = lambda ps: flops * ps / n / 1e9  # noqa: E731 - useful GFLOP/s at a prompts/s rate
    rows = [
        ("clip-rn101 (random) naive loop, 1 prompt, pad 77, fp32", med["naive"], "1.0x", ""),
        ("clip-rn101 (random) ours, fp32", med["ours32"], f"{ratio('ours32'):.1f}x", f"{gf(med['ours32']):.0f} GFLOP/s"),
        (f"clip-rn101 (random) ours, {fast_dtype}", med["ours"], f"{ratio('ours'):.1f}x",
         f"{gf(med['ours']):.0f} GFLOP/s = {med['share']:.0%} of bf16 matmul (targets: >= 10x, >= 40%)"),
    ]
    if "comp" in med:
        rows.append((f"clip-rn101 (random) ours, {fast_dtype}, torch.compile", med["comp"], f"{ratio('comp'):.1f}x",
                     f"{gf(med['comp']):.0f} GFLOP/s = {med['share_c']:.0%} of bf16 matmul"))
    rows += [("minilm (bundled) ours, fp32", med["mini32"], "", ""), (f"minilm (bundled) ours, {fast_dtype}", med["mini"], "", "")]
    w = max(len(r[0]) for r in rows)
    print(f"\nmedians of {args.repeats} repeats; bf16 2048^3 matmul {med['mm']:.0f} GFLOP/s (measured around each repeat); "
          f"useful FLOPs = real tokens only (mean fill of 77: {padded:.0%})")
    print(f"{'path':<{w}}  {'prompts/s':>10}  {'vs naive':>8}  note")
    for name, ps, vs, note in rows:
        print(f"{name:<{w}}  {ps:>10,.1f}  {vs:>8}  {note}")
    print(f"min cosine {fast_dtype} vs fp32 over 300 prompts: clip-rn101 (random) {cos_clip:.5f}, minilm {cos_mini:.5f}")
    d_all = len(set(all_texts))
    best = med.get("comp", med["ours"])
    print(f"estimated time for all {d_all} distinct texts of this set: clip-rn101 {d_all / (best * n_distinct / n):,.0f} s"
          f"{' (compiled)' if 'comp' in med else ''}, minilm {d_all / (med['mini'] * n_distinct / n):,.0f} s "
          f"({fast_dtype}; tokenising included, cache writes not)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
