"""`cli.py experiment NAME`: the paper's comparisons, same data and seeds, mean +- std.

    python cli.py experiment planning --dataroot D --work W --out runs/exp --seeds 3
    python cli.py experiment new-city ...        # train Boston -> test Singapore, and the reverse
    python cli.py experiment prompt-fields ...   # VLP with each prompt field group dropped
    python cli.py experiment lm ...              # VLP with minilm, mpnet, random, shuffled:minilm, fields (+ other caches)
    python cli.py experiment long-tail ...       # the planning runs on samples with long-tail agents
    python cli.py experiment planning ... --quick  # a smoke run: 1 seed, a few steps

The default benchmark dataset is `python cli.py synth --out D --scenes 44 --val-scenes 16 --seed 0`
(both cities, 400x225 camera JPEGs: 1,760 keyframes; 28 train scenes = 1,120 train samples, 16 val
scenes = 640 val samples). It is sized for evidence: the tables' 95 % intervals resample val *scenes*
(frames of a scene are not independent), and 16 scenes (the former 36-scene default had 8) make them
meaningful at the same training cost (as many train samples, 1,120, so the same optimizer steps; only
evaluation doubles). `planning` on the former 36-scene dataset took 1 h 41 min on 2 cores with
--jobs 2 (docs/results.md). `bash bench/experiments.sh` runs the whole sequence; SCENES=N for more.

Every table gives, per row, the paired difference to its baseline (same sample, same seed) with a
95 % interval from a scene-clustered bootstrap pooling the seeds and its p-value (vlp/eval/stats.py),
and the curb collision rate (Curb%) beside L2 and Col%.

Every table also carries `--protocol vad`'s L2 / collision (VAD's own metric code), the PDM score and its
sub-scores (`evaluate --protocol pdms`), the closed-loop driving score, route completion and success rate
on held-out routes (`cli.py drive`, `--drive-routes` per city; paired by route), per-class AP / IoU, the
per-seed block and the runs' wall and CPU time; a column that was not run says so ("not run"), never 0.

Results live in the repository: each finished run's evaluation outputs (not its checkpoints) are committed
to `--results` (default docs/results/runs/<run key>/seed-<s>/, with a manifest of sha256s written last).
Rerun the same command, on this machine or on a fresh clone, and every run whose results are committed is
skipped; the rest run. `--tables-only` recomputes every table and figure from that folder alone (no data,
no training); `--plan` prints the runs it would do, those already done, and the compute they need (from
the measured experiment-times.json). Runs the experiments share (baseline, VLP full/minilm) are trained
once. `--jobs 2` runs two trainings side by side.

    python cli.py experiment planning --dataroot D --work W --out out/exp --seeds 5 --plan
    python cli.py experiment planning --dataroot D --work W --out out/exp --seeds 5 --jobs 2
    python cli.py experiment planning --dataroot D --work W --out out/exp --seeds 5 --tables-only
"""
from __future__ import annotations

import argparse

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_folder
from vlp.eval.choices import L2_PROTOCOLS
from vlp.experiments.results import DEFAULT_RESULTS
from vlp.model.config import REGIMES, option_ranges

# the options handed to every `train` run take the config fields' ranges (vlp/model/config.py RANGES)
OPTION_RANGES = option_ranges({"--epochs": "train.epochs", "--max-steps": "train.max_steps",
                               "--batch-size": "train.batch_size"})
OPTION_RANGES.update({"--drive-routes": (0, None, False), "--drive-seed": (0, None, False)})  # 0 routes: off


def seed_list(text: str) -> tuple:
    """--seeds: "N" -> (0, ..., N-1); "a,b,..." -> those seeds, in order, each once; "a," -> seed a alone."""
    try:
        if "," not in text:
            n = int(text)
            if n < 1:
                raise ValueError
            return tuple(range(n))
        seeds = tuple(int(x) for x in text.split(",") if x.strip())  # "3,": seed 3 alone
        if not seeds:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seeds >= 1 or a list like 1,2; got {text!r}") from None
    if min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"seeds must be >= 0 and each listed once; got {text!r}")
    return seeds


def _regime_items(args) -> list[str]:
    """--regime NAME as `--set model.*` items (vlp.model.config.REGIMES)."""
    if not getattr(args, "regime", None):
        return []

    return [f"model.{k}={str(v).lower()}" for k, v in REGIMES[args.regime].items()]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from vlp.experiments.experiment import EXPERIMENTS

    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = __doc__.split("\n", 1)[1]
    p.add_argument("name", choices=EXPERIMENTS)
    p.add_argument("--dataroot", help="nuScenes-format dataroot (images); not needed by --tables-only and --plan")
    p.add_argument("--work", help="WORK folder (tables, prompts, embeddings); not needed by --tables-only and --plan")
    p.add_argument("--out", required=True, help="experiments folder: OUT/<name>/results.md; runs go to OUT/runs/<key>/seed-<s>/ "
                        "(shared by the experiments that train the same thing)")
    p.add_argument("--lm", default="minilm", help="LM of the VLP rows (default minilm)")
    p.add_argument("--seeds", type=seed_list, default=(0, 1, 2),
                   help="N: seeds 0..N-1 (default 3); or a comma-separated list (e.g. 1,2: the tables of those "
                        "seeds alone, with --tables-only; 3, for seed 3 alone)")
    p.add_argument("--preset", default="small", help="model preset; default small")
    p.add_argument("--epochs", type=int, help="training epochs (default: the preset's)")
    p.add_argument("--max-steps", type=int, help="stop each training after N steps")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--protocol", choices=L2_PROTOCOLS, default="stp3",
                   help="evaluation protocol of every run (cli.py evaluate --protocol); default stp3")
    p.add_argument("--pdms", action=argparse.BooleanOptionalAction, default=True,
                   help="also score every run with NAVSIM's PDM score (evaluate --protocol pdms): PDMS, NC, DAC, "
                        "TTC, EP and C columns (default on; --no-pdms)")
    p.add_argument("--vad", action=argparse.BooleanOptionalAction, default=True,
                   help="also evaluate every run with VAD's own collision code (evaluate --protocol vad) (default on)")
    p.add_argument("--drive-routes", type=int, default=5, metavar="N",
                   help="closed loop: `cli.py drive` every run on N held-out routes per city (the eval split's city "
                        "for new-city); driving score, route completion, success rate columns (default 5; 0: off)")
    p.add_argument("--drive-seed", type=int, default=0, help="seed of the closed-loop route draw (default 0)")
    p.add_argument("--results", default=None, metavar="DIR",
                   help="the committed results folder (default docs/results/runs in this checkout; with --quick "
                        "OUT/quick/results)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--tables-only", action="store_true",
                      help="recompute every table and figure from --results alone: nothing is trained or evaluated; "
                           "runs without committed results say 'not run'")
    what.add_argument("--plan", action="store_true",
                      help="print the runs it would do, which are already done, and the compute estimate; run nothing")
    p.add_argument("--regime", choices=list(REGIMES),
                   help="the model's inputs for every run (default: the preset's, camera+ego); part of the runs' keys")
    p.add_argument("--set", dest="set_items", action="append", default=[], metavar="KEY=VALUE",
                   help="config override passed to every training run (repeatable)")
    p.add_argument("--jobs", type=int, default=1,
                   help="runs side by side, each with cpu_count/JOBS torch threads (default 1; on a 2-core CPU "
                        "--jobs 2 gives ~1.35x the throughput of one 2-thread run)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="torch threads of each run (default: cpu_count / --jobs; torch's own default with --jobs 1); "
                        "recorded in experiment-times.json")
    p.add_argument("--rows", help="only these rows, comma-separated names as in the table (e.g. "
                   "'baseline,VLP no-traj'); the summary then covers them alone")
    p.add_argument("--versus", default="", metavar="ROW",
                   help="pair every row with this row instead of its group's baseline (e.g. 'VLP minilm': does a "
                        "control do as well as the LM?); the row must be among the experiment's (or --rows') rows")
    p.add_argument("--losses", default="alp,slp", metavar="LOSSES",
                   help="the VLP losses of the lm and prompt-fields rows: alp,slp (default; rows 'VLP minilm', ...), "
                        "slp ('+SLP minilm', '+SLP random', ...) or alp ('+ALP ...'): is SLP's gain alone the language?")
    p.add_argument("--keep-going", action="store_true",
                   help="a run that fails does not stop the others: the tables mark it 'not run' and the command "
                        "exits 2 at the end, naming each failed run and its error (a rerun resumes them)")
    p.add_argument("--quick", action="store_true", help="smoke run: 1 seed, tiny preset, 4 steps per run")


def run(args) -> int:
    from pathlib import Path

    from vlp.experiments.experiment import Setup, plan, run_experiment

    if args.jobs < 1:
        raise VLPError("--jobs must be >= 1")
    if not (args.tables_only or args.plan) and not (args.dataroot and args.work):
        raise VLPError(f"experiment {args.name}: --dataroot and --work are needed to run (not for --tables-only or --plan)")
    if args.drive_routes < 0:
        raise VLPError(f"--drive-routes must be >= 0, got {args.drive_routes}")
    setup = Setup(dataroot=Path(args.dataroot or "."), work=Path(args.work or "."), out=check_output_folder(args.out), lm=args.lm,
                  seeds=args.seeds, preset=args.preset, epochs=args.epochs, max_steps=args.max_steps,
                  batch_size=args.batch_size, set_items=_regime_items(args) + args.set_items, protocol=args.protocol,
                  pdms=args.pdms, vad=args.vad, drive_routes=args.drive_routes, drive_seed=args.drive_seed,
                  jobs=args.jobs, threads=args.threads or 0, rows=tuple(n.strip() for n in (args.rows or "").split(",") if n.strip()),
                  tables_only=args.tables_only, versus=args.versus.strip(),
                  losses=args.losses, keep_going=args.keep_going)
    if args.quick:
        setup.seeds, setup.preset, setup.max_steps, setup.epochs = (0,), "tiny", 4, 1
        setup.out = setup.out / "quick"
        setup.drive_routes = min(setup.drive_routes, 1)
    setup.results = Path(args.results) if args.results else (setup.out / "results" if args.quick else DEFAULT_RESULTS)
    if args.plan:
        print(plan(args.name, setup), end="")
        return 0
    exp_dir = run_experiment(args.name, setup)
    print((exp_dir / "results.md").read_text(), end="")  # the result table, on stdout
    return 0
