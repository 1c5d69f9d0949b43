"""The main job end to end on the embedded default: synthetic data -> prompts -> `minilm`
embeddings -> train with VLP -> evaluate. Each stage runs as its own `cli.py` process, as a
user would run them, so training runs without the LM code loaded."""
from __future__ import annotations

import subprocess
import time
from pathlib import Path

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_folder
from vlp.core.log import get_logger
from vlp.experiments.launch import cli_argv, cli_env
from vlp.model.config import option_ranges

log = get_logger(__name__)
# --epochs and --seed go to `train`: the config fields' ranges (vlp/model/config.py RANGES)
OPTION_RANGES = option_ranges({"--epochs": "train.epochs", "--seed": "train.seed"})


def add_arguments(p):
    p.add_argument("--out", default="out/demo", help="folder for the dataset, WORK and the run (default out/demo)")
    p.add_argument("--scenes", type=int, default=24, help="synthetic scenes (both cities together)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lm", default="minilm")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--vlp", default="alp,slp", help="VLP losses of the VLP run (default alp,slp)")
    p.add_argument("--no-baseline", action="store_true", help="skip the no-VLP run (same seed) trained for comparison")


def _stage(title: str, argv: list[str]) -> float:
    log.info(f"\n== {title}: python cli.py {' '.join(argv)}")  # a StreamHandler flushes each line: ours comes before the stage's
    t0 = time.perf_counter()
    rc = subprocess.call(cli_argv(argv), env=cli_env())
    if rc != 0:
        raise VLPError(f"demo stage {title!r} failed with exit code {rc} (command: python cli.py {' '.join(argv)})")
    return time.perf_counter() - t0


def _embed_dtype() -> str:
    """bf16 where the CPU has native bf16 matmuls (AMX / AVX512-BF16: ~4x faster, cosine >= 0.9999 vs fp32)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "fp32"
    return "bf16" if ("amx_bf16" in flags or "avx512_bf16" in flags) else "fp32"


def run(args) -> int:
    out = check_output_folder(args.out)
    dataroot, work = out / "dataroot", out / "work"
    times = {}
    if not (dataroot / "v1.0-synth" / "scene.json").exists():
        times["synth"] = _stage("synth", ["synth", "--out", str(dataroot), "--scenes", str(args.scenes), "--seed", str(args.seed)])
    times["build-prompts"] = _stage("build-prompts", ["build-prompts", "--dataroot", str(dataroot), "--work", str(work),
                                                 "--variants", "full"])
    times["embed"] = _stage("embed", ["embed", "--work", str(work), "--lm", args.lm, "--dtype", _embed_dtype()])
    runs = [(args.vlp, out / f"run-{args.vlp.replace(',', '+')}")]
    if not args.no_baseline:
        runs.insert(0, ("none", out / "run-baseline"))
    for vlp, run_dir in runs:
        train = ["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", args.lm, "--vlp", vlp,
                 "--preset", args.preset, "--epochs", str(args.epochs), "--seed", str(args.seed), "--out", str(run_dir)]
        if (run_dir / "checkpoints" / "last.pt").exists():
            train.append("--resume")
        times[f"train {vlp}"] = _stage(f"train (--vlp {vlp})", train)
    compare = []  # `evaluate --run` adds the reference rows (const-vel, const-vel-yaw, ego-mlp, ego-mlp-full) itself
    if not args.no_baseline:
        times["evaluate none"] = _stage("evaluate (no VLP)", ["evaluate", "--run", str(runs[0][1]), "--split", "val",
                                                              "--plots", "0"])
        compare.insert(0, str(runs[0][1] / "eval-val.json"))
    times[f"evaluate {args.vlp}"] = _stage("evaluate (VLP), side by side",
                                           ["evaluate", "--run", str(runs[-1][1]), "--split", "val",
                                            *(["--compare", *compare] if compare else [])])
    log.info("\nOne seed on a small synthetic dataset: differences between the rows are not evidence of an effect; "
             "`python cli.py experiment planning` compares over seeds. The reference rows (const-vel, const-vel-yaw, ego-mlp, ego-mlp-full: "
             "ego-mlp-full gets exactly the camera+ego model's ego inputs) use no camera at all and are the open-loop sanity anchor (AD-MLP's point).")
    log.info("stage times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    return 0
