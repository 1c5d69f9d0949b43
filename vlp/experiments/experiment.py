"""The paper's experiments: train and evaluate several variants over the same data and seeds.

Each (variant, seed) is one run folder `OUT/runs/<key>/seed-<s>/` produced by the same `cli.py train`
and `cli.py evaluate` a user runs by hand (each its own process, so training runs without the LM code
loaded). The key is the training command without its seed, so a run two experiments share (the
baseline, VLP with the full prompts and minilm) is trained once. Resumable: a run whose eval JSON
exists is not retrained (one without its per-sample results, from before they existed, is evaluated
again), a run with a checkpoint but no eval is resumed. `jobs` runs that many
(variant, seed) pairs side by side, each with cpu_count / jobs torch threads. The summary is
`OUT/<experiment>/results.md` (mean +- std over seeds, the change vs the baseline row in %, and the
paired difference's 95 % scene-bootstrap interval and p-value, `vlp/eval/stats.py`),
`results.json` (with each row's run folders), and `results.png`.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import subprocess
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from vlp.eval.choices import BASELINES
from vlp.core.contracts import VARIANTS, gets_prompt
from vlp.core.manifest import EMBEDDINGS_FORMAT, read_manifest
from vlp.core.errors import VLPError
from vlp.core.fileio import read_parquet, write_bytes_atomic, write_json_atomic, write_parquet_atomic
from vlp.core.log import get_logger, progress
from vlp.eval.stats import N_BOOT, paired_interval, per_sample_values
from vlp.eval.evaluate import EvalConfig, eval_stem, samples_path
from vlp.eval import evaluate as ev
from vlp.train.infer import predict
from vlp.experiments.launch import cli_argv, cli_env

logger = get_logger(__name__)

EXPERIMENTS = ("planning", "new-city", "prompt-fields", "lm", "long-tail")
LONG_TAIL_LABELS = ("construction_vehicle", "bus", "motorcycle", "bicycle", "trailer")
# `lm`: two pretrained LMs and the controls (pipeline/controls.py); any other cache in WORK adds a row
LM_ROWS = ("minilm", "mpnet", "random", "shuffled:minilm", "fields")


def lm_kind(lm: str) -> str:
    """What an `lm` row's targets are, as its table row names it."""
    if lm == "random":
        return "control: random vector per text"
    if lm.startswith("shuffled:"):
        return f"control: {lm.split(':', 1)[1]} vectors shuffled within kind"
    if lm == "fields":
        return "control: prompt fields, no LM"
    return "pretrained LM"


@dataclass
class Row:
    name: str  # the table row / run folder name
    vlp: str = "alp,slp"  # none | slp | alp | alp,slp
    lm: str = "minilm"
    variant: str = "full"
    train_split: str = "train"
    eval_split: str = "val"
    group: str = ""  # rows of one group share a baseline (e.g. one direction of new-city)
    baseline: bool = False
    kind: str = ""  # what the row's targets are (experiment lm: pretrained LM or which control)
    sets: tuple = ()  # `--set` items of this row's training (part of its run key), e.g. the blind twin's model.images=false
    reference: str = ""  # a reference planner (vlp.eval.baselines.BASELINES) evaluated instead of a trained run


# The reference rows every planning table carries (issue 19), evaluated per seed through the same metrics and
# split as the trained rows (`cli.py evaluate --baseline`): no camera at all.
REFERENCES = BASELINES
BLIND_TWIN = "baseline, blind twin (images zeroed)"


def reference_rows(rows: list[Row]) -> list[Row]:
    """One row per reference planner for each (group, train split, eval split) of `rows`, in its group."""
    out, seen = [], set()
    for r in rows:
        key = (r.group, r.train_split, r.eval_split)
        if key in seen or r.reference:
            continue
        seen.add(key)
        for ref in REFERENCES:
            out.append(Row(f"{r.group} {ref}" if r.group else ref, vlp="none", train_split=r.train_split,
                           eval_split=r.eval_split, group=r.group, kind="reference, no camera", reference=ref))
    return out


@dataclass
class Setup:
    dataroot: Path
    work: Path
    out: Path
    lm: str = "minilm"
    seeds: tuple = (0, 1, 2)
    preset: str = "small"
    epochs: int | None = None
    max_steps: int | None = None
    batch_size: int | None = None
    set_items: list = field(default_factory=list)
    protocol: str = "stp3"
    pdms: bool = False  # also `evaluate --protocol pdms` every run: PDMS columns (PDMS_METRICS)
    jobs: int = 1  # (row, seed) runs side by side
    rows: tuple = ()  # a subset of the experiment's rows by name (empty: all)


def plan_rows(name: str, setup: Setup) -> list[Row]:
    lm = setup.lm
    if name == "planning" or name == "long-tail":
        rows = [Row("baseline", vlp="none", lm=lm, baseline=True), Row("+SLP", vlp="slp", lm=lm),
                Row("+ALP", vlp="alp", lm=lm), Row("+ALP+SLP (VLP)", vlp="alp,slp", lm=lm)]
        if name == "planning":  # the same network and training with the images zeroed: the images' share
            rows.append(Row(BLIND_TWIN, vlp="none", lm=lm, sets=("model.images=false",), kind="blind twin"))
        return rows
    if name == "new-city":
        rows = []
        for src, dst in (("boston", "singapore"), ("singapore", "boston")):
            g = f"{src}->{dst}"
            for vlp, label in (("none", "baseline"), ("alp,slp", "VLP")):
                rows.append(Row(f"{g} {label}", vlp=vlp, lm=lm, train_split=f"train&city:{src}",
                                eval_split=f"city:{dst}", group=g, baseline=vlp == "none"))
        return rows
    if name == "prompt-fields":
        return [Row("baseline", vlp="none", lm=lm, baseline=True)] + [
            Row(f"VLP {v}", variant=v, lm=lm) for v in VARIANTS]
    if name == "lm":
        found = sorted(p.parent.name for p in (setup.work / "embeddings").glob("*/manifest.json"))
        lms = list(LM_ROWS) + [m for m in found if m not in LM_ROWS]
        return [Row("baseline", vlp="none", lm=lm, baseline=True)] + [
            Row(f"VLP {m}", lm=m, kind=lm_kind(m)) for m in lms]
    raise VLPError(f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}")


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("+", "plus-")).strip("_")


def run_cli(argv: list[str], log: Path, threads: int = 0) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if threads > 0:  # torch reads these at start-up for its intra-op pool
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    with open(log, "ab") as f:
        f.write(f"\n$ python cli.py {' '.join(argv)}\n".encode())
        f.flush()
        rc = subprocess.call(cli_argv(argv), stdout=f, stderr=f, env=cli_env(env))
    if rc != 0:
        tail = log.read_text(errors="replace").strip().splitlines()[-5:]
        raise VLPError(f"`python cli.py {' '.join(argv)}` failed (exit {rc}); log {log}:\n  " + "\n  ".join(tail))


def eval_name(split: str, protocol: str) -> str:
    return eval_stem(split, EvalConfig(protocol=protocol)) + ".json"


def train_args(row: Row, setup: Setup) -> list[str]:
    """The `cli.py train` options that define a run, without its seed and folder (the run's key)."""
    args = ["--vlp", row.vlp, "--preset", setup.preset, "--train-split", row.train_split,
            "--val-split", row.eval_split]
    if row.vlp != "none":  # a baseline never reads the LM cache: one baseline for every LM and variant
        args += ["--lm", row.lm, "--variant", row.variant]
    if setup.batch_size:
        args += ["--batch-size", str(setup.batch_size)]
    for item in list(setup.set_items) + list(row.sets):
        args += ["--set", item]
    return args + _length_args(setup)


def _length_args(setup: Setup) -> list[str]:
    """--epochs / --max-steps: part of a run's key, and passed again on --resume."""
    args = []
    if setup.epochs:
        args += ["--epochs", str(setup.epochs)]
    if setup.max_steps:
        args += ["--max-steps", str(setup.max_steps)]
    return args


def run_dir_for(row: Row, seed: int, setup: Setup) -> Path:
    if row.reference:  # a reference planner's evaluation (fit on the row's train split for the MLPs)
        extra = [i for i in setup.set_items if i.startswith("data.command=")]
        key = hashlib.sha256(json.dumps([row.reference, row.train_split, *extra]).encode()).hexdigest()[:10]
        return setup.out / "runs" / f"ref-{row.reference}_{_slug(row.train_split)}-{key}" / f"seed-{seed}"
    args = train_args(row, setup)
    key = hashlib.sha256(json.dumps(args).encode()).hexdigest()[:10]
    name = f"{row.vlp.replace(',', '-')}" + ("" if row.vlp == "none" else f"_{row.lm}_{row.variant}")
    return setup.out / "runs" / f"{_slug(name + '_' + row.train_split)}-{key}" / f"seed-{seed}"


def run_reference(row: Row, seed: int, setup: Setup, threads: int = 0) -> dict:
    """Evaluate (fitting the MLPs on the row's train split with this seed) one reference planner; cached."""
    run_dir = run_dir_for(row, seed, setup)
    eval_path = run_dir / eval_name(row.eval_split, setup.protocol)
    if eval_path.exists():
        return _with_samples(json.loads(eval_path.read_text()), eval_path)
    command = next((i.split("=", 1)[1] for i in setup.set_items if i.startswith("data.command=")), "gt-future")
    run_cli(["evaluate", "--baseline", row.reference, "--work", str(setup.work), "--split", row.eval_split,
          "--train-split", row.train_split, "--seed", str(seed), "--protocol", setup.protocol, "--plots", "0",
          "--command", command, "--out", str(run_dir)], run_dir.parent / f"seed-{seed}.log", threads)
    return _with_samples(json.loads(eval_path.read_text()), eval_path)


def run_one(row: Row, seed: int, setup: Setup, threads: int = 0) -> dict:
    """Train (or resume) and evaluate one (row, seed); return the eval result (with `setup.pdms`, the PDM
    score's result under `_pdms`, in %)."""
    res = run_reference(row, seed, setup, threads) if row.reference else _run_one(row, seed, setup, threads)
    if setup.pdms:
        run_dir = run_dir_for(row, seed, setup)
        path = run_dir / eval_name(row.eval_split, "pdms")
        if not path.exists():
            if row.reference:
                argv = ["evaluate", "--baseline", row.reference, "--work", str(setup.work), "--dataroot",
                        str(setup.dataroot), "--split", row.eval_split, "--train-split", row.train_split, "--seed",
                        str(seed), "--protocol", "pdms", "--plots", "0", "--out", str(run_dir)]
            else:
                argv = ["evaluate", "--run", str(run_dir), "--split", row.eval_split, "--protocol", "pdms"]
            run_cli(argv, run_dir.parent / f"seed-{seed}.log", threads)
        pd = json.loads(path.read_text())
        pd["pdms"] = {k: None if v is None else 100.0 * v for k, v in (pd.get("pdms") or {}).items()}
        res["_pdms"] = pd
    return res


def _run_one(row: Row, seed: int, setup: Setup, threads: int = 0) -> dict:
    run_dir = run_dir_for(row, seed, setup)
    eval_path = run_dir / eval_name(row.eval_split, setup.protocol)
    if _evaluated(eval_path, run_dir):
        return _with_samples(json.loads(eval_path.read_text()), eval_path)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    lock = run_dir.parent / f"seed-{seed}.lock"
    with open(lock, "a") as lf:
        try:  # two experiments started side by side must not train the same run twice
            fcntl.flock(lf, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.info(f"experiment: {run_dir} is being trained by another process; waiting for it")
            fcntl.flock(lf, fcntl.LOCK_EX)
        if _evaluated(eval_path, run_dir):
            return _with_samples(json.loads(eval_path.read_text()), eval_path)
        log = run_dir.parent / f"seed-{seed}.log"
        evaluate = ["evaluate", "--run", str(run_dir), "--split", row.eval_split, "--protocol", setup.protocol,
                    "--plots", "0", "--no-references"]  # the experiment's reference rows are evaluated once per seed
        if eval_path.exists():  # evaluated before per-sample results existed: evaluate the checkpoint again
            run_cli(evaluate, log, threads)
            return _with_samples(json.loads(eval_path.read_text()), eval_path)
        t0 = time.perf_counter()
        train = ["train", "--dataroot", str(setup.dataroot), "--work", str(setup.work), "--out", str(run_dir),
                 "--no-progress"]
        if (run_dir / "checkpoints" / "last.pt").exists():
            train += ["--resume", *_length_args(setup)]
        else:
            train += [*train_args(row, setup), "--seed", str(seed)]
        run_cli(train, log, threads)
        t_train = time.perf_counter() - t0
        run_cli(evaluate, log, threads)
        res = _with_samples(json.loads(eval_path.read_text()), eval_path)
        times = {"train_s": t_train, "eval_s": time.perf_counter() - t0 - t_train, "threads": threads}
        write_json_atomic(run_dir / "experiment-times.json", times)
        return res


def ensure_inputs(rows: list[Row], setup: Setup, exp_dir: Path) -> None:
    """Prompts for every variant the rows use and embeddings for every LM (no-ops when present)."""
    variants = {r.variant for r in rows} | {"full"}
    man = setup.work / "prompts" / "manifest.json"
    if man.exists():  # keep the variants already rendered (another experiment's): asking for fewer rebuilds
        try:
            variants |= set(json.loads(man.read_text()).get("inputs", {}).get("variants", []))
        except (OSError, ValueError):
            pass  # unreadable: build-prompts itself says what is wrong with it
    variants = sorted(variants)
    log = exp_dir / "inputs.log"
    run_cli(["build-prompts", "--dataroot", str(setup.dataroot), "--work", str(setup.work),
          "--variants", ",".join(variants)], log)
    # a shuffled:<lm> control permutes <lm>'s cache: embed the LMs first
    for lm in sorted({r.lm for r in rows if r.vlp != "none"}, key=lambda m: (m.startswith("shuffled:"), m)):
        manifest = setup.work / "embeddings" / lm / "manifest.json"
        if not manifest.exists():
            run_cli(["embed", "--work", str(setup.work), "--lm", lm], log)
        elif len(variants) > 1:  # new variants' texts only; keep the cache's compute dtype (part of its key)
            dtype = read_manifest(manifest, "embeddings", EMBEDDINGS_FORMAT, f"rerun `cli.py embed --work {setup.work} "
                                  f"--lm {lm} --rebuild`").get("compute_dtype", "fp32")
            run_cli(["embed", "--work", str(setup.work), "--lm", lm, "--dtype", dtype], log)


METRICS = [("L2 1s", ("L2", "1s")), ("L2 2s", ("L2", "2s")), ("L2 3s", ("L2", "3s")), ("L2 avg", ("L2", "avg")),
           ("Col% 1s", ("col", "1s")), ("Col% 2s", ("col", "2s")), ("Col% 3s", ("col", "3s")),
           ("Col% avg", ("col", "avg")),
           ("Curb% 1s", ("curb", "1s")), ("Curb% 2s", ("curb", "2s")), ("Curb% 3s", ("curb", "3s")),
           ("L2 avg scene-dep.", ("scene_dependent", "L2", "avg")), ("Col% avg scene-dep.", ("scene_dependent", "col", "avg"))]
PDMS_METRICS = [(f"{k} %", ("_pdms", "pdms", k)) for k in ("PDMS", "NC", "DAC", "TTC", "EP", "C")]  # Setup.pdms
INTERVAL_METRICS = ("L2 avg", "Col% avg", "Curb% avg")  # paired scene-bootstrap intervals (vlp/eval/stats.py)


def _evaluated(eval_path: Path, run_dir: Path) -> bool:
    """The run's eval is there with its per-sample results (or cannot be redone: no checkpoint)."""
    return eval_path.exists() and (samples_path(eval_path).exists()
                                   or not (run_dir / "checkpoints" / "last.pt").exists())


def _with_samples(res: dict, eval_path: Path) -> dict:
    """An eval result with the path of its per-sample results (absent for results of format 1)."""
    p = samples_path(eval_path)
    if p.exists():
        res["_samples_file"] = str(p)
    return res


def _per_sample(res: dict | None, protocol: str):
    """`vlp.eval.stats.per_sample_values` of a result's per-sample file, or None without one."""
    if not res or not res.get("_samples_file"):
        return None

    return per_sample_values(read_parquet(res["_samples_file"]).to_pydict(), protocol)


def _get(res: dict, path: tuple):
    v = res
    for k in path:
        v = v.get(k) if isinstance(v, dict) else None
    return None if v is None else float(v)


def _mean_std(vals: list) -> tuple[float, float]:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return float("nan"), float("nan")
    m = sum(vals) / len(vals)
    s = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return m, s


def summarise(name: str, rows: list[Row], results: dict, setup: Setup, extra_metrics=()) -> dict:
    metrics = METRICS + list(extra_metrics)
    summary = {"experiment": name, "protocol": setup.protocol, "seeds": list(setup.seeds), "rows": []}
    regimes = sorted({x.get("regime") for r in rows if not r.reference for x in results[r.name] if x and x.get("regime")})
    summary["command"] = sorted({x.get("command") or "gt-future" for r in rows if not r.reference
                                 for x in results[r.name] if x}) or ["gt-future"]
    summary["regime"] = " / ".join(regimes) or "unknown"
    base_by_group = {r.group: r.name for r in rows if r.baseline}
    for r in rows:
        per_seed = results[r.name]
        entry = {"name": r.name, "kind": r.kind, "vlp": r.vlp, "lm": r.lm, "variant": r.variant, "train_split": r.train_split,
                 "eval_split": r.eval_split, "n_evaluated": [x.get("n_evaluated") for x in per_seed], "metrics": {}}
        for label, path in metrics:
            m, s = _mean_std([_get(x, path) for x in per_seed])
            entry["metrics"][label] = {"mean": m, "std": s, "per_seed": [_get(x, path) for x in per_seed]}
        summary["rows"].append(entry)
    by_name = {e["name"]: e for e in summary["rows"]}
    per_sample = {r.name: [_per_sample(x, setup.protocol) for x in results[r.name]] for r in rows}
    for r, e in zip(rows, summary["rows"]):
        base_name = base_by_group.get(r.group, "")
        if base_name and base_name != r.name:
            e["paired_ci"] = {m: paired_interval(per_sample[r.name], per_sample[base_name], m)
                              for m in INTERVAL_METRICS}
        base = by_name.get(base_by_group.get(r.group, ""))
        for label, _ in metrics:
            b = base["metrics"][label]["mean"] if base else float("nan")
            v = e["metrics"][label]["mean"]
            e["metrics"][label]["change_pct"] = (100.0 * (v - b) / b) if base and b and math.isfinite(b) else None
            if base and base is not e:  # same seed, same data: the per-seed difference removes the seed's share
                d = [x - y for x, y in zip(e["metrics"][label]["per_seed"], base["metrics"][label]["per_seed"])
                     if x is not None and y is not None and math.isfinite(x) and math.isfinite(y)]
                dm, ds = _mean_std(d)
                e["metrics"][label]["paired_delta"] = {"mean": dm, "std": ds, "n": len(d)}
    return summary


def markdown(summary: dict, setup: Setup, wall_s: float) -> str:
    rows = summary["rows"]
    labels = list(rows[0]["metrics"]) if rows else []
    head = ["row", "train", "eval", *labels, "change L2 avg", "change Col avg", "paired d L2 avg (m)",
            "paired d Col avg (%)", *(h for m in INTERVAL_METRICS for h in (f"d {m} 95% CI", f"p {m}"))]
    lines = [f"# Experiment `{summary['experiment']}`", "",
             f"Regime {summary.get('regime', 'unknown')} (vlp.model.config.regime_of); "
             f"protocol {summary['protocol']}; seeds {summary['seeds']}; preset {setup.preset}; "
             f"dataroot `{setup.dataroot}`; wall time of this invocation {wall_s / 60:.1f} min "
             f"(--jobs {summary.get('jobs', 1)}); the runs' own train + eval time, summed over runs (a run shared "
             f"with another experiment counts here too): {summary.get('run_s', 0.0) / 60:.1f} min. "
             "Values are mean +- std over seeds "
             "(a single seed shows its value alone); "
             "changes are relative to the group's baseline row (negative is better); a paired d is the "
             "mean +- std over seeds of (row - baseline) with the same seed. "
             "A `d ... 95% CI` is the interval of the mean paired difference (row - baseline, the same sample "
             "and seed) from a scene-clustered bootstrap pooling the seeds: each of "
             f"{N_BOOT} replicates draws the eval split's scenes with replacement and keeps every frame of a "
             "drawn scene, for every seed, together (frames of a scene are not independent); the interval is "
             "the 2.5 / 97.5 percentiles, `p` the two-sided bootstrap p-value of no difference "
             "(vlp/eval/stats.py). Curb% is the share of planned steps whose ego footprint crosses a road "
             "boundary (BEV-Planner's curb collision rate; vlp/eval/curb.py).", "",
             f"Driving command of the trained rows: {', '.join(summary.get('command', ['gt-future']))} "
             "(gt-future = VAD's rule on the GT future's last point, the default, as VAD / UniAD / VLP evaluate; "
             "`--set data.command=route` gives the synthetic route's turn at its next junction, known before the "
             "ego gets there). Reference rows (" + ", ".join(REFERENCES) + ") see no camera: constant velocity "
             "(straight / with yaw rate), the status + command MLP, and the same MLP fed every ego input "
             "camera+ego gets (ego-mlp-full); the blind twin is the baseline's network and training with every "
             "image zeroed. `scene-dep.` columns: the scene-dependent split (the samples whose GT 3 s future "
             "brakes, starts, stops or turns; vlp.eval.metrics.departs_from_constant_velocity).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in rows:
        cells = [e["name"] + (f" ({e['kind']})" if e.get("kind") else ""), f"`{e['train_split']}`", f"`{e['eval_split']}`"]
        for label in labels:
            m = e["metrics"][label]
            n_ok = sum(v is not None and math.isfinite(v) for v in m["per_seed"])
            if label == "params":  # the inference model's: the same for every seed
                cells.append("n/a" if not math.isfinite(m["mean"]) else f"{m['mean']:,.0f}")
                continue
            cells.append("n/a" if not math.isfinite(m["mean"]) else
                         f"{m['mean']:.3f} +- {m['std']:.3f}" if n_ok > 1 else f"{m['mean']:.3f}")
        for label in ("L2 avg", "Col% avg"):
            c = e["metrics"].get(label, {}).get("change_pct")
            cells.append("-" if c is None else f"{c:+.1f} %")
        for label in ("L2 avg", "Col% avg"):
            d = e["metrics"].get(label, {}).get("paired_delta")
            cells.append("-" if not d or not d["n"] else f"{d['mean']:+.3f}" if d["n"] == 1 else
                         f"{d['mean']:+.3f} +- {d['std']:.3f}")
        for label in INTERVAL_METRICS:
            ci = (e.get("paired_ci") or {}).get(label)
            ok = ci is not None and math.isfinite(ci["lo"])
            cells += [f"{ci['mean']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]" if ok else "-",
                      f"{ci['p']:.3f}" if ok else "-"]
        lines.append("| " + " | ".join(cells) + " |")
    n_eval = {e["name"]: e["n_evaluated"] for e in rows}
    scenes = {ci["n_clusters"] for e in rows for ci in (e.get("paired_ci") or {}).values() if ci}
    if scenes:
        lines += ["", "Scenes resampled by the bootstrap: " + ", ".join(str(n) for n in sorted(scenes)) + "."
                  + (" With fewer than 10 scenes the intervals are too narrow to trust (a bootstrap sees only the "
                     "scenes it has)." if min(scenes) < 10 else "")]
    lines += ["", "Samples evaluated per seed: " + "; ".join(f"{k}: {v}" for k, v in n_eval.items()), ""]
    if len(summary["seeds"]) > 1:
        seeds = summary["seeds"]
        lines += ["Per seed:", "", "| row | " + " | ".join(f"L2 avg s{s}" for s in seeds) + " | "
                  + " | ".join(f"Col% avg s{s}" for s in seeds) + " |", "|" + "---|" * (1 + 2 * len(seeds))]
        for e in rows:
            vals = [v for label in ("L2 avg", "Col% avg") for v in e["metrics"][label]["per_seed"]]
            lines.append(f"| {e['name']} | " + " | ".join("n/a" if v is None else f"{v:.3f}" for v in vals) + " |")
        lines.append("")
    return "\n".join(lines)


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["rows"]
    names = [e["name"] for e in rows]
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.6 * len(rows)), 4))
    for ax, label, unit in ((axes[0], "L2 avg", "m"), (axes[1], "Col% avg", "%")):
        m = [e["metrics"][label]["mean"] for e in rows]
        s = [e["metrics"][label]["std"] for e in rows]
        ax.bar(range(len(rows)), m, yerr=s, capsize=4, color=["#888" if "baseline" in n else "#3a7" for n in names])
        for i, e in enumerate(rows):
            for v in e["metrics"][label]["per_seed"]:
                if v is not None:
                    ax.plot(i, v, "k.", ms=4)
        ax.set_xticks(range(len(rows)), names, rotation=30, ha="right")
        ax.set_ylabel(f"{label} ({unit})")
        ax.set_title(f"{label} (bars: mean +- std; dots: seeds)", fontsize=10)
    fig.suptitle(f"experiment {summary['experiment']} ({summary['protocol']}, seeds {summary['seeds']})")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def long_tail_results(rows: list[Row], setup: Setup, exp_dir: Path) -> dict:
    """Re-evaluate the planning runs on the val samples that hold an in-range long-tail agent."""
    import numpy as np

    samples = ev.load_table(setup.work, "samples")
    agents_full = ev.load_table(setup.work, "agents")
    lanes = ev.table_or_none(setup.work, "lanes")
    cols = agents_full.select(["sample_token", "label", "in_range"]).to_pydict()
    label = np.asarray(cols["label"], dtype=object)
    alp = gets_prompt(label, np.asarray(cols["in_range"], dtype=object)) & np.isin(label, LONG_TAIL_LABELS)
    lt = set(np.asarray(cols["sample_token"], dtype=object)[alp].tolist())
    out = {}
    for r in rows:
        out[r.name] = []
        for seed in setup.seeds:
            run_dir = run_dir_for(r, seed, setup)
            proto = "" if setup.protocol == "stp3" else f"-{setup.protocol}"
            cache = run_dir / f"eval-long-tail-{_slug(r.eval_split)}{proto}.json"
            if cache.exists():
                out[r.name].append(_with_samples(json.loads(cache.read_text()), cache))
                continue
            if not (run_dir / "checkpoints" / "last.pt").exists():
                raise VLPError(f"long-tail re-evaluates the planning runs; {run_dir} has no checkpoint: run "
                               f"`python cli.py experiment planning ...` with the same --out first")
            pred = predict(run_dir, r.eval_split, dataroot=setup.dataroot, work=setup.work)
            keep = np.array([t in lt for t in pred["sample_token"]])
            if not keep.any():
                raise VLPError(f"no {r.eval_split} sample holds an in-range long-tail agent ({', '.join(LONG_TAIL_LABELS)})")
            sub = {k: ([v[i] for i in np.flatnonzero(keep)] if isinstance(v, list) else
                       v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else v) for k, v in pred.items()}
            full = ev.evaluate_predictions(sub, samples, agents_full, ev.EvalConfig(protocol=setup.protocol),
                                           split=f"{r.eval_split} (long-tail samples)", lanes=lanes)

            write_parquet_atomic(ev.samples_path(cache), ev.sample_results(full, samples, ev.run_id(run_dir)))
            res = ev.public(full)
            write_json_atomic(cache, res)
            out[r.name].append(_with_samples(res, cache))
    return out


def run_all(name: str, rows: list[Row], setup: Setup) -> dict:
    """Every (row, seed), `setup.jobs` at a time; {row name: [eval result per seed]}."""
    jobs = [(r, s) for s in setup.seeds for r in rows]
    results = {r.name: [None] * len(setup.seeds) for r in rows}
    n = max(1, min(setup.jobs, len(jobs)))
    threads = max(1, (os.cpu_count() or 1) // n) if n > 1 else 0
    bar = progress(total=len(jobs), desc=f"experiment {name}", unit="run", logger=logger)
    with ThreadPoolExecutor(max_workers=n) as pool:
        pending = {pool.submit(run_one, r, s, setup, threads): (r, s) for r, s in jobs}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    r, s = pending.pop(fut)
                    results[r.name][setup.seeds.index(s)] = fut.result()
                    bar.set_postfix_str(f"done {r.name} seed {s}")
                    bar.update(1)
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
    bar.close()
    return results


def select_rows(rows: list[Row], names) -> list[Row]:
    """The rows named (in the experiment's order); an unknown name is an error listing the rows."""
    if not names:
        return rows
    known = [r.name for r in rows]
    unknown = [n for n in names if n not in known]
    if unknown:
        raise VLPError(f"--rows: no row {', '.join(map(repr, unknown))}; this experiment's rows: "
                       + ", ".join(map(repr, known)))
    return [r for r in rows if r.name in set(names)]


def run_experiment(name: str, setup: Setup) -> Path:
    rows = select_rows(plan_rows(name, setup), setup.rows)
    exp_dir = setup.out / name
    exp_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    extra = ()
    if name == "long-tail":
        results = long_tail_results(rows, setup, exp_dir)
        extra = [(f"IoU {c}", ("iou", c)) for c in ("vehicle", "pedestrian")]
    else:
        ensure_inputs(rows, setup, exp_dir)
        rows = rows + reference_rows(rows)
        results = run_all(name, rows, setup)
        if name == "planning":
            extra = [(f"IoU {c}", ("iou", c)) for c in ("vehicle", "pedestrian", "divider")] + [
                ("params", ("n_params",)), ("ms/sample", ("latency_ms",))]
    if setup.pdms and name != "long-tail":
        extra = list(extra) + PDMS_METRICS
    summary = summarise(name, rows, results, setup, extra)
    run_s = 0.0
    for r, e in zip(rows, summary["rows"]):
        e["run_dirs"] = [str(run_dir_for(r, sd, setup)) for sd in setup.seeds]
        for d in e["run_dirs"]:
            t = Path(d) / "experiment-times.json"
            if t.exists():
                tt = json.loads(t.read_text())
                run_s += tt.get("train_s", 0.0) + tt.get("eval_s", 0.0)
    summary["run_s"] = run_s  # train + eval time of the runs, whichever invocation (or experiment) trained them
    summary["jobs"] = setup.jobs
    wall = time.perf_counter() - t0
    summary["wall_s"] = wall
    write_json_atomic(exp_dir / "results.json", summary)
    md = markdown(summary, setup, wall)
    write_bytes_atomic(exp_dir / "results.md", md.encode())
    plot(summary, exp_dir / "results.png")
    logger.info(f"wrote {exp_dir / 'results.md'}, {exp_dir / 'results.json'}, {exp_dir / 'results.png'}")
    return exp_dir
