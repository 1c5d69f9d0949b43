"""The main job end to end on the embedded default: synthetic data -> prompts -> `minilm`
embeddings -> train with VLP -> evaluate. Each stage runs as its own `cli.py` process, as a
user would run them, so training runs without the LM code loaded."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from data.errors import VLPError

ROOT = Path(__file__).resolve().parent.parent


def add_arguments(p):
    p.add_argument("--out", default="out/demo", help="folder for the dataset, WORK and the run (default out/demo)")
    p.add_argument("--scenes", type=int, default=12, help="synthetic scenes (both cities together)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lm", default="minilm")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--vlp", default="alp,slp")


def _stage(title: str, argv: list[str]) -> float:
    print(f"\n== {title}: python cli.py {' '.join(argv)}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    rc = subprocess.call([sys.executable, str(ROOT / "cli.py"), *argv], cwd=ROOT)
    if rc != 0:
        raise VLPError(f"demo stage {title!r} failed with exit code {rc} (command: python cli.py {' '.join(argv)})")
    return time.perf_counter() - t0


def run(args) -> int:
    out = Path(args.out)
    dataroot, work, run_dir = out / "dataroot", out / "work", out / f"run-{args.vlp.replace(',', '+')}"
    times = {}
    if not (dataroot / "v1.0-synth" / "scene.json").exists():
        times["synth"] = _stage("synth", ["synth", "--out", str(dataroot), "--scenes", str(args.scenes), "--seed", str(args.seed)])
    times["build-prompts"] = _stage("build-prompts", ["build-prompts", "--dataroot", str(dataroot), "--work", str(work)])
    times["embed"] = _stage("embed", ["embed", "--work", str(work), "--lm", args.lm])
    train = ["train", "--dataroot", str(dataroot), "--work", str(work), "--lm", args.lm, "--vlp", args.vlp,
             "--preset", args.preset, "--epochs", str(args.epochs), "--seed", str(args.seed), "--out", str(run_dir)]
    if (run_dir / "checkpoints" / "last.pt").exists():
        train.append("--resume")
    times["train"] = _stage("train", train)
    times["evaluate"] = _stage("evaluate", ["evaluate", "--run", str(run_dir), "--split", "val"])
    print("\nstage times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()), file=sys.stderr)
    return 0
