"""Scene-clustered paired bootstrap: a 95 % interval and a p-value for "row minus baseline".

Frames of one scene are strongly correlated (34-40 consecutive keyframes of the same drive), so
the effective sample size of a split is near its number of scenes, not its number of samples.
The unit resampled is therefore the **scene**: each replicate draws the split's scenes with
replacement and keeps every frame of a drawn scene, for every seed, together. Seeds are pooled:
the statistic is the mean over all (seed, sample) pairs of the paired difference
`d = row value - baseline value` (same sample, same seed), i.e. the mean over seeds of the
table's paired difference. The interval is the 2.5 / 97.5 percentiles of `n_boot` replicates;
the p-value is two-sided from the same replicates, `min(1, (2 * min(#{d* <= 0}, #{d* >= 0}) + 1) /
(n_boot + 1))` (a percentile-inversion test of "no difference": below 0.05 about when 0 is outside
the interval; at best 1 / (n_boot + 1)). With few scenes (under ~10) the interval is too narrow: a
bootstrap only sees the scenes it has. The seed of the resampling is
fixed, so a table is reproducible.

Per-sample values come from the evaluation's per-sample results (`<stem>.samples.parquet`): a
sample's `L2 avg` is the mean over the horizons 1, 2, 3 s of its horizon values, so the split's
`L2 avg` is the mean of these over the evaluated samples (likewise `Col% avg`, `Curb% avg`); with
`scene_dependent=True` only the samples the file flags as scene-dependent. The PDM score's per-sample
file gives `PDMS %` and its sub-scores per sample (`pdms_sample_values`). Closed loop
(`route_values`, a run's `drive.routes.parquet`): the unit is the **route**, paired by its location and
world seed (the same route for every planner and seed) and resampled as the cluster.
"""
from __future__ import annotations

import numpy as np

N_BOOT = 2000
BOOT_SEED = 0
HORIZON_STEPS = (2, 4, 6)  # 1, 2, 3 s at 2 Hz


def cluster_bootstrap(d: np.ndarray, clusters, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                      level: float = 0.95) -> dict:
    """Mean of `d` with a cluster-resampled percentile interval and a two-sided p-value.

    `d (M,)` paired differences (any number per cluster, e.g. every seed's samples of a scene);
    `clusters (M,)` their cluster ids (scene tokens). Returns `mean, lo, hi, p, n, n_clusters`;
    NaNs when `d` is empty."""
    d = np.asarray(d, dtype=np.float64)
    clusters = np.asarray(clusters)
    out = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "p": float("nan"),
           "n": int(len(d)), "n_clusters": 0, "n_boot": int(n_boot), "level": level}
    if len(d) == 0:
        return out
    ids, inv = np.unique(clusters, return_inverse=True)
    C = len(ids)
    sums = np.bincount(inv, weights=d, minlength=C)  # (C,)
    counts = np.bincount(inv, minlength=C).astype(np.float64)  # (C,)
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, C, size=(n_boot, C))  # (B, C) scenes drawn with replacement
    w = np.zeros((n_boot, C))
    np.add.at(w, (np.repeat(np.arange(n_boot), C), draws.ravel()), 1.0)  # (B, C) times each scene is drawn
    boot = (w @ sums) / (w @ counts)  # (B,)
    a = (1.0 - level) / 2.0
    k = min((boot <= 0).sum(), (boot >= 0).sum())
    out.update(mean=float(sums.sum() / counts.sum()), lo=float(np.quantile(boot, a)),
               hi=float(np.quantile(boot, 1.0 - a)), p=float(min(1.0, (2 * k + 1) / (n_boot + 1))),
               n_clusters=int(C))
    return out


def per_sample_values(table: dict, protocol: str, scene_dependent: bool = False) -> dict:
    """{sample_token: (scene, {"L2 avg": m, "Col% avg": %, "Curb% avg": %})} from per-sample results rows.

    `table`: columns of a `<stem>.samples.parquet` (`sample_token, scene_token, scene_name, step,
    evaluated, gt_valid, l2, col, curb`). stp3 / vad: mean over each horizon's first steps, only
    evaluated samples; uniad: the value at each horizon's step, masked steps 0 (as `aggregate_planning`)."""
    toks = np.asarray(table["sample_token"], dtype=object)
    order = np.lexsort((np.asarray(table["step"]), toks))
    toks = toks[order]
    uniq, start = np.unique(toks, return_index=True)
    T = int(np.max(table["step"])) + 1 if len(toks) else 6
    if len(toks) != len(uniq) * T:
        raise ValueError(f"per-sample results hold {len(toks)} rows for {len(uniq)} samples, expected {T} steps each")

    def grid(name, kind=np.float64):
        v = table.get(name)
        if v is None:
            return None
        arr = np.array([np.nan if x is None else x for x in np.asarray(v, dtype=object)[order]], dtype=np.float64)
        return arr.reshape(len(uniq), T)

    scene_col = "scene_token" if any(table.get("scene_token") or []) else "scene_name"
    scenes = np.asarray(table[scene_col], dtype=object)[order].reshape(len(uniq), T)[:, 0]
    evaluated = np.asarray(table["evaluated"], dtype=bool)[order].reshape(len(uniq), T)[:, 0]
    mask = np.asarray(table["gt_valid"], dtype=bool)[order].reshape(len(uniq), T)
    metrics = {"L2 avg": (grid("l2"), 1.0), "Col% avg": (grid("col"), 100.0), "Curb% avg": (grid("curb"), 100.0)}
    out_vals = {}
    for label, (v, scale) in metrics.items():
        if v is None:
            continue
        if protocol == "uniad":
            per = np.mean([(v * mask)[:, k - 1] for k in HORIZON_STEPS], axis=0)
        else:
            per = np.mean([v[:, :k].mean(1) for k in HORIZON_STEPS], axis=0)
        out_vals[label] = scale * per
    keep = evaluated if protocol != "uniad" else np.ones(len(uniq), bool)
    if scene_dependent:  # only the scene-dependent split's samples (vlp.eval.metrics.departs_from_constant_velocity)
        if table.get("scene_dependent") is None:
            return {}
        keep = keep & np.asarray(table["scene_dependent"], dtype=bool)[order].reshape(len(uniq), T)[:, 0]
    return {str(uniq[i]): (str(scenes[i]), {k: float(v[i]) for k, v in out_vals.items()})
            for i in np.flatnonzero(keep)}


PDMS_VALUES = {"PDMS %": "pdms", "NC %": "nc", "DAC %": "dac", "TTC %": "ttc", "EP %": "ep", "C %": "c"}


def pdms_sample_values(table: dict, only=None) -> dict:
    """{sample_token: (scene, {"PDMS %": ..., "NC %": ...})} from a PDM score's per-sample results
    (`eval-<split>-pdms.samples.parquet`, vlp.eval.pdms.SAMPLE_COLUMNS), in %; only evaluated samples
    (and, with `only`, a set of sample tokens, e.g. the scene-dependent split's)."""
    toks = [str(t) for t in table["sample_token"]]
    scene_col = "scene_token" if any(table.get("scene_token") or []) else "scene_name"
    out = {}
    for i, tok in enumerate(toks):
        if not table["evaluated"][i] or (only is not None and tok not in only):
            continue
        vals = {label: 100.0 * float(table[col][i]) for label, col in PDMS_VALUES.items()
                if col in table and table[col][i] is not None}
        out[tok] = (str(table[scene_col][i]), vals)
    return out


def route_values(table: dict) -> dict:
    """{route key: (route key, {"DS": driving score, "RC %": completion, "success %": 0 | 100})} from a
    closed-loop run's `drive.routes.parquet` (vlp/cli/drive.py): the unit paired and resampled is the
    route (its location and the seed the world was drawn from: the same route for every planner)."""
    out = {}
    for i in range(len(table["route"])):
        key = f"{table['location'][i]}/{table['seed'][i]}"
        out[key] = (key, {"DS": float(table["driving_score"][i]), "RC %": 100.0 * float(table["completion"][i]),
                          "success %": 100.0 * float(bool(table["success"][i]))})
    return out


def scene_dependent_tokens(table: dict) -> set:
    """The sample tokens an open-loop per-sample results file flags as scene-dependent."""
    if table.get("scene_dependent") is None:
        return set()
    return {str(t) for t, f in zip(table["sample_token"], table["scene_dependent"]) if f}


def paired_interval(row_seeds: list, base_seeds: list, metric: str, **kw) -> dict | None:
    """Scene-clustered bootstrap of `row - baseline` for one metric, seeds pooled.

    `row_seeds`, `base_seeds`: per seed, `per_sample_values(...)` dicts (None where a seed has no
    per-sample results). Samples are paired by token within a seed, over the seeds both have; the
    result says how many that was (`n_seeds` of `n_seeds_asked`); None when no seed has both."""
    x, y, scenes, n_pairs = paired_values(row_seeds, base_seeds, metric)
    if not n_pairs or not len(x):
        return None
    return {**cluster_bootstrap(x - y, scenes, **kw), "n_seeds": n_pairs,
            "n_seeds_asked": max(len(row_seeds), len(base_seeds))}


def paired_values(row_seeds: list, base_seeds: list, metric: str) -> tuple:
    """The samples `paired_interval` pairs, pooled over the seeds both have: (row values (M,), baseline
    values (M,), their scenes (M,), how many seeds were paired); only samples with a finite value on both sides."""
    pairs = [(r, b) for r, b in zip(row_seeds, base_seeds) if r is not None and b is not None]
    x, y, scenes = [], [], []
    for row, base in pairs:
        for tok, (scene, vals) in row.items():
            if tok in base and metric in vals and metric in base[tok][1]:
                a, b = vals[metric], base[tok][1][metric]
                if np.isfinite(a) and np.isfinite(b):
                    x.append(a)
                    y.append(b)
                    scenes.append(scene)
    return np.asarray(x, np.float64), np.asarray(y, np.float64), np.asarray(scenes, dtype=object), len(pairs)
