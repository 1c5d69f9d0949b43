"""The paper's experiments: train and evaluate several variants over the same data and seeds.

Each (variant, seed) is one run folder `OUT/runs/<key>/seed-<s>/` produced by the same `cli.py train`,
`cli.py evaluate` and `cli.py drive` a user runs by hand (each its own process, so training runs without the
LM code loaded). The key is the training command without its seed, so a run two experiments share (the
baseline, VLP with the full prompts and minilm) is trained once.

Results live in the repository: each finished run's evaluation outputs (eval JSON and per-sample Parquet of
the protocol, of `--protocol vad` and of the PDM score, the closed-loop drive.json / drive.routes.parquet,
experiment-times.json, config.json; never checkpoints) are committed to `RESULTS/<key>/seed-<s>/` with a
manifest of their sha256 written last (vlp/experiments/results.py; RESULTS defaults to docs/results/runs/).
A run whose committed results hold every file the invocation asks for is skipped, so the runner started on
a fresh clone continues with what is missing; `tables_only` recomputes every table and figure from RESULTS
alone. Resumable below that too: a run folder with a checkpoint but no eval is resumed. `jobs` runs that many
(variant, seed) pairs side by side, each with cpu_count / jobs torch threads. The summary is
`OUT/<experiment>/results.md` (vlp/experiments/tables.py), `results.json`, `results.png` and `paired.png`.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import platform
import shutil
import subprocess
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from vlp.eval.choices import BASELINES, DRIVE_PLANNERS
from vlp.core.bank import EMBEDDINGS_RECORD, describe_embeddings, embeddings_identity, same_embeddings
from vlp.core.contracts import VARIANTS, gets_prompt
from vlp.core.manifest import EMBEDDINGS_FORMAT, read_manifest
from vlp.core.errors import VLPError
from vlp.core.fileio import (INPUTS_LOCK_NAME, read_parquet, sha256_file, write_bytes_atomic, write_json_atomic,
                             write_parquet_atomic, writer_lock)
from vlp.core.log import get_logger, progress
from vlp.eval.stats import pdms_sample_values, scene_dependent_tokens
from vlp.eval.evaluate import EvalConfig, eval_stem, samples_path
from vlp.eval import evaluate as ev
from vlp.eval import pdms
from vlp.train.infer import predict
from vlp.experiments.launch import cli_argv, cli_env
from vlp.experiments.results import commit, has, read_committed
from vlp.experiments.tables import PDMS_METRICS, markdown, plot_bars, plot_paired, summarise  # noqa: F401 (PDMS_METRICS: the columns' names)
from vlp.model.config import VLPConfig

logger = get_logger(__name__)

DRIVE_CITIES = ("boston-seaport", "singapore-onenorth")  # the synthetic world's (vlp.eval.drive.CITIES)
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
VLP_DEFAULTS = VLPConfig()  # the VLP rows' loss settings: the config's defaults, written into their run keys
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
    vad: bool = False  # also `evaluate --protocol vad` every run: VAD's collision code (VAD_METRICS)
    drive_routes: int = 0  # closed loop: `cli.py drive` on this many held-out routes per city (0: off)
    drive_seed: int = 0  # the route draw's seed (the same routes for every row and seed: paired by route)
    jobs: int = 1  # (row, seed) runs side by side
    threads: int = 0  # torch threads of each run (0: cpu_count / jobs, or torch's default with one job)
    rows: tuple = ()  # a subset of the experiment's rows by name (empty: all)
    results: Path | None = None  # the committed results folder (None: OUT/results; the CLI's default DEFAULT_RESULTS)
    tables_only: bool = False  # read the committed results alone: no training, no evaluation, no data
    keep_going: bool = False  # a failed run does not stop the others: the tables mark it 'not run', and the invocation fails at the end naming it
    figures: bool = True  # results.png and paired.png beside the tables
    versus: str = ""  # pair every row with this row instead of its group's baseline (empty: the baselines)
    losses: str = "alp,slp"  # the VLP losses of the `lm` and `prompt-fields` rows (LOSS_LABELS names them)


# what an `lm` / `prompt-fields` row's name starts with, by its losses (`experiment --losses`): "VLP minilm" is
# ALP+SLP with minilm's targets, "+SLP random" SLP alone with the random control's (its run is the planning
# experiment's "+SLP" run when the targets are the LM's)
LOSS_LABELS = {"alp,slp": "VLP", "slp": "+SLP", "alp": "+ALP"}


def vlp_losses(losses: str) -> str:
    """`losses` in `Row.vlp`'s spelling (alp before slp); an unknown value is an error naming the allowed ones."""
    key = ",".join(sorted(x.strip() for x in losses.split(",") if x.strip()))
    if key not in LOSS_LABELS:
        raise VLPError(f"--losses {losses!r}: expected one of {', '.join(LOSS_LABELS)}")
    return key


def plan_rows(name: str, setup: Setup) -> list[Row]:
    lm = setup.lm
    losses = vlp_losses(setup.losses)
    label = LOSS_LABELS[losses]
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
            Row(f"{label} {v}", vlp=losses, variant=v, lm=lm) for v in VARIANTS]
    if name == "lm":
        found = sorted(p.parent.name for p in (setup.work / "embeddings").glob("*/manifest.json"))
        lms = list(LM_ROWS) + [m for m in found if m not in LM_ROWS]
        return [Row("baseline", vlp="none", lm=lm, baseline=True)] + [
            Row(f"{label} {m}", vlp=losses, lm=m, kind=lm_kind(m)) for m in lms]
    raise VLPError(f"unknown experiment {name!r}; experiments: {', '.join(EXPERIMENTS)}")


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name.replace("+", "plus-")).strip("_")


def run_cli(argv: list[str], log: Path, threads: int = 0) -> float:
    """`python -m cli ARGV` as a child process, its output appended to `log`; -> the child's CPU seconds
    (user + system, its own waited-for children included). A failure is a VLPError with the log's tail."""
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if threads > 0:  # torch reads these at start-up for its intra-op pool
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    with open(log, "ab") as f:
        f.write(f"\n$ python cli.py {' '.join(argv)}\n".encode())
        f.flush()
        proc = subprocess.Popen(cli_argv(argv), stdout=f, stderr=f, env=cli_env(env))
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        proc.returncode = rc = os.waitstatus_to_exitcode(status)
    if rc != 0:
        tail = log.read_text(errors="replace").strip().splitlines()[-5:]
        raise VLPError(f"`python cli.py {' '.join(argv)}` failed (exit {rc}); log {log}:\n  " + "\n  ".join(tail))
    return usage.ru_utime + usage.ru_stime


def eval_name(split: str, protocol: str) -> str:
    return eval_stem(split, EvalConfig(protocol=protocol)) + ".json"


def train_args(row: Row, setup: Setup) -> list[str]:
    """The `cli.py train` options that define a run, without its seed and folder (the run's key)."""
    args = ["--vlp", row.vlp, "--preset", setup.preset, "--train-split", row.train_split,
            "--val-split", row.eval_split]
    if row.vlp != "none":  # a baseline never reads the LM cache: one baseline for every LM and variant
        args += ["--lm", row.lm, "--variant", row.variant]
    if "slp" in row.vlp.split(","):  # SLP's bank negatives (issue 23), named so a run trained under another
        # default is not reused; the setup's --set items come after and win (--set vlp.negatives=0: in-batch only)
        args += ["--set", f"vlp.negatives={VLP_DEFAULTS.negatives}", "--set", f"vlp.negatives_for={VLP_DEFAULTS.negatives_for}"]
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


def results_dir_for(row: Row, seed: int, setup: Setup) -> Path:
    """The committed results folder of a (row, seed): RESULTS/<run key>/seed-<s>/ (vlp/experiments/results.py)."""
    run_dir = run_dir_for(row, seed, setup)
    return results_root(setup) / run_dir.parent.name / run_dir.name


def results_root(setup: Setup) -> Path:
    return Path(setup.results) if setup.results else setup.out / "results"


def long_tail_name(split: str, protocol: str) -> str:
    return f"eval-long-tail-{_slug(split)}" + ("" if protocol == "stp3" else f"-{protocol}") + ".json"


def drive_cities(row: Row) -> list[str]:
    """The locations a row's closed loop drives in: its eval split's city (`city:X`), else every city."""
    for part in row.eval_split.split("&"):
        if part.startswith("city:"):
            return [c for c in DRIVE_CITIES if c.startswith(part[len("city:"):])]
    return []


def drive_dir(row: Row, setup: Setup) -> str:
    cities = drive_cities(row)
    return f"drive-{'-'.join(cities) or 'all'}-{setup.drive_routes}x-seed{setup.drive_seed}"


def stage_files(row: Row, setup: Setup, long_tail: bool = False) -> dict:
    """{stage: the files it writes in the run folder (relative)}: `eval` (the experiment's protocol), `vad`,
    `pdms` (when the setup asks for them) and `drive` (closed loop: a trained run or a reference planner that
    `cli.py drive` has; not for long-tail)."""
    def ev(protocol):
        name = long_tail_name(row.eval_split, protocol) if long_tail else eval_name(row.eval_split, protocol)
        return name, samples_path(Path(name)).name

    out = {"eval": ev(setup.protocol)}
    if setup.vad and setup.protocol != "vad":
        out["vad"] = ev("vad")
    if setup.pdms:
        out["pdms"] = ev("pdms")
    if setup.drive_routes > 0 and not long_tail and (not row.reference or row.reference in DRIVE_PLANNERS):
        d = drive_dir(row, setup)
        out["drive"] = (f"{d}/drive.json", f"{d}/drive.routes.parquet")
    return out


def check_embeddings(folder: Path, man: dict, row: Row, setup: Setup) -> None:
    """A committed run that records its embeddings (RUN/embeddings.json, written by `train` since 2026-12-25)
    is compared with runs trained on this WORK only when this WORK's cache of its LM is the same one: the
    run key names the LM, not its vectors (e.g. minilm computed in bf16 vs fp32). A mismatch is an error
    naming both caches and the way out."""
    if not has(man, EMBEDDINGS_RECORD) or setup.work is None:
        return
    was = json.loads((folder / EMBEDDINGS_RECORD).read_text())
    lm = was.get("lm") or row.lm
    cache = setup.work / "embeddings" / str(lm) / "manifest.json"
    try:
        now = embeddings_identity(json.loads(cache.read_text()))
    except (OSError, ValueError):
        return  # not embedded yet: ensure_inputs embeds it (and the next run_one checks it)
    if not same_embeddings(was, now):
        dtype = was.get("compute_dtype")
        raise VLPError(f"{folder} was trained on {describe_embeddings(was)}, but {cache.parent} holds "
                       f"{describe_embeddings(now)}: runs on the two would be compared as if on the same vectors. "
                       f"Embed as the committed run was (`python cli.py embed --work {setup.work} --lm {lm}"
                       f"{' --dtype ' + dtype if dtype else ''} --rebuild`), or pass --results DIR for runs of your own")


_SPLIT_TOKENS: dict = {}  # (samples table, its mtime, split) -> that split's sample tokens


def split_tokens(setup: Setup, split: str) -> set | None:
    """The sample tokens of `split` in WORK's samples table (None when WORK has no tables yet)."""
    path = setup.work / "tables" / "samples.parquet" if setup.work is not None else None
    if path is None or not path.exists():
        return None
    key = (str(path.resolve()), path.stat().st_mtime_ns, split)
    if key not in _SPLIT_TOKENS:
        samples = ev.load_table(setup.work, "samples")
        rows = ev.split_rows(samples, split)
        tokens = samples.column("sample_token").to_pylist()
        _SPLIT_TOKENS[key] = {str(tokens[i]) for i in rows.tolist()}
    return _SPLIT_TOKENS[key]


def check_dataset(folder: Path, man: dict, row: Row, setup: Setup) -> None:
    """A committed run is of this WORK's dataset. The run key names the training command, not the data, so one
    results folder holds one dataset's runs: every sample that the run's committed per-sample results name must
    be in WORK's eval split. Otherwise (another dataset's results: another synthetic world, nuScenes against the
    synthetic default, a dataset of other scenes) a VLPError names the folder, the counts and `--results`."""
    rel = stage_files(row, setup)["eval"][1]  # the eval's per-sample results
    if not has(man, rel):
        return
    split = split_tokens(setup, row.eval_split)
    if split is None:
        return  # no tables yet: the run cannot start either, and says so
    tokens = set(read_parquet(folder / rel, columns=["sample_token"]).column("sample_token").to_pylist())
    foreign = tokens - split
    if foreign:
        raise VLPError(f"{folder} holds results of another dataset: {len(foreign)} of the {len(tokens)} samples its "
                       f"{rel} names are not in the {row.eval_split!r} split of {setup.work} (e.g. {sorted(foreign)[0]}). "
                       f"A results folder holds one dataset's runs (the run key names the training command, not the "
                       f"data): pass --results DIR for this dataset's")


def identity(row: Row, seed: int, setup: Setup) -> dict:
    """What names a committed run in its manifest."""
    run_dir = run_dir_for(row, seed, setup)
    return {"run": f"{run_dir.parent.name}/{run_dir.name}", "seed": seed, "reference": row.reference or None,
            "train_args": None if row.reference else train_args(row, setup), "train_split": row.train_split,
            "eval_split": row.eval_split}


def load_run(folder: Path, man: dict | None, files: dict, setup: Setup) -> dict | None:
    """One (row, seed)'s result from its committed folder (None when nothing is committed): the eval JSON of
    the protocol, with `_vad`, `_pdms` (in %), `_pdms_sd`, `_drive`, `_times` and the per-sample files where
    committed (vlp/experiments/tables.py reads them)."""
    if man is None:
        return None

    def read(rel):
        return json.loads((folder / rel).read_text())

    main, main_samples = files["eval"]
    res = read(main) if has(man, main) else {"_main_missing": True}
    if has(man, main_samples):
        res["_samples_file"] = str(folder / main_samples)
    if "vad" in files and has(man, files["vad"][0]):
        res["_vad"] = read(files["vad"][0])
        if has(man, files["vad"][1]):
            res["_vad_samples_file"] = str(folder / files["vad"][1])
    elif setup.protocol == "vad" and not res.get("_main_missing"):
        res["_vad"] = {k: v for k, v in res.items() if not k.startswith("_")}
        res["_vad_samples_file"] = res.get("_samples_file")
    if "pdms" in files and has(man, files["pdms"][0]):
        pd = read(files["pdms"][0])
        pd["pdms"] = {k: None if v is None else 100.0 * v for k, v in (pd.get("pdms") or {}).items()}
        res["_pdms"] = pd
        if has(man, files["pdms"][1]):
            res["_pdms_samples_file"] = str(folder / files["pdms"][1])
            res["_pdms_sd"] = _pdms_scene_dependent(res)
    if "drive" in files and has(man, files["drive"][0]):
        res["_drive"] = {k: v for k, v in read(files["drive"][0]).items() if k != "per_route"}
        if has(man, files["drive"][1]):
            res["_routes_file"] = str(folder / files["drive"][1])
    if has(man, "experiment-times.json"):
        res["_times"] = read("experiment-times.json")
    return res


def _pdms_scene_dependent(res: dict) -> dict:
    """The mean PDMS (%) over the scene-dependent samples (flagged in the open-loop per-sample file)."""
    if not res.get("_samples_file"):
        return {}
    only = scene_dependent_tokens(read_parquet(res["_samples_file"]).to_pydict())
    per = pdms_sample_values(read_parquet(res["_pdms_samples_file"]).to_pydict(), only)
    vals = [v["PDMS %"] for _, v in per.values() if "PDMS %" in v]
    return {"PDMS": sum(vals) / len(vals) if vals else None, "n": len(vals)}


def _complete(man: dict | None, files: dict) -> bool:
    return man is not None and all(has(man, rel) for rels in files.values() for rel in rels)


def run_one(row: Row, seed: int, setup: Setup, threads: int = 0) -> dict | None:
    """One (row, seed): read from its committed results when they hold every file the setup asks for;
    otherwise train (or resume) and evaluate what is missing, commit, and read back. With
    `setup.tables_only` nothing runs (None when nothing is committed)."""
    folder = results_dir_for(row, seed, setup)
    files = stage_files(row, setup)
    man = read_committed(folder)
    if not setup.tables_only and man is not None:
        check_dataset(folder, man, row, setup)
        check_embeddings(folder, man, row, setup)
    if setup.tables_only or _complete(man, files):
        return load_run(folder, man, files, setup)
    run_dir = run_dir_for(row, seed, setup)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with open(run_dir.parent / f"seed-{seed}.lock", "a") as lf:
        try:  # two experiments started side by side must not train the same run twice
            fcntl.flock(lf, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.info(f"experiment: {run_dir} is being trained by another process; waiting for it")
            fcntl.flock(lf, fcntl.LOCK_EX)
        man = read_committed(folder)
        if not _complete(man, files):
            made = []
            try:
                _produce(row, seed, setup, threads, files, man, made)
            finally:  # what is done is committed, also when a later stage fails (e.g. drive on a non-synthetic dataroot)
                if made:
                    commit(run_dir, folder, identity(row, seed, setup))
            man = read_committed(folder)
    return load_run(folder, man, files, setup)


def _can_evaluate(row: Row, run_dir: Path, folder: Path, man: dict | None) -> bool:
    """A reference planner always; a trained run when its checkpoint is here and is the committed run's."""
    if row.reference:
        return True
    cfg = run_dir / "config.json"
    if not (run_dir / "checkpoints" / "last.pt").exists():
        return False
    return not has(man, "config.json") or (cfg.exists() and sha256_file(cfg) == man["files"]["config.json"]["sha256"])


def _produce(row: Row, seed: int, setup: Setup, threads: int, files: dict, man: dict | None, made: list) -> None:
    """Make the stages the committed results lack, in the run folder; each stage that leaves something to
    commit is appended to `made`."""
    run_dir, folder = run_dir_for(row, seed, setup), results_dir_for(row, seed, setup)
    main_json, main_samples = files["eval"]
    if not has(man, main_json) or (not has(man, main_samples) and _can_evaluate(row, run_dir, folder, man)):
        (run_reference if row.reference else train_and_evaluate)(row, seed, setup, threads)
        made.append("eval")
    for stage in ("vad", "pdms", "drive"):
        if stage not in files or all(has(man, rel) for rel in files[stage]):
            continue
        if (run_dir / files[stage][0]).exists():
            made.append(stage)
            continue
        if not _can_evaluate(row, run_dir, folder, man):
            logger.warning(f"experiment: {folder} has no {stage} results and {run_dir} no checkpoint of that run to "
                           f"make them: its {stage} columns say 'not run' (delete {folder} to redo the run)")
            continue
        t0 = time.perf_counter()
        cpu = run_cli(stage_argv(stage, row, seed, setup), run_dir.parent / f"seed-{seed}.log", threads)
        record_time(run_dir, folder, man, stage, time.perf_counter() - t0, cpu, row, setup, threads)
        made.append(stage)


def stage_argv(stage: str, row: Row, seed: int, setup: Setup) -> list[str]:
    """The `cli.py evaluate` (vad, pdms) or `cli.py drive` command of one stage of a (row, seed)."""
    run_dir = run_dir_for(row, seed, setup)
    if stage == "drive":
        argv = ["drive", *(["--baseline", row.reference] if row.reference else ["--run", str(run_dir)]),
                "--work", str(setup.work), "--dataroot", str(setup.dataroot), "--routes", str(setup.drive_routes),
                "--seed", str(setup.drive_seed), "--out", str(run_dir / drive_dir(row, setup))]
        cities = drive_cities(row)
        return argv + (["--cities", ",".join(cities)] if cities else [])
    if row.reference:
        return ["evaluate", "--baseline", row.reference, "--work", str(setup.work), "--dataroot", str(setup.dataroot),
                "--split", row.eval_split, "--train-split", row.train_split, "--seed", str(seed), "--protocol", stage,
                "--plots", "0", "--command", _command(setup), "--out", str(run_dir)]
    return ["evaluate", "--run", str(run_dir), "--split", row.eval_split, "--protocol", stage, "--plots", "0",
            "--no-references"]


def _command(setup: Setup) -> str:
    return next((i.split("=", 1)[1] for i in setup.set_items if i.startswith("data.command=")), "gt-future")


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def record_time(run_dir: Path, folder: Path, man: dict | None, stage: str, wall: float, cpu, row: Row, setup: Setup,
                threads: int) -> None:
    """Add one stage's wall and CPU seconds to the run's experiment-times.json (format 2: per stage, with the
    CPU and what sizes the run, which `--plan` matches on)."""
    path = run_dir / "experiment-times.json"
    times = json.loads(path.read_text()) if path.exists() else (
        json.loads((folder / "experiment-times.json").read_text()) if has(man, "experiment-times.json") else {})
    times.setdefault("stages", {})[stage] = {"wall_s": wall, "cpu_s": cpu}
    if stage == "drive":
        times["stages"][stage]["routes"] = setup.drive_routes * max(1, len(drive_cities(row)) or len(DRIVE_CITIES))
    if stage == "long-tail" and "cpu" in times:  # added later, maybe elsewhere: the run's own machine stays named
        times["stages"][stage].update(threads=threads, cpu=cpu_name(), nproc=os.cpu_count())
    else:
        times.update(format=2, threads=threads, cpu=cpu_name(), nproc=os.cpu_count(), size=size_key(row, setup))
    if stage in ("train", "eval"):
        times[f"{stage}_s"] = wall  # format 1's fields
    write_json_atomic(path, times)


def size_key(row: Row, setup: Setup) -> dict:
    """What a run's compute depends on (the `--plan` estimate matches measured runs on it)."""
    return {"reference": row.reference or None, "preset": None if row.reference else setup.preset,
            "train_split": row.train_split, "eval_split": row.eval_split, "epochs": setup.epochs,
            "max_steps": setup.max_steps, "batch_size": setup.batch_size}


def run_reference(row: Row, seed: int, setup: Setup, threads: int = 0) -> None:
    """Evaluate (fitting the MLPs on the row's train split with this seed) one reference planner."""
    run_dir = run_dir_for(row, seed, setup)
    if (run_dir / eval_name(row.eval_split, setup.protocol)).exists():
        return
    t0 = time.perf_counter()
    cpu = run_cli(["evaluate", "--baseline", row.reference, "--work", str(setup.work), "--split", row.eval_split,
                   "--train-split", row.train_split, "--seed", str(seed), "--protocol", setup.protocol, "--plots", "0",
                   "--command", _command(setup), "--out", str(run_dir)], run_dir.parent / f"seed-{seed}.log", threads)
    record_time(run_dir, results_dir_for(row, seed, setup), None, "eval", time.perf_counter() - t0, cpu, row, setup,
                threads)


def train_and_evaluate(row: Row, seed: int, setup: Setup, threads: int = 0) -> None:
    """Train (or resume) and evaluate one (row, seed) in its run folder (under the caller's lock). A run whose
    eval is there with its per-sample results (or cannot be redone: no checkpoint) is left alone; one without
    per-sample results is evaluated again."""
    run_dir = run_dir_for(row, seed, setup)
    eval_path = run_dir / eval_name(row.eval_split, setup.protocol)
    if _evaluated(eval_path, run_dir):
        return
    log = run_dir.parent / f"seed-{seed}.log"
    folder = results_dir_for(row, seed, setup)
    evaluate = ["evaluate", "--run", str(run_dir), "--split", row.eval_split, "--protocol", setup.protocol,
                "--plots", "0", "--no-references"]  # the experiment's reference rows are evaluated once per seed
    if not eval_path.exists():
        train = ["train", "--dataroot", str(setup.dataroot), "--work", str(setup.work), "--out", str(run_dir),
                 "--no-progress"]
        if (run_dir / "checkpoints" / "last.pt").exists():
            train += ["--resume", *_length_args(setup)]
        else:
            train += [*train_args(row, setup), "--seed", str(seed)]
        t0 = time.perf_counter()
        cpu = run_cli(train, log, threads)
        record_time(run_dir, folder, None, "train", time.perf_counter() - t0, cpu, row, setup, threads)
    t0 = time.perf_counter()
    cpu = run_cli(evaluate, log, threads)
    record_time(run_dir, folder, None, "eval", time.perf_counter() - t0, cpu, row, setup, threads)


def ensure_inputs(rows: list[Row], setup: Setup, exp_dir: Path) -> None:
    """Prompts for every variant the rows use and embeddings for every LM (no-ops when present). Two
    experiments on one WORK (two streams of runs) take turns here, under the WORK's inputs lock: the second
    waits for the first's build-prompts / embed, which would otherwise refuse it (the WORK's writer lock)."""
    with writer_lock(setup.work, "the inputs of WORK", name=INPUTS_LOCK_NAME, wait=logger.info):
        _ensure_inputs(rows, setup, exp_dir)


def _ensure_inputs(rows: list[Row], setup: Setup, exp_dir: Path) -> None:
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


def _evaluated(eval_path: Path, run_dir: Path) -> bool:
    """The run's eval is there with its per-sample results (or cannot be redone: no checkpoint)."""
    return eval_path.exists() and (samples_path(eval_path).exists()
                                   or not (run_dir / "checkpoints" / "last.pt").exists())


def long_tail_results(rows: list[Row], setup: Setup, exp_dir: Path) -> dict:
    """Re-evaluate the planning runs on the val samples that hold an in-range long-tail agent (under the
    experiment's protocol, and vad / pdms as the setup asks), committed beside the runs' other results."""
    out = {}
    memo: dict = {}

    def tokens() -> set:  # read the tables only when a run is to be re-evaluated
        if "lt" not in memo:
            memo["lt"] = long_tail_tokens(setup)
        return memo["lt"]

    for r in rows:
        out[r.name] = []
        for seed in setup.seeds:
            folder = results_dir_for(r, seed, setup)
            files = stage_files(r, setup, long_tail=True)
            man = read_committed(folder)
            if not setup.tables_only and man is not None:
                check_dataset(folder, man, r, setup)
            if not setup.tables_only and not _complete(man, files):
                if _long_tail_run(r, seed, setup, files, man, tokens):
                    commit(run_dir_for(r, seed, setup), folder, identity(r, seed, setup))
                man = read_committed(folder)
            out[r.name].append(load_run(folder, man, files, setup))
    return out


def long_tail_tokens(setup: Setup) -> set:
    """The val sample tokens with an in-range long-tail agent (LONG_TAIL_LABELS, among the agents ALP prompts)."""
    import numpy as np

    agents = ev.load_table(setup.work, "agents")
    cols = agents.select(["sample_token", "label", "in_range"]).to_pydict()
    label = np.asarray(cols["label"], dtype=object)
    alp = gets_prompt(label, np.asarray(cols["in_range"], dtype=object)) & np.isin(label, LONG_TAIL_LABELS)
    return set(np.asarray(cols["sample_token"], dtype=object)[alp].tolist())


def _long_tail_run(r: Row, seed: int, setup: Setup, files: dict, man: dict | None, tokens) -> bool:
    """Evaluate the long-tail stages a planning run's committed results lack (`tokens()`: the long-tail samples)."""
    import numpy as np

    run_dir, folder = run_dir_for(r, seed, setup), results_dir_for(r, seed, setup)
    todo = [st for st, rels in files.items() if not all(has(man, x) for x in rels)
            and not (run_dir / rels[0]).exists()]
    if not todo:
        return any((run_dir / rels[0]).exists() for rels in files.values())
    if not _can_evaluate(r, run_dir, folder, man):
        whole = stage_files(r, setup)
        if man is not None and all(all(has(man, x) for x in whole[st]) for st in todo):
            _long_tail_derived(r, seed, setup, files, whole, man, todo, tokens)
            return False  # committed by _long_tail_derived
        if not has(man, files["eval"][0]):
            raise VLPError(f"long-tail re-evaluates the planning runs; {run_dir} has no checkpoint (and {folder} no "
                           f"long-tail results nor per-sample results of its own evaluation to restrict): run "
                           f"`python cli.py experiment planning ...` with the same --out first")
        logger.warning(f"experiment: {folder} has no long-tail {', '.join(todo)} results and no checkpoint to make them")
        return False
    t0, c0 = time.perf_counter(), time.process_time()
    pred = predict(run_dir, r.eval_split, dataroot=setup.dataroot, work=setup.work)
    lt = tokens()
    keep = np.array([t in lt for t in pred["sample_token"]])
    if not keep.any():
        raise VLPError(f"no {r.eval_split} sample holds an in-range long-tail agent ({', '.join(LONG_TAIL_LABELS)})")
    sub = {k: ([v[i] for i in np.flatnonzero(keep)] if isinstance(v, list) else
               v[keep] if isinstance(v, np.ndarray) and len(v) == len(keep) else v) for k, v in pred.items()}
    samples, agents = ev.load_table(setup.work, "samples"), ev.load_table(setup.work, "agents")
    lanes = ev.table_or_none(setup.work, "lanes")
    for st in todo:
        protocol = {"eval": setup.protocol, "vad": "vad", "pdms": "pdms"}[st]
        dataroot = pdms.dataroot_for(setup.work, setup.dataroot) if protocol == "pdms" else None
        full = ev.evaluate_predictions(sub, samples, agents, ev.EvalConfig(protocol=protocol),
                                       split=f"{r.eval_split} (long-tail samples)", lanes=lanes, dataroot=dataroot)
        cache = run_dir / files[st][0]
        write_parquet_atomic(ev.samples_path(cache), ev.sample_results(full, samples, ev.run_id(run_dir)))
        write_json_atomic(cache, ev.public(full))
    record_time(run_dir, folder, man, "long-tail", time.perf_counter() - t0, time.process_time() - c0, r, setup, 0)
    return True


def _long_tail_derived(r: Row, seed: int, setup: Setup, files: dict, whole: dict, man: dict, todo: list, tokens) -> None:
    """The long-tail stages of a run with no checkpoint here, from its committed per-sample results of the whole
    split (`ev.subset_result`: the same values a re-evaluation gives, perception aside), committed beside them."""
    import tempfile

    folder = results_dir_for(r, seed, setup)
    t0, c0 = time.perf_counter(), time.process_time()
    lt = tokens()
    split = f"{r.eval_split} (long-tail samples)"
    parent = run_dir_for(r, seed, setup).parent
    parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"{folder.name}.tmp-long-tail-", dir=parent) as tmp:
        stage = Path(tmp)
        for rel in ("config.json", "experiment-times.json"):  # the same training: commit keeps the folder's files
            if has(man, rel):
                shutil.copyfile(folder / rel, stage / rel)
        for st in todo:
            src_json, src_samples = (folder / x for x in whole[st])
            full = json.loads(src_json.read_text())
            sub, table = ev.subset_result(full, read_parquet(src_samples), lt, split, src_samples.name)
            if table.num_rows == 0:
                raise VLPError(f"no {r.eval_split} sample holds an in-range long-tail agent ({', '.join(LONG_TAIL_LABELS)})")
            write_parquet_atomic(stage / files[st][1], table)
            write_json_atomic(stage / files[st][0], sub)
        record_time(stage, folder, man, "long-tail", time.perf_counter() - t0, time.process_time() - c0, r, setup, 0)
        commit(stage, folder, identity(r, seed, setup))
    logger.info(f"experiment: {folder}: long-tail {', '.join(todo)} from its committed per-sample results")


def run_all(name: str, rows: list[Row], setup: Setup, failed: list | None = None) -> dict:
    """Every (row, seed), `setup.jobs` at a time; {row name: [eval result per seed]}. With `setup.keep_going` and
    a `failed` list, a run that fails (an Exception: VLPError, a failed stage) is appended to it as (row name,
    seed, the error's first line), its result left None, and the other runs go on; without a list to report
    it in, a failure stops the invocation as without keep_going."""
    jobs = [(r, s) for s in setup.seeds for r in rows]
    results = {r.name: [None] * len(setup.seeds) for r in rows}
    n = max(1, min(setup.jobs, len(jobs)))
    threads = setup.threads or (max(1, (os.cpu_count() or 1) // n) if n > 1 else 0)
    bar = progress(total=len(jobs), desc=f"experiment {name}", unit="run", logger=logger)
    with ThreadPoolExecutor(max_workers=n) as pool:
        pending = {pool.submit(run_one, r, s, setup, threads): (r, s) for r, s in jobs}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    r, s = pending.pop(fut)
                    try:
                        results[r.name][setup.seeds.index(s)] = fut.result()
                        bar.set_postfix_str(f"done {r.name} seed {s}")
                    except Exception as e:
                        if not setup.keep_going or failed is None:
                            raise
                        line = (str(e).strip().splitlines() or [type(e).__name__])[0]
                        failed.append((r.name, s, line))
                        logger.error(f"experiment: {r.name} seed {s} failed, the other runs go on (--keep-going): {line}")
                        bar.set_postfix_str(f"failed {r.name} seed {s}")
                    bar.update(1)
        except BaseException:
            for fut in pending:
                fut.cancel()
            raise
    bar.close()
    return results


def join_row_names(pieces, known) -> list[str]:
    """`--rows` split at its commas, with the pieces of a name that holds commas (the blind twin's) joined
    again: at each piece the longest run of pieces that spells a known name, else the piece alone."""
    pieces, out, i = [p.strip() for p in pieces], [], 0
    while i < len(pieces):
        j = next((j for j in range(len(pieces), i + 1, -1) if ", ".join(pieces[i:j]) in known), i + 1)
        out.append(", ".join(pieces[i:j]))
        i = j
    return out


def select_rows(rows: list[Row], names) -> list[Row]:
    """The rows named (in the experiment's order); an unknown name is an error listing the rows."""
    if not names:
        return rows
    known = [r.name for r in rows]
    names = join_row_names(names, known)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise VLPError(f"--rows: no row {', '.join(map(repr, unknown))}; this experiment's rows: "
                       + ", ".join(map(repr, known)))
    return [r for r in rows if r.name in set(names)]


def experiment_rows(name: str, setup: Setup) -> list[Row]:
    """The rows an invocation covers: the experiment's (or `setup.rows` of them) and, but for long-tail, the
    reference rows."""
    rows = select_rows(plan_rows(name, setup), setup.rows)
    rows = rows if name == "long-tail" else rows + reference_rows(rows)
    if setup.versus and setup.versus not in {r.name for r in rows}:
        raise VLPError(f"--versus: no row {setup.versus!r} among this invocation's rows (--rows names them): "
                       + ", ".join(repr(r.name) for r in rows))
    return rows


def run_experiment(name: str, setup: Setup) -> Path:
    """Run (or, with `setup.tables_only`, only read) every (row, seed) and write OUT/<name>/results.md, .json,
    results.png (L2 / collision per row) and paired.png (the paired differences with their intervals)."""
    rows = experiment_rows(name, setup)
    exp_dir = setup.out / name
    exp_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    failed: list = []  # --keep-going: (row, seed, error) of the runs that failed
    if name == "long-tail":
        results = long_tail_results(rows, setup, exp_dir)
    else:
        to_train = [] if setup.tables_only else [r for r in rows if not r.reference and not all(
            has(read_committed(results_dir_for(r, sd, setup)), stage_files(r, setup)["eval"][0]) for sd in setup.seeds)]
        if to_train:  # prompts and embeddings only for runs still to train (a fresh clone with every run committed needs none)
            ensure_inputs(to_train, setup, exp_dir)
        results = run_all(name, rows, setup, failed)
    summary = summarise(name, rows, results, setup)
    for r, e in zip(rows, summary["rows"]):
        e["results_dirs"] = [str(results_dir_for(r, sd, setup)) for sd in setup.seeds]
    summary["jobs"] = setup.jobs
    summary["tables_only"] = setup.tables_only
    wall = time.perf_counter() - t0
    summary["wall_s"] = wall
    write_json_atomic(exp_dir / "results.json", summary)
    write_bytes_atomic(exp_dir / "results.md", markdown(summary, setup, wall).encode())
    if setup.figures:
        plot_bars(summary, exp_dir / "results.png")
        plot_paired(summary, exp_dir / "paired.png")
    logger.info(f"wrote {exp_dir / 'results.md'}, {exp_dir / 'results.json'}, {exp_dir / 'results.png'}, "
                f"{exp_dir / 'paired.png'}")
    if failed:
        raise VLPError(f"experiment {name}: {len(failed)} run(s) failed (the tables in {exp_dir} mark them 'not run'; "
                       f"a rerun resumes them):\n  " + "\n  ".join(f"{r} seed {s}: {e}" for r, s, e in failed))
    return exp_dir


# --------------------------------------------------------------------------- sizing (`experiment ... --plan`)


def measured_times(setup: Setup) -> list[dict]:
    """Every experiment-times.json of format 2 in the run folders (OUT/runs) and the committed results."""
    found = {}
    for root in (results_root(setup), setup.out / "runs"):
        for p in sorted(Path(root).glob("*/seed-*/experiment-times.json")):
            try:
                t = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(t, dict) and t.get("format") == 2 and isinstance(t.get("stages"), dict):
                found[(p.parent.parent.name, p.parent.name)] = t  # a run folder's copy wins (it is the newer)
    return list(found.values())


def _median(xs: list) -> float:
    xs = sorted(xs)
    n = len(xs)
    return float("nan") if not n else xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def estimate(stage: str, row: Row, setup: Setup, measured: list[dict]) -> tuple[float, float, int] | None:
    """(wall s, CPU s, n measured) of one stage of one (row, seed) from the measured runs of the same size
    (`size_key`), else of the same preset or reference planner; closed loop scaled per route. None: none measured."""
    key = size_key(row, setup)
    loose = lambda t: (t.get("size") or {}).get("reference") == key["reference"] and (  # noqa: E731
        key["reference"] or (t.get("size") or {}).get("preset") == key["preset"])
    for match in (lambda t: t.get("size") == key, loose):
        got = [t["stages"][stage] for t in measured if stage in t["stages"] and match(t)]
        if not got:
            continue
        if stage == "drive":
            routes = setup.drive_routes * (len(drive_cities(row)) or len(DRIVE_CITIES))
            scale = [routes / max(1, g.get("routes") or 1) for g in got]
        else:
            scale = [1.0] * len(got)
        wall = _median([g["wall_s"] * k for g, k in zip(got, scale)])
        cpu = _median([(g.get("cpu_s") or float("nan")) * k for g, k in zip(got, scale)])
        return wall, cpu, len(got)
    return None


def _hours(s: float) -> str:
    return "unknown" if s != s else f"{s / 60:.1f} min" if s < 3600 else f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


def plan(name: str, setup: Setup) -> str:
    """What `experiment NAME` would do, without running anything: per (row, seed) what is committed and what
    is to do, and the compute it needs, from measured experiment-times.json."""
    rows = experiment_rows(name, setup)
    measured = measured_times(setup)
    long_tail = name == "long-tail"
    head = ["row", "seed", "status", "to do", "est. wall (min)", "est. CPU (min)"]
    lines, todo_wall, todo_cpu, unknown, n_done, n_todo = [], 0.0, 0.0, set(), 0, 0
    for r in rows:
        for seed in setup.seeds:
            folder, run_dir = results_dir_for(r, seed, setup), run_dir_for(r, seed, setup)
            files = stage_files(r, setup, long_tail=long_tail)
            man = read_committed(folder)
            missing = [st for st, rels in files.items() if not all(has(man, x) for x in rels)]
            if not missing:
                n_done += 1
                lines.append([r.name, str(seed), "done (committed)", "-", "-", "-"])
                continue
            status = "partly committed" if man else "not committed"
            stages = [st for st in missing if not (run_dir / files[st][0]).exists()]
            if man and has(man, files["eval"][0]) and not _can_evaluate(r, run_dir, folder, man):
                lines.append([r.name, str(seed), status, f"cannot make {', '.join(stages)}: no checkpoint here",
                              "-", "-"])
                continue
            n_todo += 1
            ckpt = (run_dir / "checkpoints" / "last.pt").exists()
            if "eval" in stages and not r.reference and not long_tail:
                stages = ["train"] + stages
                status += ", checkpoint here (resumed)" if ckpt else ""
            names = ["long-tail" if long_tail and st in ("eval", "vad", "pdms") else st for st in stages]
            wall = cpu = 0.0
            n_known = n_unknown = 0
            for st in dict.fromkeys(names):
                e = estimate(st, r, setup, measured)
                if e is None:
                    unknown.add(st if not r.reference else f"{st} ({r.reference})")
                    n_unknown += 1
                    continue
                n_known += 1
                wall, cpu = wall + e[0], cpu + e[1]
            todo_wall, todo_cpu = todo_wall + wall, todo_cpu + cpu
            # a stage nobody measured is never shown as 0 min
            est = (lambda v: "not measured" if n_unknown and not n_known else
                   f"{v / 60:.1f} + unmeasured stages" if n_unknown else f"{v / 60:.1f}")
            lines.append([r.name, str(seed), status + ("" if stages else ", outputs in the run folder to commit"),
                          ", ".join(names) or "commit", est(wall), est(cpu)])
    out = [f"experiment {name}: plan (nothing is run); results folder {results_root(setup)}, runs {setup.out / 'runs'}",
           "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(x) + " |" for x in lines]
    cpus = sorted({t.get("cpu", "?") for t in measured})
    out += ["", f"{n_done} of {n_done + n_todo} (row, seed) runs done; {n_todo} to do. Estimated compute of what is "
                f"to do, one run at a time: wall {'at least ' if unknown else ''}{_hours(todo_wall)}, CPU "
                f"{'at least ' if unknown else ''}{_hours(todo_cpu)} (medians of "
                f"{len(measured)} measured runs' experiment-times.json; measured on: {'; '.join(cpus) or 'none'})."]
    if setup.jobs > 1:
        out.append(f"With --jobs {setup.jobs} the wall time is shorter only where the machine has the cores: on 2 "
                   "cores two runs side by side gave ~1.35x the throughput of one (docs/results.md).")
    if unknown:
        out.append(f"Not in the estimate (no measured run of that kind): {', '.join(sorted(unknown))}. Measure one "
                   f"with `python cli.py experiment {name} ... --rows baseline --seeds 1` (the same options), then "
                   "plan again.")
    return "\n".join(out) + "\n"
