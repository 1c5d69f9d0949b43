"""Two runs trained with different settings, paired sample by sample: what an experiment's table does for its
rows, for runs that no single experiment holds (e.g. a `--set` item that changes every row's key).

    .venv/bin/python scripts/pair_runs.py A B [--seeds 0,1] [--split val]

A and B are run folders as `cli.py experiment` commits them (docs/results/runs/<key>, holding seed-<s>/) or
one seed's folder (a `cli.py train` + `evaluate` run with its eval-<split>.json). For each seed both have,
the per-sample results (`eval-<split>.samples.parquet`, the stp3 protocol's; `-pdms` for PDMS) are paired by
sample token; the table gives each side's mean over the pooled samples and A - B with the scene-clustered
bootstrap 95 % interval and p-value (`vlp.eval.stats.cluster_bootstrap`, the experiment tables' own), on the
split and on its scene-dependent part. Every file is read with its integrity checks.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's packages (vlp, data), as bench/ does

from vlp.core.errors import VLPError  # noqa: E402
from vlp.core.fileio import read_parquet  # noqa: E402
from vlp.eval.stats import (cluster_bootstrap, paired_values, pdms_sample_values, per_sample_values,  # noqa: E402
                            scene_dependent_tokens)

METRICS = [("L2 avg", "L2 avg (m)", 3, "main"), ("L2 avg", "L2 scene-dep. (m)", 3, "sd"),
           ("Col% avg", "Col% avg", 2, "main"), ("PDMS %", "PDMS", 2, "pdms"), ("PDMS %", "PDMS scene-dep.", 2, "pdms-sd")]


def seed_folders(run: Path, seeds) -> dict:
    """{seed: folder} of a run: its seed-<s>/ folders, or the folder itself as seed -1 when it is one seed's."""
    run = Path(run)
    if not run.is_dir():
        raise VLPError(f"{run}: no such run folder")
    found = {int(p.name.split("-", 1)[1]): p for p in run.glob("seed-*") if p.name.split("-", 1)[1].isdigit()}
    if not found:
        return {-1: run}
    return {s: p for s, p in found.items() if seeds is None or s in seeds}


def sample_values(folder: Path, split: str) -> dict:
    """{"main" | "sd" | "pdms" | "pdms-sd": per-sample values} of one seed's folder (absent sources left out)."""
    main = folder / f"eval-{split}.samples.parquet"
    if not main.is_file():
        raise VLPError(f"{folder}: no eval-{split}.samples.parquet (evaluate the run on {split!r} first)")
    t = read_parquet(main).to_pydict()
    out = {"main": per_sample_values(t, "stp3"), "sd": per_sample_values(t, "stp3", scene_dependent=True)}
    pdms = folder / f"eval-{split}-pdms.samples.parquet"
    if pdms.is_file():
        p = read_parquet(pdms).to_pydict()
        out["pdms"] = pdms_sample_values(p)
        out["pdms-sd"] = pdms_sample_values(p, only=scene_dependent_tokens(t))
    return out


def table(run_a: Path, run_b: Path, seeds=None, split: str = "val") -> str:
    fa, fb = seed_folders(run_a, seeds), seed_folders(run_b, seeds)
    if -1 in fa or -1 in fb:  # one seed's folder pairs with one seed of the other side
        if len(fa) != 1 or len(fb) != 1:
            raise VLPError(f"{run_a if -1 in fa else run_b} is one seed's folder: pick the other side's seed with --seeds")
        fa, fb = {0: next(iter(fa.values()))}, {0: next(iter(fb.values()))}
    common = sorted(set(fa) & set(fb))
    if not common:
        raise VLPError(f"{run_a} (seeds {sorted(fa)}) and {run_b} (seeds {sorted(fb)}) have no seed in common")
    va = {s: sample_values(fa[s], split) for s in common}
    vb = {s: sample_values(fb[s], split) for s in common}
    lines = [f"A = {run_a}", f"B = {run_b}", f"seeds {', '.join(str(s) for s in common)}, split {split!r}, "
             "stp3 protocol; A - B paired by sample, scene-clustered bootstrap 95 % interval", "",
             "| metric | n samples | scenes | A | B | A - B [95 %] | p |", "|---|---|---|---|---|---|---|"]
    for metric, label, d, source in METRICS:
        xa, xb, scenes, _ = paired_values([va[s].get(source) for s in common], [vb[s].get(source) for s in common],
                                          metric)  # the experiment tables' pairing (vlp.eval.stats.paired_interval)
        if not len(xa):
            continue
        ci = cluster_bootstrap(xa - xb, scenes)
        lines.append(f"| {label} | {len(xa)} | {ci['n_clusters']} | {xa.mean():.{d}f} | {xb.mean():.{d}f} | "
                     f"{ci['mean']:+.{d}f} [{ci['lo']:+.{d}f}, {ci['hi']:+.{d}f}] | {ci['p']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path, help="run A (docs/results/runs/<key> or one seed's folder)")
    ap.add_argument("b", type=Path, help="run B, the reference: the table gives A - B")
    ap.add_argument("--seeds", help="comma-separated seeds (default: every seed both have)")
    ap.add_argument("--split", default="val", help="the evaluated split (default val)")
    args = ap.parse_args(argv)
    seeds = {int(s) for s in args.seeds.split(",")} if args.seeds else None
    try:
        print(table(args.a, args.b, seeds, args.split), end="")
    except VLPError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
