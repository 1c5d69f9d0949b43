"""`cli.py train`: train the camera-to-BEV driving model, optionally with ALP/SLP from the cache.

    python cli.py train --dataroot D --work W --lm minilm --vlp alp,slp --preset small --out RUN
    torchrun --nproc_per_node=2 cli.py train ...        (data parallel; gloo on CPU, NCCL on CUDA)

    python cli.py train --config my_run.json --dataroot D --work W --out RUN   (as VAD's tools/train.py CONFIG)

Config precedence: defaults <- --preset file <- --config file <- these flags <- --set section.key=value.
A --config file is JSON nested as the presets are (`{"model": {...}, "train": {...}, "vlp": {...}}`),
listing only what it changes; RUN/config.json records its path and sha256 (`_run.config_file`).
With --resume the run's saved config is used; only --epochs/--max-steps/--device (and
--dataroot/--work/--lm to point at moved files) may change it, as flags or with --set, and so may
the settings that do not change what is trained (`RESUME_FREE`: threads, workers, logging, caches);
any other difference is refused, naming each key with the run's value and the one given.
--out must be a folder (new or existing), never empty; one `train` at a time writes a RUN
(`vlp.core.fileio.writer_lock`): a second into the same --out is refused with the first one's pid.
"""
from __future__ import annotations

import argparse

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_folder
from vlp.model import config as C
from vlp.model.config import DEVICES, PRECISIONS, REGIMES, VLP_MODES

# the options that set a config field are range-checked as they are parsed against the field's range
# (vlp/model/config.py RANGES); cli.py reads OPTION_RANGES
OPTION_RANGES = C.option_ranges({"--epochs": "train.epochs", "--max-steps": "train.max_steps",
                                 "--batch-size": "train.batch_size", "--seed": "train.seed", "--history": "model.history"})


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", help="nuScenes-format dataroot (images)")
    p.add_argument("--work", help="WORK folder with tables/, prompts/, embeddings/")
    p.add_argument("--lm", help="LM whose embedding cache to use (default minilm), or a control: random, "
                   "shuffled:<lm>, fields (made by `cli.py embed --lm ...`)")
    p.add_argument("--vlp", choices=[*VLP_MODES, "slp,alp"], metavar="|".join(VLP_MODES),
                   help="VLP losses (default alp,slp)")
    p.add_argument("--preset", default="small", help="tiny | small | base (vlp/model/presets/*.json); default small")
    p.add_argument("--config", metavar="PATH",
                   help="a JSON file of config changes over the preset, nested as the presets are "
                        "({\"model\": {...}, \"train\": {...}, \"vlp\": {...}}); flags and --set override it")
    p.add_argument("--out", required=True, help="run folder: config.json, metrics.jsonl, checkpoints/")
    p.add_argument("--epochs", type=int, help="epochs the cosine schedule spans (default from the preset)")
    p.add_argument("--max-steps", type=int, help="stop after N optimizer steps (the schedule still spans --epochs)")
    p.add_argument("--batch-size", type=int, help="samples per process per step")
    p.add_argument("--seed", type=int, help="model init, data order and dropout (default 0)")
    p.add_argument("--train-split", help="split spec, e.g. train, city:boston, train&city:singapore")
    p.add_argument("--val-split", help="split spec for evaluation (recorded in the config)")
    p.add_argument("--variant", help="prompt variant (default full)")
    p.add_argument("--skip-missing", action="store_true", default=None, help="drop samples with a missing image file (counted)")
    p.add_argument("--resume", action="store_true", help="continue RUN from checkpoints/last.pt exactly")
    p.add_argument("--device", choices=DEVICES, help="default cpu (the base preset: cuda)")
    p.add_argument("--regime", choices=list(REGIMES),
                   help="camera+ego (default: the hosts' inputs: CAN bus into the BEV, ego status into the planner, "
                        "history aligned by the ego poses) or camera-only (nothing derived from the ego poses)")
    p.add_argument("--history", type=int, help="previous keyframes fused into the BEV (model.history)")
    p.add_argument("--precision", choices=list(PRECISIONS),
                   help="autocast precision (default auto: bf16 where the device runs it natively)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the sha256 check of the embedding shards as the text bank reads them (default: checked)")
    p.add_argument("--set", dest="set_items", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config field, e.g. --set model.bev_channels=64 (repeatable)")


# config keys a resumed run may change (as flags or --set): paths, the length of the run, and what does
# not change the state it trains (threads, workers, logging, caches, the device)
RESUME_FREE = {"data": {"dataroot", "work", "lm", "skip_missing", "cache_images", "image_cache"},
               "train": {"epochs", "max_steps", "device", "num_workers", "threads", "log_every", "tensorboard",
                         "compile"}}


def resume_differences(saved: dict, cfg: dict) -> list[str]:
    """'section.key (the run has A, given B)' for each config key that differs and may not change on resume."""
    out = []
    for section, fields in cfg.items():
        for key, value in fields.items():
            old = saved.get(section, {}).get(key)
            if key in RESUME_FREE.get(section, ()) or old == value:
                continue
            out.append(f"{section}.{key} (the run has {old!r}, given {value!r})")
    return out


def _changes(args, saved=None) -> dict:
    """The flags given, as config changes. With `saved` (resume), a flag may only repeat the saved value,
    except the ones that do not change the run (paths, the LM id, epochs/max-steps, device)."""
    flags = {
        "data": {"dataroot": args.dataroot, "work": args.work, "lm": args.lm, "variant": args.variant,
                 "train_split": args.train_split, "val_split": args.val_split, "skip_missing": args.skip_missing},
        "vlp": {"mode": {"slp,alp": "alp,slp"}.get(args.vlp, args.vlp)},
        "train": {"epochs": args.epochs, "max_steps": args.max_steps, "batch_size": args.batch_size,
                  "seed": args.seed, "device": args.device, "precision": getattr(args, "precision", None)},
        "model": {"history": getattr(args, "history", None)},
    }
    regime = getattr(args, "regime", None)
    if regime:
        flags["model"].update(REGIMES[regime])
    changes = {s: {k: v for k, v in f.items() if v is not None} for s, f in flags.items()}
    if saved is not None:
        bad = [f"--{k.replace('_', '-')} {v} (the run has {getattr(getattr(saved, s), k)})"
               for s, f in changes.items() for k, v in f.items()
               if k not in RESUME_FREE.get(s, ()) and getattr(getattr(saved, s), k) != v]
        if bad:
            raise VLPError(f"--resume continues {args.out} with its saved config; these options differ from it: {', '.join(bad)}")
    return changes


def run(args) -> int:
    import os
    from pathlib import Path

    out = check_output_folder(args.out)
    source = None
    if args.resume:
        from vlp.train.train import load_run_config

        if args.config:
            raise VLPError(f"--config applies to a new run; --resume continues {out} with its saved config "
                           f"(it may change only {', '.join(f'{s}.{k}' for s, ks in RESUME_FREE.items() for k in sorted(ks))})")
        cfg = load_run_config(out)
        saved = cfg.to_dict()
        C.apply(cfg, _changes(args, saved=cfg), source="option")
        if args.set_items:
            C.apply(cfg, C.parse_set(args.set_items), source="--set")
            bad = resume_differences(saved, cfg.to_dict())
            if bad:
                raise VLPError(f"--resume continues {out} with its saved config; --set changes {', '.join(bad)}: "
                               f"only {', '.join(f'{s}.{k}' for s, ks in RESUME_FREE.items() for k in sorted(ks))} may "
                               f"change on resume (train a new run with --out NEW_RUN for the others)")
    else:
        cfg = C.build(args.preset, _changes(args), args.set_items, config_file=args.config)
        source = {"preset": args.preset,
                  "config_file": C.config_file_source(args.config) if args.config else None,
                  "set": list(args.set_items)}
    for field in ("dataroot", "work"):
        if not getattr(cfg.data, field):
            raise VLPError(f"--{field} is required")
    from vlp.train.train import train

    summary = train(cfg, out, resume=args.resume, progress=not args.no_progress, verify_cache=not args.no_verify,
                    source=source)
    if os.environ.get("RANK", "0") != "0":
        return 0
    terms = "  ".join(f"{k}={v:.4f}" for k, v in summary["losses"].items() if k.startswith("loss"))
    print(f"done: step {summary['step']}/{summary['total_steps']}  {terms}\ncheckpoint: {summary['checkpoint']}")
    return 0
