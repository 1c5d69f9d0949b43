"""`cli.py evaluate`: open-loop planning (L2 / collision), BEV IoU, params and latency.

    python cli.py evaluate --run RUN --split val                      # a trained run -> RUN/eval-val.json
    python cli.py evaluate --run RUN --split val --protocol uniad     # -> RUN/eval-val-uniad.json
    python cli.py evaluate --run RUN --split val --protocol vad       # -> RUN/eval-val-vad.json (VAD's code exactly)
    python cli.py evaluate --checkpoint RUN/checkpoints/best.pt --split val   # -> RUN/eval-val-best.json
    python cli.py evaluate --baseline const-vel --work WORK --split val   # -> WORK/baselines/const-vel/eval-val.json
    python cli.py evaluate --baseline ego-mlp --work WORK --split val --train-split train
    python cli.py evaluate --run RUN --split val --compare WORK/baselines/ego-mlp/eval-val.json
    python cli.py evaluate --run RUN --split val --protocol pdms      # NAVSIM's PDM score -> RUN/eval-val-pdms.json
    python cli.py evaluate --baseline pdm-ref --work WORK --split val --protocol pdms   # also gt, const-vel, ego-mlp

Beside each JSON: `<stem>.samples.parquet`, one row per sample and step (L2, collision and curb
indicators, scene and city); `python cli.py sql --work WORK --results RUN "SELECT ... FROM results"`.

`--compare` adds saved eval results (JSON files) to the printed table and the horizon plot,
e.g. the baseline run's and the reference baselines' (compare like with like: same split and
protocol; a mismatch is an error).
"""
from __future__ import annotations

import argparse

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_folder
from vlp.eval.choices import BASELINES, PDMS_BASELINES, PROTOCOLS


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--run", help="a trained run folder (RUN/config.json, RUN/checkpoints/); its checkpoints/last.pt "
                                   "unless --checkpoint names another")
    src.add_argument("--baseline", choices=BASELINES + PDMS_BASELINES,
                     help="a reference planner instead of a run: constant velocity (straight / with yaw rate), "
                          "the ego-status MLP (AD-MLP style: status + command, trained on --train-split), "
                          "ego-mlp-full (the same MLP fed every ego input camera+ego gets: status, command, CAN bus, "
                          "2 s past trajectory, the previous keyframe's CAN bus), the GT future itself (gt) or the "
                          "PDM score's PDM-Closed-like reference planner (pdm-ref: map, route, object futures)")
    p.add_argument("--checkpoint", metavar="PATH",
                   help="a checkpoint file to evaluate (e.g. RUN/checkpoints/best.pt or epoch-003.pt; sealed, checked "
                        "before use); its run is the folder above checkpoints/ unless --run says otherwise; outputs "
                        "are named after it (eval-<split>...-<name>.json), so the final checkpoint's eval stays")
    p.add_argument("--split", default="val", help="split spec (val, city:singapore, val&city:boston, ...); default val")
    p.add_argument("--protocol", choices=PROTOCOLS, default="stp3",
                   help="stp3 (default, ST-P3/VAD averaging with our symmetric collision rule: each horizon averages "
                        "its steps; samples without a full future excluded), uniad (the value at each horizon's "
                        "step; masked steps count 0) or vad (VAD's own code reproduced, quirks included: lidar "
                        "positions, its two grids with truncation, obstacles by nuScenes category index; for "
                        "numbers that stand beside published ones) or pdms (NAVSIM v1.1's PDM score, non-reactive: "
                        "the plan tracked at 10 Hz, NC, DAC, TTC, EP, comfort; reads the dataroot's map expansion)")
    p.add_argument("--ego-centre-x", type=float, default=None, metavar="M",
                   help="pdms only: the ego footprint's centre ahead of the ego pose (default 1.44 m, nuScenes' rear "
                        "axle as every metric here; the synthetic world's pose is its body centre: 0)")
    p.add_argument("--rotate-footprint", action=argparse.BooleanOptionalAction, default=None,
                   help="turn the ego footprint with the planned heading (the trajectory's tangent): the default of "
                        "stp3 and uniad; --no-rotate-footprint keeps it axis-aligned (VAD's box, the default and only "
                        "rule of --protocol vad)")
    p.add_argument("--plots", type=int, default=6, metavar="N", help="BEV pictures of N samples (0: no PNGs); default 6")
    p.add_argument("--work", help="WORK folder with tables/ (default for --run: the run's data.work)")
    p.add_argument("--dataroot", help="nuScenes-format dataroot (images; maps for --protocol pdms and pdm-ref) (default: "
                                      "the run's data.dataroot, for baselines the one the tables were built from)")
    p.add_argument("--batch-size", type=int, default=8, help="inference batch size for --run; default 8")
    p.add_argument("--train-split", default="train", help="split the ego-mlp baseline is fit on; default train")
    p.add_argument("--seed", type=int, default=0, help="ego-mlp init / shuffling seed; default 0")
    p.add_argument("--command", choices=("gt-future", "route"), default="gt-future",
                   help="the command the MLP baselines are given: gt-future (VAD's rule on the GT future, the default) "
                        "or route (the synthetic route's turn at its next junction; a run's own config decides for --run)")
    p.add_argument("--out", help="output folder for --baseline (default WORK/baselines/<name>)")
    p.add_argument("--references", action=argparse.BooleanOptionalAction, default=True,
                   help="with --run: also evaluate the reference planners (const-vel, const-vel-yaw, ego-mlp, "
                        "ego-mlp-full; the MLPs fit on the run's train split with its seed) on the same split and "
                        "metrics, as rows of the table and `references` in the JSON (default on; --no-references)")
    p.add_argument("--compare", nargs="+", default=[], metavar="EVAL_JSON",
                   help="saved eval results to show side by side (table and horizon plot)")


def run(args: argparse.Namespace) -> int:
    from vlp.eval import evaluate as ev

    if args.checkpoint and args.baseline:
        raise VLPError("--checkpoint evaluates a trained run's checkpoint; it does not go with --baseline")
    if not (args.run or args.checkpoint or args.baseline):
        raise VLPError("evaluate needs --run RUN, --checkpoint PATH or --baseline NAME")
    if args.plots < 0:
        raise VLPError("--plots must be >= 0")
    if args.ego_centre_x is not None and args.protocol != "pdms":
        raise VLPError("--ego-centre-x applies to --protocol pdms only")
    cfg = ev.EvalConfig(protocol=args.protocol, rotate_footprint=args.rotate_footprint, plots=args.plots,
                        ego_centre_x=args.ego_centre_x)
    compare = [ev.load_result(p) for p in args.compare]
    for path, (name, r) in zip(args.compare, compare):
        if r.get("protocol") != cfg.protocol or bool(r.get("rotate_footprint")) != cfg.rotated:
            raise VLPError(f"--compare {path}: protocol {r.get('protocol')} rotate_footprint={r.get('rotate_footprint')} "
                           f"differs from this evaluation's ({cfg.protocol}, rotate_footprint={cfg.rotated})")
        if r.get("split") != args.split:
            raise VLPError(f"--compare {path}: split {r.get('split')!r} differs from --split {args.split!r}")
    if args.run or args.checkpoint:
        res = ev.evaluate_run(args.run, args.split, work=args.work, dataroot=args.dataroot, cfg=cfg,
                              batch_size=args.batch_size, compare=compare, checkpoint=args.checkpoint,
                              references=args.references)
    else:
        if not args.work:
            raise VLPError("--baseline needs --work (the folder with tables/)")
        from vlp.eval.baselines import EgoMLPConfig

        if args.out is not None:
            check_output_folder(args.out)
        res = ev.evaluate_baseline(args.baseline, args.work, args.split, out=args.out, train_split=args.train_split,
                                   cfg=cfg, mlp_cfg=EgoMLPConfig(seed=args.seed), compare=compare, command=args.command,
                                   dataroot=args.dataroot)
    print(ev.format_table([(res["name"], res), *(res.get("references") or {}).items(), *compare]))
    if res.get("params_equal_baseline") is not None:
        same = "equal" if res["params_equal_baseline"] else "NOT equal"
        print(f"inference parameters {res['n_params']} vs {res['n_params_without_vlp']} for the preset without VLP: {same}")
    for key, path in res["files"].items():
        print(f"wrote {path}")
    return 0
