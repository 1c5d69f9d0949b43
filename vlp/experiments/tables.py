"""The experiment tables: every row's metrics over seeds, the paired differences to its baseline with their
scene- (or route-) clustered bootstrap intervals, the per-seed block, the runs' time, and the figure.

Input: per row, one result per seed (`vlp.experiments.experiment.load_run`): the open-loop eval JSON of the
experiment's protocol with, where they were run, `_vad` (the same under `--protocol vad`), `_pdms` (the PDM
score, in %), `_pdms_sd` (its mean on the scene-dependent split), `_drive` (the closed-loop summary),
`_times` (experiment-times.json) and the per-sample files (`_samples_file`, `_vad_samples_file`,
`_pdms_samples_file`, `_routes_file`). A result of None (the run has no committed results) or one without a
source says **not run** in every cell that source feeds; a value the source holds as null (e.g. a reference
planner's perception) says **n/a**. Never 0.
"""
from __future__ import annotations

import math
from pathlib import Path

from vlp.core.fileio import read_parquet
from vlp.eval.choices import BASELINES
from vlp.eval.metrics import OCC_CLASSES
from vlp.eval.plots import plot_paired_differences
from vlp.eval.stats import (N_BOOT, paired_interval, pdms_sample_values, per_sample_values, route_values,
                            scene_dependent_tokens)

NOT_RUN, NA = "not run", "n/a"
H = ("1s", "2s", "3s")
METRICS = ([(f"L2 {h}", ("L2", h)) for h in (*H, "avg")] + [(f"Col% {h}", ("col", h)) for h in (*H, "avg")]
           + [(f"Curb% {h}", ("curb", h)) for h in (*H, "avg")]
           + [("L2 avg scene-dep.", ("scene_dependent", "L2", "avg")),
              ("Col% avg scene-dep.", ("scene_dependent", "col", "avg")),
              ("Curb% avg scene-dep.", ("scene_dependent", "curb", "avg")),
              ("params", ("n_params",)), ("ms/sample", ("latency_ms",))])
VAD_METRICS = ([(f"L2 {h} vad", ("_vad", "L2", h)) for h in (*H, "avg")]
               + [(f"Col% {h} vad", ("_vad", "col", h)) for h in (*H, "avg")]
               + [("L2 avg vad scene-dep.", ("_vad", "scene_dependent", "L2", "avg")),
                  ("Col% avg vad scene-dep.", ("_vad", "scene_dependent", "col", "avg"))])
PDMS_METRICS = [(f"{k} %", ("_pdms", "pdms", k)) for k in ("PDMS", "NC", "DAC", "TTC", "EP", "C")] + [
    ("PDMS % scene-dep.", ("_pdms_sd", "PDMS"))]
DRIVE_METRICS = [("DS", ("_drive", "driving_score")), ("RC %", ("_drive", "route_completion")),
                 ("success %", ("_drive", "success_rate"))]
PERCEPTION_METRICS = ([(f"AP {c}", ("occupancy", c, "ap")) for c in OCC_CLASSES]
                      + [(f"IoU {c}", ("iou", c)) for c in OCC_CLASSES])
ALL_METRICS = METRICS + VAD_METRICS + PDMS_METRICS + DRIVE_METRICS + PERCEPTION_METRICS
# the paired bootstrap intervals: (column label, per-sample source, value name in that source)
INTERVALS = (("L2 avg", "main", "L2 avg"), ("Col% avg", "main", "Col% avg"), ("Curb% avg", "main", "Curb% avg"),
             ("L2 avg scene-dep.", "main-sd", "L2 avg"), ("Col% avg scene-dep.", "main-sd", "Col% avg"),
             ("L2 avg vad", "vad", "L2 avg"), ("Col% avg vad", "vad", "Col% avg"),
             ("PDMS %", "pdms", "PDMS %"), ("PDMS % scene-dep.", "pdms-sd", "PDMS %"),
             ("DS", "drive", "DS"), ("success %", "drive", "success %"))
INTERVAL_METRICS = tuple(label for label, _, _ in INTERVALS)
SOURCE_OF_KEY = {"_vad": "vad", "_pdms": "pdms", "_pdms_sd": "pdms", "_drive": "drive"}


def value(res: dict | None, path: tuple):
    """(value or None, status) of one metric of one seed's result: "ok", NA (the source holds no value) or
    NOT_RUN (no result, or not the source)."""
    if res is None or (path[0].startswith("_") and path[0] not in res) or (
            not path[0].startswith("_") and res.get("_main_missing")):
        return None, NOT_RUN
    v = res
    for k in path:
        v = v.get(k) if isinstance(v, dict) else None
    if v is None or isinstance(v, (dict, list, str)) or not math.isfinite(float(v)):
        return None, NA
    return float(v), "ok"


def mean_std(vals: list) -> tuple[float, float]:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return float("nan"), float("nan")
    m = sum(vals) / len(vals)
    s = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return m, s


class SampleValues:
    """The per-sample values of each source of a result, read once (`vlp.eval.stats`)."""

    def __init__(self, protocol: str):
        self.protocol, self._tables = protocol, {}

    def _table(self, path):
        if path not in self._tables:
            self._tables[path] = read_parquet(path).to_pydict()
        return self._tables[path]

    def of(self, res: dict | None, source: str):
        if not res:
            return None
        key = {"main": "_samples_file", "main-sd": "_samples_file", "vad": "_vad_samples_file",
               "pdms": "_pdms_samples_file", "pdms-sd": "_pdms_samples_file", "drive": "_routes_file"}[source]
        if not res.get(key):
            return None
        t = self._table(res[key])
        if source in ("main", "main-sd"):
            return per_sample_values(t, self.protocol, scene_dependent=source == "main-sd")
        if source == "vad":
            return per_sample_values(t, "vad")
        if source == "pdms":
            return pdms_sample_values(t)
        if source == "pdms-sd":
            main = res.get("_samples_file")
            return pdms_sample_values(t, only=scene_dependent_tokens(self._table(main))) if main else None
        return route_values(t)


def run_time(times: dict | None) -> tuple[float, float] | None:
    """(wall s, CPU s) of a run's experiment-times.json: its stages summed (format 1: train + eval wall)."""
    if not times:
        return None
    stages = times.get("stages")
    if stages:
        wall = sum(s.get("wall_s") or 0.0 for s in stages.values())
        cpu = sum(s.get("cpu_s") or 0.0 for s in stages.values())
        return wall, cpu
    return (times.get("train_s", 0.0) + times.get("eval_s", 0.0)), float("nan")


def summarise(name: str, rows: list, results: dict, setup, extra_metrics=()) -> dict:
    """{row name: [result per seed]} -> the summary (results.json): per row and metric the mean, std,
    per-seed values and statuses, the change vs the group's baseline, the per-seed paired difference and the
    bootstrap interval of the paired difference (INTERVALS)."""
    labels = {label for label, _ in ALL_METRICS}
    metrics = ALL_METRICS + [m for m in extra_metrics if m[0] not in labels]
    summary = {"experiment": name, "protocol": setup.protocol, "seeds": list(setup.seeds), "rows": []}
    trained = [x for r in rows if not r.reference for x in results[r.name] if x]
    summary["regime"] = " / ".join(sorted({x["regime"] for x in trained if x.get("regime")})) or "unknown"
    summary["command"] = sorted({x.get("command") or "gt-future" for x in trained}) or ["gt-future"]
    summary["n_runs"] = sum(len(results[r.name]) for r in rows)
    summary["n_runs_with_results"] = sum(1 for r in rows for x in results[r.name] if x and not x.get("_main_missing"))
    versus = setup.versus
    base_by_group = {r.group: versus for r in rows} if versus else {r.group: r.name for r in rows if r.baseline}
    summary["versus"] = versus or None  # None: each row against its group's baseline
    for r in rows:
        per_seed = results[r.name]
        entry = {"name": r.name, "kind": r.kind, "vlp": r.vlp, "lm": r.lm, "variant": r.variant,
                 "train_split": r.train_split, "eval_split": r.eval_split,
                 "n_evaluated": [x.get("n_evaluated") if x else None for x in per_seed], "metrics": {}}
        for label, path in metrics:
            got = [value(x, path) for x in per_seed]
            m, s = mean_std([v for v, _ in got])
            entry["metrics"][label] = {"mean": m, "std": s, "per_seed": [v for v, _ in got],
                                       "status": [st for _, st in got]}
        times = [run_time(x.get("_times")) if x else None for x in per_seed]
        entry["time"] = {"wall_s": sum(t[0] for t in times if t), "cpu_s": sum(t[1] for t in times if t),
                         "n_seeds": sum(1 for t in times if t)}
        summary["rows"].append(entry)
    _paired(rows, results, summary, base_by_group, metrics, setup.protocol)
    summary["run_s"] = sum(e["time"]["wall_s"] for e in summary["rows"])
    summary["run_cpu_s"] = sum(e["time"]["cpu_s"] for e in summary["rows"] if math.isfinite(e["time"]["cpu_s"]))
    return summary


def _paired(rows, results, summary, base_by_group, metrics, protocol) -> None:
    by_name = {e["name"]: e for e in summary["rows"]}
    values = SampleValues(protocol)
    for r, e in zip(rows, summary["rows"]):
        base_name = base_by_group.get(r.group, "")
        base = by_name.get(base_name)
        if base_name and base_name != r.name:
            e["paired_ci"] = {}
            for label, source, key in INTERVALS:
                mine = [values.of(x, source) for x in results[r.name]]
                theirs = [values.of(x, source) for x in results[base_name]]
                e["paired_ci"][label] = paired_interval(mine, theirs, key)
        for label, _ in metrics:
            b = base["metrics"][label]["mean"] if base else float("nan")
            v = e["metrics"][label]["mean"]
            e["metrics"][label]["change_pct"] = (100.0 * (v - b) / b) if (
                base and b and math.isfinite(b) and math.isfinite(v)) else None
            if base and base is not e:  # same seed, same data: the per-seed difference removes the seed's share
                d = [x - y for x, y in zip(e["metrics"][label]["per_seed"], base["metrics"][label]["per_seed"])
                     if x is not None and y is not None]
                dm, ds = mean_std(d)
                e["metrics"][label]["paired_delta"] = {"mean": dm, "std": ds, "n": len(d)}


# --------------------------------------------------------------------------- markdown


def cell(m: dict, label: str = "") -> str:
    """One metric's cell: mean +- std over the seeds that have it, "not run" / "n/a" where none has."""
    st = m["status"]
    ok = [v for v, s in zip(m["per_seed"], st) if s == "ok"]
    if not ok:
        return NOT_RUN if all(s == NOT_RUN for s in st) else NA
    if label == "params":  # the inference model's: the same for every seed
        return f"{m['mean']:,.0f}"
    text = f"{m['mean']:.3f} +- {m['std']:.3f}" if len(ok) > 1 else f"{m['mean']:.3f}"
    missing = sum(s != "ok" for s in st)  # not run, or run without it (a long-tail result made from committed samples)
    return text + (f" ({len(st) - missing}/{len(st)} seeds)" if missing else "")


def seeds_note(ci: dict) -> str:
    """" (k/n seeds)" after an interval paired on fewer seeds than asked (`stats.paired_interval`), else ""."""
    k, n = ci.get("n_seeds"), ci.get("n_seeds_asked")
    return f" ({k}/{n} seeds)" if k is not None and n is not None and k < n else ""


def _ci_cells(e: dict, label: str) -> list[str]:
    if "paired_ci" not in e:
        return ["-", "-"]  # the baseline itself
    ci = e["paired_ci"].get(label)
    if ci is None or not math.isfinite(ci["lo"]):
        return [NOT_RUN, NOT_RUN]
    return [f"{ci['mean']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]{seeds_note(ci)}", f"{ci['p']:.3f}"]


SECTIONS = (
    ("Open loop, {protocol}", METRICS, ("L2 avg", "Col% avg", "Curb% avg", "L2 avg scene-dep.", "Col% avg scene-dep."),
     "L2 (m), collision and curb collision (% of planned steps) at 1 / 2 / 3 s under the experiment's protocol; "
     "`scene-dep.`: the scene-dependent split (samples whose GT 3 s future brakes, starts, stops or turns; "
     "vlp.eval.metrics.departs_from_constant_velocity)."),
    ("Open loop, VAD's collision code (`evaluate --protocol vad`)", VAD_METRICS, ("L2 avg vad", "Col% avg vad"),
     "The same runs evaluated by VAD's own metric code (vlp/eval/vad_metric.py), for numbers that stand beside "
     "published ones."),
    ("PDM score (`evaluate --protocol pdms`, NAVSIM v1.1, non-reactive, the planner's 3 s horizon)", PDMS_METRICS,
     ("PDMS %", "PDMS % scene-dep."),
     "Means over the samples with a full GT future, in %; PDMS = NC x DAC x (5 TTC + 5 EP + 2 C) / 12 per sample."),
    ("Closed loop (`cli.py drive`, held-out routes)", DRIVE_METRICS, ("DS", "success %"),
     "Driving score (0-100), route completion and success rate on {drive}; the interval pairs the same route "
     "(and seed) and resamples routes."),
    ("Perception (BEV occupancy: AP and IoU per class)", PERCEPTION_METRICS, (),
     "Reference planners have no perception (n/a)."),
)


def _row_label(e: dict) -> str:
    return e["name"] + (f" ({e['kind']})" if e.get("kind") else "")


def _section(title: str, note: str, metrics, intervals, rows: list, first: bool) -> list[str]:
    labels = [label for label, _ in metrics]
    head = ["row", "train", "eval", *labels]
    if first:
        head += ["change L2 avg", "change Col avg", "paired d L2 avg (m)", "paired d Col avg (%)"]
    head += [h for m in intervals for h in (f"d {m} 95% CI", f"p {m}")]
    lines = [f"### {title}", "", note, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in rows:
        cells = [_row_label(e), f"`{e['train_split']}`", f"`{e['eval_split']}`"]
        cells += [cell(e["metrics"][label], label) for label in labels]
        if first:
            for label in ("L2 avg", "Col% avg"):
                c = e["metrics"][label].get("change_pct")
                cells.append("-" if c is None else f"{c:+.1f} %")
            for label in ("L2 avg", "Col% avg"):
                d = e["metrics"][label].get("paired_delta")
                cells.append("-" if not d or not d["n"] else f"{d['mean']:+.3f}" if d["n"] == 1 else
                             f"{d['mean']:+.3f} +- {d['std']:.3f}")
        for label in intervals:
            cells += _ci_cells(e, label)
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def markdown(summary: dict, setup, wall_s: float | None = None) -> str:
    """The tables of an experiment. Everything but the last line ("This invocation: ...") depends only on the
    results, so `--tables-only` prints the same text as the run that made them."""
    rows = summary["rows"]
    n, have = summary.get("n_runs", 0), summary.get("n_runs_with_results", 0)
    versus = summary.get("versus")
    ref, ref_row = (f"`{versus}`", f"row `{versus}` (--versus)") if versus else ("baseline", "group's baseline row")
    drive = (f"{setup.drive_routes} routes per city (route seed {setup.drive_seed})" if setup.drive_routes
             else "the held-out routes (not run: `--drive-routes 0`)")
    lines = [f"# Experiment `{summary['experiment']}`", ""]
    if have < n:
        lines += [f"**Partial: {have} of {n} runs have results**; the others say `not run`.", ""]
    lines += [f"Regime {summary.get('regime', 'unknown')} (vlp.model.config.regime_of); "
              f"protocol {summary['protocol']}; seeds {summary['seeds']}; preset {setup.preset}"
              + (f" with {' '.join('`--set ' + i + '`' for i in setup.set_items)} for every trained row"
                 if setup.set_items else "")
              + ". The runs' own time, summed over runs (a run shared with another "
              f"experiment counts here too): wall {summary.get('run_s', 0.0) / 60:.1f} min, CPU "
              f"{summary.get('run_cpu_s', 0.0) / 60:.1f} min. "
              "Values are mean +- std over seeds (a single seed shows its value alone; `(k/n seeds)` when only k "
              "have it); `not run`: the evaluation was not done for this run, `n/a`: it was, and has no such "
              f"value. Changes are relative to the {ref_row} (negative is better for L2 / collision); "
              f"a paired d is the mean +- std over seeds of (row - {ref}) with the same seed. "
              f"A `d ... 95% CI` is the interval of the mean paired difference (row - {ref}, the same sample "
              "and seed) from a scene-clustered bootstrap pooling the seeds both rows have (`(k/n seeds)` "
              "after it when that is fewer than asked): each of "
              f"{N_BOOT} replicates draws the eval split's scenes with replacement and keeps every frame of a "
              "drawn scene, for every seed, together (closed loop: routes instead of scenes); the interval is "
              "the 2.5 / 97.5 percentiles, `p` the two-sided bootstrap p-value of no difference "
              "(vlp/eval/stats.py). Curb% is BEV-Planner's curb collision rate (vlp/eval/curb.py).", "",
              f"Driving command of the trained rows: {', '.join(summary.get('command', ['gt-future']))} "
              "(gt-future = VAD's rule on the GT future's last point, as VAD / UniAD / VLP evaluate; "
              "`--set data.command=route`: the synthetic route's turn at its next junction). Reference rows ("
              + ", ".join(BASELINES) + ") see no camera; the blind twin is the baseline's network and training "
              "with every image zeroed.", ""]
    for i, (title, metrics, intervals, note) in enumerate(SECTIONS):
        if metrics is DRIVE_METRICS and summary["experiment"] == "long-tail":
            note = "Closed loop does not apply to long-tail (a re-evaluation of open-loop samples): `not run`."
        lines += _section(title.format(protocol=summary["protocol"]), note.format(drive=drive), metrics, intervals,
                          rows, first=i == 0)
    scenes = {ci["n_clusters"] for e in rows for lab, ci in (e.get("paired_ci") or {}).items()
              if ci and lab not in ("DS", "success %")}
    if scenes:
        lines += ["Scenes resampled by the bootstrap: " + ", ".join(str(k) for k in sorted(scenes)) + "."
                  + (" With fewer than 10 scenes the intervals are too narrow to trust (a bootstrap sees only the "
                     "scenes it has)." if min(scenes) < 10 else ""), ""]
    lines += ["Samples evaluated per seed: " + "; ".join(f"{e['name']}: {e['n_evaluated']}" for e in rows), ""]
    lines += _per_seed(summary) + _times(rows)
    if wall_s is not None:
        lines += [f"This invocation: wall {wall_s / 60:.1f} min (--jobs {summary.get('jobs', 1)})"
                  + ("; tables recomputed from the results folder alone (--tables-only)." if summary.get("tables_only")
                     else "."), ""]
    return "\n".join(lines)


PER_SEED = ("L2 avg", "Col% avg", "PDMS %", "DS")


def _per_seed(summary: dict) -> list[str]:
    seeds = summary["seeds"]
    if len(seeds) < 2:
        return []
    head = [f"{m} s{s}" for m in PER_SEED for s in seeds]
    lines = ["Per seed:", "", "| row | " + " | ".join(head) + " |", "|" + "---|" * (1 + len(head))]
    for e in summary["rows"]:
        vals = []
        for label in PER_SEED:
            m = e["metrics"][label]
            vals += [f"{v:.3f}" if st == "ok" else st for v, st in zip(m["per_seed"], m["status"])]
        lines.append(f"| {e['name']} | " + " | ".join(vals) + " |")
    return lines + [""]


def _times(rows: list) -> list[str]:
    lines = ["Time of the runs (experiment-times.json, summed over the seeds that have one; train + every "
             "evaluation; CPU is the child processes' user + system time):", "",
             "| row | seeds timed | wall (min) | CPU (min) |", "|---|---|---|---|"]
    for e in rows:
        t = e["time"]
        if not t["n_seeds"]:
            lines.append(f"| {e['name']} | 0 | {NOT_RUN} | {NOT_RUN} |")
            continue
        cpu = f"{t['cpu_s'] / 60:.1f}" if math.isfinite(t["cpu_s"]) else NA
        lines.append(f"| {e['name']} | {t['n_seeds']} | {t['wall_s'] / 60:.1f} | {cpu} |")
    return lines + [""]


# --------------------------------------------------------------------------- figures


def plot_bars(summary: dict, path: Path) -> None:
    """L2 avg and Col% avg per row: bars mean +- std, dots the seeds."""
    import matplotlib

    matplotlib.use("Agg", force=True)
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


def paired_panels(summary: dict) -> list:
    """Per interval metric: (label, [(row, mean, lo, hi)]) over the rows paired with a baseline."""
    panels = []
    for label in INTERVAL_METRICS:
        pts = []
        for e in summary["rows"]:
            if "paired_ci" not in e:
                continue
            ci = e["paired_ci"].get(label)
            ok = ci is not None and math.isfinite(ci["lo"])
            pts.append((e["name"], ci["mean"] if ok else None, ci["lo"] if ok else None, ci["hi"] if ok else None))
        if pts:
            panels.append((label, pts))
    return panels


def plot_paired(summary: dict, path: Path) -> None:
    """The figure of the paired differences with their intervals across rows, one panel per metric."""
    plot_paired_differences(paired_panels(summary), path,
                            title=f"experiment {summary['experiment']} ({summary['protocol']}, seeds {summary['seeds']})",
                            versus=summary.get("versus") or "baseline")
