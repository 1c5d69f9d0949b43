"""Benchmark a training step: no VLP vs VLP from the cache vs VLP with the LM run live (not a test).

    nice .venv/bin/python bench/bench_vlp_step.py                     # builds a 2-scene synthetic WORK first
    nice .venv/bin/python bench/bench_vlp_step.py --dataroot D --work W --lm minilm --preset small --steps 20

What is timed: one optimizer step on an already-collated batch in memory (forward, losses,
backward, grad clipping, AdamW + scheduler); data loading (JPEG decoding, rasterising, collate)
is *not* in the timed step: the same K real batches from the dataset are prepared first and
cycled through all modes. The modes run interleaved (one step of each per round), so machine
load affects them alike; medians over the rounds.

- `none`:  the driving model alone (planning + occupancy losses).
- `cache`: + ALP and SLP with the text embeddings looked up from a (M, 512) tensor by the
  batch's integer rows (as training does with `TextBank.emb`).
- `live`:  + ALP and SLP with the same texts embedded on every step by a CLIP-RN101-sized text
  tower (transformers' CLIPTextModelWithProjection: width 512, 12 layers, 8 heads, projection
  512, random weights, frozen, no_grad, float32), the prompts tokenised with the offline CLIP
  BPE and padded to 77 tokens; tokenisation is inside the timed step.
The cache tensor holds the tower's own embeddings of the rows used, so `cache` and `live`
train the very same model on the very same numbers; only where the embeddings come from differs.
`lookup` is `emb[alp_rows]` + `emb[slp_rows]` timed on its own (mean of 100 repeats), as a share
of the `cache` step. Wall-clock and process CPU time are both reported: on a shared machine
run with `--threads 1`, where CPU time measures the work itself, unaffected by other load.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def build_world(root: Path, scenes: int) -> tuple[Path, Path]:
    dataroot, work = root / "dataroot", root / "work"
    for argv in (["synth", "--out", str(dataroot), "--scenes", str(scenes), "--seed", "0"],
                 ["build-prompts", "--dataroot", str(dataroot), "--work", str(work)],
                 ["embed", "--work", str(work), "--lm", "minilm"]):
        print("$ python cli.py " + " ".join(argv), file=sys.stderr, flush=True)
        subprocess.run([sys.executable, str(REPO / "cli.py"), *argv], check=True, cwd=REPO)
    return dataroot, work


def clip_rn101_text_tower():
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection

    cfg = CLIPTextConfig(hidden_size=512, num_attention_heads=8, num_hidden_layers=12, projection_dim=512,
                         intermediate_size=2048, max_position_embeddings=77, vocab_size=49408)
    return CLIPTextModelWithProjection(cfg).eval().requires_grad_(False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_world_arguments(ap, lm_help="the bank whose key->row index and texts are used",
                        threads_help="torch threads (0: torch's default); with 1, the CPU-time column is the work done, "
                                     "robust to other processes on the machine")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--steps", type=int, default=15, help="timed rounds (one step of each mode per round)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batches", type=int, default=4, help="distinct real batches cycled")
    args = ap.parse_args()
    in_world(args, run_bench)


def add_world_arguments(ap, lm_help: str | None = None, threads_help: str = "torch threads (0: torch's default)") -> None:
    """The options `in_world` reads, shared by the benches that time training steps on a world:
    --dataroot / --work (an existing one) or --scenes (one built here), the LM of the bank, --threads."""
    ap.add_argument("--dataroot")
    ap.add_argument("--work")
    ap.add_argument("--lm", default="minilm", help=lm_help)
    ap.add_argument("--scenes", type=int, default=2, help="scenes to synthesise when no --work is given")
    ap.add_argument("--threads", type=int, default=0, help=threads_help)


def in_world(args, fn) -> None:
    """fn(args, dataroot, work) on --dataroot/--work, or on a `--scenes` world built (and removed) here."""
    built = None
    if args.work:
        dataroot, work = Path(args.dataroot), Path(args.work)
    else:
        built = Path(tempfile.mkdtemp(prefix="bench-train-"))
        dataroot, work = build_world(built, args.scenes)
    try:
        fn(args, dataroot, work)
    finally:
        if built is not None:
            import shutil

            shutil.rmtree(built, ignore_errors=True)


def run_bench(args, dataroot: Path, work: Path) -> None:
    import numpy as np
    from vlp.core.fileio import read_parquet, write_parquet
    import torch

    from vlp.model import config as C
    from vlp.core.bank import TextBank
    from vlp.model.data import DrivingDataset, collate
    from vlp.train.train import TrainModule

    if args.threads:
        torch.set_num_threads(args.threads)

    cfg = C.build(args.preset, {"data": {"dataroot": str(dataroot), "work": str(work), "lm": args.lm, "train_split": "all"},
                                "train": {"batch_size": args.batch_size}, "vlp": {"mode": "alp,slp"}})
    bank = TextBank.load(work, args.lm, progress=False)
    ds = DrivingDataset(cfg, "all", bank=bank)
    rng = np.random.default_rng(0)
    idx = rng.permutation(len(ds))[: args.batches * args.batch_size]
    batches = [collate([ds[int(i)] for i in idx[k * args.batch_size:(k + 1) * args.batch_size]]) for k in range(args.batches)]

    # texts of the bank rows the batches use, and the tower's embeddings of them as the "cache"
    hash_to_text = dict(zip(*read_parquet(work / "prompts" / "prompts.parquet", columns=["text_hash", "text"]).to_pydict().values()))
    row_text = bank.hashes.to_pylist()
    from pipeline.tokenizers import load_clip_tokenizer

    tok = load_clip_tokenizer()
    tower = clip_rn101_text_tower()

    def embed_live(rows: torch.Tensor) -> torch.Tensor:
        texts = [hash_to_text[row_text[r]] for r in rows.tolist()]
        ids, _, _ = tok.encode_batch(texts, max_length=77)
        eos = ids[0][-1]
        padded = torch.full((len(ids), 77), eos, dtype=torch.long)  # (N, 77) padded to the context length
        for i, s in enumerate(ids):
            padded[i, : len(s)] = torch.tensor(s)
        with torch.no_grad():
            return tower(input_ids=padded).text_embeds  # (N, 512)

    used = torch.unique(torch.cat([torch.cat([b["alp_rows"], b["slp_rows"]]) for b in batches]))
    cache = torch.zeros(len(bank), 512)
    for chunk in used.split(64):
        cache[chunk] = embed_live(chunk)

    torch.manual_seed(0)
    modes = {}
    for name, vlp in (("none", "none"), ("cache", "alp,slp"), ("live", "alp,slp")):
        mcfg = C.apply(C.build(args.preset), {"vlp": {"mode": vlp}})
        module = TrainModule(mcfg, 512)
        opt = torch.optim.AdamW(module.parameters(), lr=2e-4, weight_decay=0.01)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
        modes[name] = (module, opt, sched)

    def step(name: str, batch: dict) -> tuple[float, float]:
        module, opt, sched = modes[name]
        t0, c0 = time.perf_counter(), time.process_time()
        text = None
        if name == "live":
            text = {"alp": embed_live(batch["alp_rows"]), "slp": embed_live(batch["slp_rows"])}
        losses = module(batch, cache if name != "none" else None, text=text)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 35.0)
        opt.step()
        sched.step()
        return time.perf_counter() - t0, time.process_time() - c0

    def lookup(batch: dict) -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(100):
            a = cache[batch["alp_rows"]]  # (M, 512)
            s = cache[batch["slp_rows"]]  # (B, 512)
        _ = float(a[0, 0] + s[0, 0])
        return (time.perf_counter() - t0) / 100, (time.process_time() - c0) / 100

    wall: dict[str, list[float]] = {k: [] for k in (*modes, "lookup")}
    cpu: dict[str, list[float]] = {k: [] for k in (*modes, "lookup")}
    for r in range(args.warmup + args.steps):
        b = batches[r % len(batches)]
        for name in (*modes, "lookup"):
            w, c = lookup(b) if name == "lookup" else step(name, b)
            if r >= args.warmup:
                wall[name].append(w)
                cpu[name].append(c)
        print(f"round {r + 1}/{args.warmup + args.steps}: " + "  ".join(f"{k} {v[-1] * 1000:.1f} ms" for k, v in wall.items() if v),
              file=sys.stderr, flush=True)

    mw = {k: statistics.median(v) for k, v in wall.items()}
    mc = {k: statistics.median(v) for k, v in cpu.items()}
    agents = statistics.mean(len(b["alp_rows"]) for b in batches)
    print(f"\ntraining step, preset {args.preset}, batch {args.batch_size} x 6 cameras, {agents:.0f} ALP agents + "
          f"{args.batch_size} SLP prompts per batch (text dim 512); medians of {args.steps} interleaved rounds after "
          f"{args.warmup} warm-up; data loading not timed; torch threads {torch.get_num_threads()}; load average "
          f"{' '.join(f'{x:.1f}' for x in __import__('os').getloadavg())}")
    print(f"{'mode':<8} {'wall ms':>10} {'vs none':>8} {'vs cache':>9} | {'cpu ms':>10} {'vs none':>8} {'vs cache':>9}")
    for name in modes:
        print(f"{name:<8} {mw[name] * 1000:>10.1f} {mw[name] / mw['none']:>7.3f}x {mw[name] / mw['cache']:>8.3f}x | "
              f"{mc[name] * 1000:>10.1f} {mc[name] / mc['none']:>7.3f}x {mc[name] / mc['cache']:>8.3f}x")
    print(f"{'lookup':<8} {mw['lookup'] * 1e3:>10.4f} {'':>8} {100 * mw['lookup'] / mw['cache']:>7.4f} % | "
          f"{mc['lookup'] * 1e3:>10.4f} {'':>8} {100 * mc['lookup'] / mc['cache']:>7.4f} %   (share of the cache step)")
    print(f"\nwall: cache / none = {mw['cache'] / mw['none']:.3f}x (target <= 1.05x); live / cache = {mw['live'] / mw['cache']:.2f}x; "
          f"lookup share = {100 * mw['lookup'] / mw['cache']:.4f} % (target < 1 %)")
    print(f"cpu:  cache / none = {mc['cache'] / mc['none']:.3f}x; live / cache = {mc['live'] / mc['cache']:.2f}x; "
          f"lookup share = {100 * mc['lookup'] / mc['cache']:.4f} %")


if __name__ == "__main__":
    main()
