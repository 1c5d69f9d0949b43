"""Training throughput against the machine's limit: each step path side by side in one process (not a test).

    nice .venv/bin/python bench/bench_train.py                          # builds a 2-scene synthetic WORK first
    nice .venv/bin/python bench/bench_train.py --dataroot D --work W --preset small --threads 1 --steps 10
    .venv/bin/python bench/bench_train.py --device cuda --preset base   # on a GPU machine

Paths (each a full optimizer step of the VLP model, ALP + SLP from the cache, on the same real
batches, interleaved round by round so machine load hits all alike; medians):
- `fp32-before`: the step as it was before mixed precision: fp32, NCHW, the index_add splat.
- `bf16`:        + bf16 autocast (fp16 + GradScaler on a CUDA GPU without native bf16).
- `bf16+cl`:     + channels-last convolutions.
- `bf16+cl+mm`:  + the matmul splat.
- `default`:     + fused AdamW: what `train` runs by default (`train.precision=auto`).
- `fp32-fast`:   channels-last + matmul splat + fused AdamW in fp32 (`--set train.precision=fp32`).
- `compiled`:    `default` under torch.compile (only with `--compile`; compile time reported apart).

Reported per path: ms/step, samples/s, the FLOPs of one step counted by torch's FlopCounterMode
(matmuls, convolutions, attention; elementwise ops are not counted), achieved FLOP/s, and its share
of a bf16 (CPU, or the path's dtype on CUDA) 2048^3 matmul measured in the same run with the same
thread count. "achieved" always divides the *before* path's counted FLOPs (the model's work as
written) by the path's time: the matmul splat counts extra FLOPs (a dense cell x pixel matmul)
that would otherwise inflate its share. Then the ratio of samples/s to `fp32-before`.
The data path is timed apart: one sample's 6 images from the JPEGs vs from the image cache.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

PATHS = {  # name: (precision, channels_last, splat, fused AdamW)
    "fp32-before": ("fp32", False, "index_add", False),
    "bf16": ("auto-low", False, "index_add", False),
    "bf16+cl": ("auto-low", True, "index_add", False),
    "bf16+cl+mm": ("auto-low", True, "matmul", False),
    "default": ("auto", True, "matmul", True),
    "fp32-fast": ("fp32", True, "matmul", True),
}


def matmul_peak(device, dtype, n: int = 2048, reps: int = 5) -> float:
    """FLOP/s of an n^3 matmul in `dtype` (median of `reps`)."""
    import torch

    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    ts = []
    for i in range(reps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        (a @ b).sum().item()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i:
            ts.append(time.perf_counter() - t0)
    return 2 * n ** 3 / statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    from bench_vlp_step import add_world_arguments, in_world

    add_world_arguments(ap)
    ap.add_argument("--vlp", default="alp,slp", choices=("alp,slp", "none"), help="none: the driving model alone (no bank needed)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--batch-size", type=int, default=0, help="samples per step (0: the preset's)")
    ap.add_argument("--steps", type=int, default=8, help="timed rounds (one step of each path per round)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batches", type=int, default=3, help="distinct real batches cycled")
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    ap.add_argument("--compile", action="store_true", help="also time the default path under torch.compile")
    ap.add_argument("--set", dest="set_items", action="append", default=[], metavar="KEY=VALUE",
                    help="config overrides for every path, e.g. model.history=0 (the model before issue 10)")
    ap.add_argument("--paths", default=",".join(PATHS), help="comma-separated subset of: " + ", ".join(PATHS))
    args = ap.parse_args()
    in_world(args, run_bench)


def timed_step(module, opt, prec: str, scaler, batch: dict, emb, device, fn=None) -> tuple[float, float]:
    """One full optimizer step of a TrainModule (`fn`: a compiled form of it, default the module): autocast
    forward, backward through the grad scaler, grad clip at 35 (VAD's), AdamW step -> (wall s, CPU s)."""
    import torch

    from vlp.model import precision as P

    fn = module if fn is None else fn

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    sync()
    t0, c0 = time.perf_counter(), time.process_time()
    with P.autocast(prec, device):
        loss = fn(batch, emb)["loss"]
    opt.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    scaler.unscale_(opt)
    torch.nn.utils.clip_grad_norm_(module.parameters(), 35.0)
    scaler.step(opt)
    scaler.update()
    sync()
    return time.perf_counter() - t0, time.process_time() - c0


def run_bench(args, dataroot: Path, work: Path) -> None:
    import numpy as np
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from vlp.model import config as C
    from vlp.model import precision as P
    from vlp.core.bank import TextBank
    from vlp.model.data import DrivingDataset, collate, to_device
    from vlp.train.train import TrainModule, make_adamw

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    low = P.resolve("auto", device)
    low = "bf16" if low == "fp32" else low  # the lower precision this device would use (bf16 on any CPU)
    base = {"data": {"dataroot": str(dataroot), "work": str(work), "lm": args.lm, "train_split": "all"},
            "vlp": {"mode": args.vlp}}
    if args.batch_size:
        base["train"] = {"batch_size": args.batch_size}
    cfg = C.build(args.preset, base, args.set_items)
    bs = cfg.train.batch_size
    bank = TextBank.load(work, args.lm, progress=False) if args.vlp != "none" else None
    text_dim = bank.dim if bank is not None else None

    # --- the data path: JPEG decoding vs the image cache (one sample = 6 images)
    t0 = time.perf_counter()
    ds = DrivingDataset(cfg, "all", bank=bank, verbose=False)
    t_index = time.perf_counter() - t0
    picks = list(range(min(len(ds), 24)))
    dec, hit = [], []
    for i in picks:
        t0 = time.perf_counter()
        ds.load_images(ds.items[i])
        dec.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ds.images(i)
        hit.append(time.perf_counter() - t0)

    rng = np.random.default_rng(0)
    idx = rng.permutation(len(ds))[: args.batches * bs]
    batches = [to_device(collate([ds[int(i)] for i in idx[k * bs:(k + 1) * bs]]), device) for k in range(args.batches)]
    emb = bank.emb.to(device) if bank is not None else None

    names = [n for n in args.paths.split(",") if n]
    unknown = [n for n in names if n not in PATHS]
    if unknown:
        raise SystemExit(f"unknown path(s) {', '.join(unknown)}; paths: {', '.join(PATHS)}")
    paths = {}
    for name in names:
        prec, cl, splat, fused = PATHS[name]
        prec = low if prec == "auto-low" else P.resolve(prec, device)
        torch.manual_seed(0)
        mcfg = C.apply(C.build(args.preset, base, args.set_items), {"model": {"splat": splat}})
        module = TrainModule(mcfg, text_dim).to(device)
        if cl:
            module.model.channels_last()
        opt = make_adamw(module.parameters(), lr=2e-4, fused=fused)
        paths[name] = (module, opt, prec, P.grad_scaler(prec, device), module)
    if args.compile:
        torch.manual_seed(0)
        mcfg = C.build(args.preset, base, args.set_items)
        module = TrainModule(mcfg, text_dim).to(device)
        module.model.channels_last()
        prec = P.resolve("auto", device)
        paths["compiled"] = (module, make_adamw(module.parameters(), lr=2e-4), prec, P.grad_scaler(prec, device),
                             torch.compile(module))

    def step(name: str, batch: dict) -> tuple[float, float]:
        module, opt, prec, scaler, fn = paths[name]
        return timed_step(module, opt, prec, scaler, batch, emb, device, fn)

    flops = {}
    for name, (module, opt, prec, scaler, fn) in paths.items():
        with FlopCounterMode(display=False) as fc:
            with P.autocast(prec, device):
                loss = module(batches[0], emb)["loss"]
            loss.backward()
        opt.zero_grad(set_to_none=True)
        flops[name] = fc.get_total_flops()
    compile_s = None
    if "compiled" in paths:
        t0 = time.perf_counter()
        step("compiled", batches[0])
        step("compiled", batches[0])  # recompiles once for the second call's autograd state
        compile_s = time.perf_counter() - t0

    times: dict[str, list[float]] = {k: [] for k in paths}
    cpu: dict[str, list[float]] = {k: [] for k in paths}
    for r in range(args.warmup + args.steps):
        b = batches[r % len(batches)]
        for name in paths:
            t, c = step(name, b)
            if r >= args.warmup:
                times[name].append(t)
                cpu[name].append(c)
        print(f"round {r + 1}/{args.warmup + args.steps}: " + "  ".join(f"{k} {v[-1] * 1000:.0f} ms" for k, v in times.items() if v),
              file=sys.stderr, flush=True)

    peak_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(low, torch.bfloat16)
    peak = matmul_peak(device, peak_dtype)
    peak32 = matmul_peak(device, torch.float32)
    ref = "fp32-before" if "fp32-before" in paths else next(iter(paths))
    work_flops = flops[ref]
    med = {k: statistics.median(v) for k, v in times.items()}
    mcpu = {k: statistics.median(v) for k, v in cpu.items()}
    agents = statistics.mean(len(b["alp_rows"]) for b in batches) if bank is not None else 0
    import os

    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU ({os.cpu_count()} cores)"
    from vlp.model.config import regime_of

    print(f"\ntraining step, preset {args.preset} ({regime_of(cfg.model)}, history {cfg.model.history}"
          f"{', overrides ' + ' '.join(args.set_items) if args.set_items else ''}), "
          f"batch {bs} x 6 cameras ({cfg.model.image_h}x{cfg.model.image_w}), "
          f"{agents:.0f} ALP agents + {bs} SLP prompts per batch; {dev_name}, torch {torch.__version__}, threads "
          f"{torch.get_num_threads()}; medians of {args.steps} interleaved rounds after {args.warmup} warm-up; "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"matmul 2048^3 in the same run: {str(peak_dtype).split('.')[-1]} {peak / 1e9:,.1f} GFLOP/s, "
          f"float32 {peak32 / 1e9:,.0f} GFLOP/s; the model's work per step ({ref}, counted): {work_flops / 1e9:.2f} GFLOP")
    head = (f"{'path':<12} {'precision':>9} {'ms/step':>9} {'samples/s':>10} {'counted GFLOP':>14} {'achieved GFLOP/s':>17} "
            f"{'% of matmul':>12} {'vs ' + ref:>16} | {'cpu ms/step':>11} {'cpu ratio':>9}")
    print(head)
    def peak_of(name):  # the matmul of the dtype the path runs in (fp32 where `auto` found no fast bf16)
        return peak32 if paths[name][2] == "fp32" else peak

    for name in paths:
        prec = paths[name][2]
        achieved = work_flops / med[name]
        print(f"{name:<12} {prec:>9} {med[name] * 1000:>9.1f} {bs / med[name]:>10.2f} {flops[name] / 1e9:>14.2f} "
              f"{achieved / 1e9:>17.1f} {100 * achieved / peak_of(name):>11.1f}% {med[ref] / med[name]:>15.2f}x | "
              f"{mcpu[name] * 1000:>11.1f} {mcpu[ref] / mcpu[name]:>8.2f}x")
    print("(cpu: process CPU time per step; with --threads 1 it is the work itself, robust to other load on the machine)")
    if compile_s is not None:
        print(f"(compiled: first step incl. compilation {compile_s:.1f} s)")
    print(f"\ndata: index build {t_index:.2f} s for {len(ds)} samples (image cache checked/built inside); one sample's 6 images: "
          f"JPEG decode {statistics.median(dec) * 1000:.2f} ms, image cache {statistics.median(hit) * 1000:.3f} ms "
          f"({statistics.median(dec) / statistics.median(hit):.0f}x)")
    if "default" in paths:
        dp = paths["default"][2]
        print(f"\ndefault ({dp}) vs {ref}: {med[ref] / med['default']:.2f}x samples/s wall, {mcpu[ref] / mcpu['default']:.2f}x by CPU time "
              f"(target >= 3x); achieved {100 * work_flops / med['default'] / peak_of('default'):.1f} % of the {dp} matmul "
              f"(target >= 15 % of bf16)")
        if dp == "fp32" and device.type == "cpu":
            print("(train.precision=auto chose fp32: this CPU has no fast bf16 matmul, see the bf16 figure above; "
                  "the 3x target was set on a CPU with AMX / AVX512-BF16)")


if __name__ == "__main__":
    main()
