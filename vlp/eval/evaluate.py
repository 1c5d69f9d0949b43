"""Evaluate a trained run or a reference baseline on a split: L2 / collision, BEV IoU, params, latency.

`evaluate_predictions` turns a predict-style dict (`vlp.train.infer.predict`, `vlp.eval.baselines`) plus
the samples and agents tables into a result dict (see `vlp/eval/metrics.py` for the conventions);
`evaluate_run` / `evaluate_baseline` do the I/O: `OUT/eval-<split>[-uniad|-vad][-axis-aligned].json`
(atomic; `evaluate_run(checkpoint=PATH)` adds `-<checkpoint stem>`, e.g. `eval-val-best.json`, so the
eval of the run's final checkpoint is not overwritten), the per-sample results beside it (`<stem>.samples.parquet`: one row per sample and step,
see `SAMPLE_RESULT_COLUMNS`; `cli.py sql` reads them as the `results` view) and PNG plots under
`OUT/plots/`.
"""
from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.log import get_logger
from vlp.core.fileio import atomic_path, write_json_atomic, write_parquet_atomic
from vlp.eval.choices import BASELINES, PDMS_BASELINES, PROTOCOLS
from vlp.eval.report import align_columns
from data.tables import load_table as _load
from vlp.model.data import resolve_samples
from vlp.eval.metrics import (
    CollisionConfig,
    DT_S,
    OBSTACLE_CATEGORIES,
    OCC_CLASSES,
    gt_futures_of,
    table_column,
    DEPARTS_SPEED_RANGE_MPS,
    DEPARTS_TURN_DEG,
    aggregate_planning,
    bev_iou,
    departs_from_constant_velocity,
    obstacles_from_agents,
    planning_from_arrays,
    planning_metrics,
)
from vlp.eval.curb import boundary_segments, curb_crossings
from vlp.eval.vad_metric import NUSCENES_V1_CATEGORIES, VADConfig, VAD_CATEGORY_INDEX, vad_planning_arrays
from vlp.eval.occupancy import (agent_occupancy, best_thresholds, format_occupancy, format_perception, occupancy_metrics,
                                perception_beside_prior)
from vlp.eval import baselines, pdms, plots
from vlp.model.config import from_dict, regime_of
from vlp.train.infer import predict

log = get_logger(__name__)

EVAL_FORMAT = 3  # 2: curb collision rate, per-sample results file, protocol vad; 3: the scene-dependent split, the command source, the turned footprint by default
COMMAND_NOTES = {
    "gt-future": "gt-future = VAD's rule on the GT future's last point, the default, as VAD / UniAD / VLP evaluate: "
                 "it tells the planner where the GT goes",
    "route": "route = the synthetic route's turn at its next junction, known before the ego gets there",
    "none": "none = the planner reads no command",
}
# The per-sample results file (`<stem>.samples.parquet`), one row per (sample, step):
SAMPLE_RESULT_COLUMNS = (
    "run", "split", "protocol",  # which evaluation (run: `run_id`, the run folder or `<key>/seed-<s>`; or the baseline)
    "sample_token", "scene_token", "scene_name", "city",  # the sample ('' where the samples table lacks it)
    "step", "t_s",  # 0..5 and its time ahead (0.5 .. 3.0 s)
    "evaluated",  # the sample counts under this protocol (stp3 / vad: a full 6-step GT future)
    "gt_valid",  # the GT step exists (ego_fut_mask)
    "l2",  # m, at this step (vad: between lidar positions)
    "col",  # the counted collision indicator: pred_col and not gt_col
    "pred_col", "gt_col",  # the predicted / GT footprint meets an obstacle
    "curb", "gt_curb",  # the predicted / GT footprint crosses a road boundary (null: no lanes table)
    "scene_dependent",  # the sample is in the scene-dependent split (vlp.eval.metrics.departs_from_constant_velocity)
)


@dataclass
class EvalConfig:
    protocol: str = "stp3"  # stp3 (ST-P3 / VAD: horizon means, full futures only) | uniad (per-step, masked)
    #                        | vad (VAD's code exactly: lidar positions, its grids and obstacle selection)
    rotate_footprint: bool | None = None  # turn the ego footprint with the planned heading (the trajectory's tangent);
    #                                      None: the protocol's rule (stp3 / uniad: turned; vad: VAD's axis-aligned box)

    @property
    def rotated(self) -> bool:
        """Whether the footprint turns with the planned heading under this protocol."""
        return self.protocol != "vad" if self.rotate_footprint is None else bool(self.rotate_footprint)
    plots: int = 6  # BEV pictures of this many samples (0: write no PNGs)
    ego_centre_x: float | None = None  # pdms only: footprint centre ahead of the ego pose (None: vlp.contracts')


# --------------------------------------------------------------------------- tables


def load_table(work, name: str):
    """A derived table `WORK/tables/<name>.parquet` as a pyarrow Table."""
    return _load(work, name)


def split_rows(samples, spec: str) -> np.ndarray:
    """Row indices of the samples table in split `spec` (data/splits.py semantics)."""
    return resolve_samples(samples, spec)


AGENT_COLUMNS = ("sample_token", "category", "l", "w", "fut_traj", "fut_yaw", "fut_mask")
VAD_AGENT_COLUMNS = AGENT_COLUMNS + ("label", "num_lidar_pts", "x", "y")
SAMPLE_COLUMNS = ("sample_token", "ego_fut_traj", "ego_fut_mask")


def require_columns(table, name: str, columns) -> None:
    """VLPError naming the table and the first missing column (docs/contracts.md columns)."""
    have = set(table.column_names) if hasattr(table, "column_names") else set(table)
    for c in columns:
        if c not in have:
            raise VLPError(f"{name} table has no column {c!r} (needed by the evaluation; rebuild with `cli.py build-tables`)")


def _gt_for(samples, tokens: list[str]):
    """GT trajectories `(N, 6, 2)`, masks `(N, 6)` and samples-table rows for the predicted tokens."""
    fut, mask, rows = gt_futures_of(samples, tokens)
    return np.where(mask[..., None], fut, 0.0), mask, rows


# --------------------------------------------------------------------------- metrics


def _as_columns(table, names) -> dict:
    """Columns of a pyarrow Table / mapping as numpy arrays (fixed-size lists flattened per row)."""
    out = {}
    for n in names:
        arr = table_column(table, n)
        rows = table.num_rows if hasattr(table, "num_rows") else len(table[n])
        out[n] = arr.reshape(rows, -1) if arr.size != rows and rows else arr
    return out


def evaluate_predictions(pred: dict, samples, agents, cfg: EvalConfig = EvalConfig(), split: str = "",
                         lanes=None, dataroot=None) -> dict:
    """Result dict for a predict-style dict. Keeps per-sample arrays under `"_arrays"` (not saved).

    `lanes` (the lanes table) gives the curb collision rate; without it that metric is n/a. `protocol="pdms"`
    returns `vlp.eval.pdms.evaluate_pdms`'s result instead (maps read from `dataroot`)."""
    if cfg.protocol not in PROTOCOLS:
        raise VLPError(f"unknown protocol {cfg.protocol!r}; one of {', '.join(PROTOCOLS)}")
    if cfg.protocol == "vad" and cfg.rotate_footprint:
        raise VLPError("--rotate-footprint does not apply to --protocol vad (VAD's footprint is axis-aligned)")
    if cfg.protocol == "pdms":
        return _evaluate_pdms(pred, samples, agents, cfg, split, dataroot)
    rotated = cfg.rotated
    tokens = [str(t) for t in pred["sample_token"]]
    traj = np.asarray(pred["traj"], dtype=np.float64)
    if traj.shape != (len(tokens), 6, 2):
        raise VLPError(f"prediction traj has shape {traj.shape}, expected ({len(tokens)}, 6, 2)")
    if len(set(tokens)) != len(tokens):
        raise VLPError("prediction has duplicate sample_token entries")
    if not np.isfinite(traj).all():
        bad = int(np.flatnonzero(~np.isfinite(traj).all(axis=(1, 2)))[0])
        raise VLPError(f"predicted trajectory of sample {tokens[bad]} is not finite")
    require_columns(samples, "samples", SAMPLE_COLUMNS)
    require_columns(agents, "agents", VAD_AGENT_COLUMNS if cfg.protocol == "vad" else AGENT_COLUMNS)
    gt, mask, rows = _gt_for(samples, tokens)
    ccfg = CollisionConfig(rotate_footprint=rotated)
    aggregation = "stp3" if cfg.protocol == "vad" else cfg.protocol
    if cfg.protocol == "vad":
        vcfg = VADConfig()
        arr = vad_planning_arrays(traj, gt, mask, _as_columns(agents, VAD_AGENT_COLUMNS), tokens, vcfg)
        plan = planning_from_arrays(arr["l2"], arr["pred_col"], arr["gt_col"], mask, aggregation)
        n_box_steps = arr["n_obstacle_box_steps"]
        setup = {"rule": "VAD metric_stp3 (vlp/eval/vad_metric.py)", "grid": {"x_range": [-vcfg.bound, vcfg.bound],
                 "y_range": [-vcfg.bound, vcfg.bound], "cells": [vcfg.cells, vcfg.cells]},
                 "ego_length": vcfg.ego_length, "ego_width": vcfg.ego_width, "lidar_x": vcfg.lidar_x,
                 "obstacle_categories": [NUSCENES_V1_CATEGORIES[i] for i in sum(VAD_CATEGORY_INDEX.values(), ())
                                         if i < len(NUSCENES_V1_CATEGORIES)],
                 "obstacle_window_lidar": list(vcfg.window)}
    else:
        obstacles = obstacles_from_agents(agents, tokens)
        plan = planning_metrics(traj, gt, mask, obstacles, cfg.protocol, ccfg)
        n_box_steps = len(obstacles)
        g = ccfg.grid
        setup = {"rule": "symmetric cell-centre rule (vlp/eval/metrics.py)",
                 "grid": {"x_range": list(g.x_range), "y_range": list(g.y_range), "cells": [g.bev_h, g.bev_w]},
                 "ego_length": ccfg.ego_length, "ego_width": ccfg.ego_width, "ego_front_offset": ccfg.ego_front_offset,
                 "obstacle_categories": list(OBSTACLE_CATEGORIES)}
    setup["n_obstacle_box_steps"] = n_box_steps
    res = {
        "format": EVAL_FORMAT,
        "split": split,
        "protocol": cfg.protocol,
        "rotate_footprint": rotated,
        "n_samples": plan["n_samples"],
        "n_evaluated": plan["n_evaluated"],
        "n_excluded_no_full_future": plan["n_excluded"],
        "n_masked_steps": plan["n_masked_steps"],
        "n_gt_collision_steps": plan["n_gt_collision_steps"],
        "L2": plan["L2"],
        "col": plan["col"],
        "per_step": plan["per_step"],
        "collision_setup": setup,
        "n_params": pred.get("n_params"),
        "latency_ms": pred.get("latency_ms"),
    }
    curb = gt_curb = None
    if lanes is not None:
        require_columns(lanes, "lanes", ("sample_token", "kind", "points"))
        segs = boundary_segments(lanes, tokens)
        curb = curb_crossings(traj, segs, ccfg)
        gt_curb = curb_crossings(gt, segs, ccfg, step_mask=mask)
        cr = aggregate_planning(plan["_arrays"]["l2"], curb, mask, aggregation)
        gcr = aggregate_planning(plan["_arrays"]["l2"], gt_curb, mask, aggregation)
        res["curb"] = cr["col"]
        res["gt_curb"] = gcr["col"]
        res["per_step"]["curb"] = cr["per_step"]["col"]
    else:
        res["curb"] = {k: float("nan") for k in plan["col"]}
    if pred.get("occ_pred") is not None and pred.get("occ_gt") is not None:
        res["iou"] = bev_iou(pred["occ_pred"], pred["occ_gt"], OCC_CLASSES)
    if pred.get("occ_prob") is not None and pred.get("occ_gt") is not None:
        res["occupancy"] = occupancy_metrics(pred["occ_prob"], pred["occ_gt"], OCC_CLASSES, pred.get("occ_thresholds"))
    res["_arrays"] = {"tokens": tokens, "pred": traj, "gt": gt, "gt_mask": mask, **plan["_arrays"]}
    res["_arrays"].update(rows=rows, curb=curb, gt_curb=gt_curb)  # samples-table rows; curb indicators (or None)
    res["scene_dependent"] = scene_dependent_result(res, aggregation)
    return res


def scene_dependent_result(res: dict, aggregation: str, keep: np.ndarray | None = None) -> dict:
    """The same metrics on the scene-dependent split (`vlp.eval.metrics.departs_from_constant_velocity`: the samples
    whose GT 3 s future brakes, starts, stops or turns), from the per-sample arrays of `res` (`keep`: the split's
    flags where they are known already, as in a per-sample results file)."""
    arr = res["_arrays"]
    keep = departs_from_constant_velocity(arr["gt"], arr["gt_mask"]) if keep is None else np.asarray(keep, bool)
    arr["scene_dependent"] = keep
    out = {"rule": f"GT future complete and its step speeds span >= {DEPARTS_SPEED_RANGE_MPS:g} m/s (brakes, starts, "
                   f"stops) or its heading at 3 s differs by >= {DEPARTS_TURN_DEG:g} deg (turns)",
           "n_samples": int(keep.sum()), "share_of_evaluated": float(keep.sum() / max(res["n_evaluated"], 1))}
    if not keep.any():
        nan = {k: float("nan") for k in ("1s", "2s", "3s", "avg")}
        return {**out, "n_evaluated": 0, "L2": nan, "col": dict(nan), "curb": dict(nan)}
    m = arr["gt_mask"][keep]
    plan = aggregate_planning(arr["l2"][keep], arr["col"][keep], m, aggregation)
    out.update(n_evaluated=plan["n_evaluated"], L2=plan["L2"], col=plan["col"],
               n_gt_collision_steps=int((arr["gt_col"][keep] & m).sum()))
    if arr.get("curb") is not None:
        out["curb"] = aggregate_planning(arr["l2"][keep], arr["curb"][keep], m, aggregation)["col"]
    else:
        out["curb"] = {k: float("nan") for k in plan["col"]}
    return out


def _evaluate_pdms(pred, samples, agents, cfg: EvalConfig, split: str, dataroot) -> dict:
    if cfg.rotate_footprint is not None:
        raise VLPError("--rotate-footprint / --no-rotate-footprint do not apply to --protocol pdms (the simulated "
                       "footprint always follows the tracked heading)")
    if not dataroot:
        raise VLPError("--protocol pdms needs the dataroot (its map expansion: drivable area and lanes); pass --dataroot")
    pcfg = pdms.PDMSConfig() if cfg.ego_centre_x is None else pdms.PDMSConfig(ego_centre_x=cfg.ego_centre_x)
    return pdms.evaluate_pdms(pred, samples, agents, dataroot, split, pcfg)


def sample_results(result: dict, samples, run: str):
    """The per-sample, per-step results table (`SAMPLE_RESULT_COLUMNS`) of an evaluation result
    (`protocol: "pdms"`: one row per sample, `vlp.eval.pdms.SAMPLE_COLUMNS`)."""
    import pyarrow as pa

    if result.get("protocol") == "pdms":
        return pdms.sample_results(result, samples, run)

    arr = result["_arrays"]
    N, T = arr["l2"].shape
    rows = arr["rows"]
    have = set(samples.column_names) if hasattr(samples, "column_names") else set(samples)

    def per_sample(name):
        vals = table_column(samples, name).astype(str)[rows] if name in have else np.full(N, "", dtype=object)
        return np.repeat(np.asarray(vals, dtype=object), T)

    mask = np.asarray(arr["gt_mask"], bool)
    evaluated = mask.all(1) if result.get("protocol") in ("stp3", "vad") else np.ones(N, bool)

    def flat(a, kind):
        return pa.array(np.asarray(a, kind).ravel()) if a is not None else pa.nulls(N * T, pa.bool_())

    return pa.table({
        "run": pa.array([run] * (N * T), pa.string()),
        "split": pa.array([result.get("split", "")] * (N * T), pa.string()),
        "protocol": pa.array([result.get("protocol", "")] * (N * T), pa.string()),
        "sample_token": pa.array(np.repeat(np.asarray(arr["tokens"], dtype=object), T), pa.string()),
        "scene_token": pa.array(per_sample("scene_token"), pa.string()),
        "scene_name": pa.array(per_sample("scene_name"), pa.string()),
        "city": pa.array(per_sample("city"), pa.string()),
        "step": pa.array(np.tile(np.arange(T, dtype=np.int32), N)),
        "t_s": pa.array(np.tile(DT_S * np.arange(1, T + 1), N).astype(np.float32)),
        "evaluated": pa.array(np.repeat(evaluated, T)),
        "gt_valid": flat(mask, bool),
        "l2": pa.array(np.asarray(arr["l2"], np.float32).ravel()),
        "col": flat(arr["col"], bool),
        "pred_col": flat(arr["pred_col"], bool),
        "gt_col": flat(arr["gt_col"], bool),
        "curb": flat(arr.get("curb"), bool),
        "gt_curb": flat(arr.get("gt_curb"), bool),
        "scene_dependent": pa.array(np.repeat(np.asarray(arr.get("scene_dependent", np.zeros(N, bool)), bool), T)),
    })


# what a result restricted to a subset of its samples cannot carry over from the whole (perception is not a
# per-sample mean; `files` lists the whole evaluation's plots)
SUBSET_DROPPED = ("iou", "occupancy", "perception", "files")


def subset_result(result: dict, table, keep_tokens, split: str, source: str) -> tuple[dict, object]:
    """An evaluation result and its per-sample table restricted to the samples in `keep_tokens`, from a
    result's public JSON and its per-sample results table (`sample_results`) alone: no prediction is made.

    Every planning metric is a mean over per-sample (and per-step) values that the table holds, so the subset's
    L2, collision, curb, scene-dependent and PDM score values are those an evaluation of the same predictions
    on the subset gives (to the table's float32 rounding; tests/test_long_tail.py checks it). Perception (AP,
    IoU) is not per-sample: it is left out. `source` (the file the table came from) is recorded as
    `derived_from`. A table that does not hold one row per (sample, step) in order is a VLPError."""
    import pyarrow as pa
    import pyarrow.compute as pc

    protocol = result.get("protocol")
    have = set(table.column_names)
    need = ("sample_token", "evaluated") + (pdms.SUBSCORES + ("pdms",) if protocol == "pdms" else
                                            ("step", "gt_valid", "l2", "col", "pred_col", "gt_col", "scene_dependent"))
    missing = [c for c in need if c not in have]
    if missing:
        raise VLPError(f"{source}: no column {missing[0]!r} (needed to restrict the {protocol} results to a subset); "
                       "evaluate the run again")
    keep_tokens = set(map(str, keep_tokens))
    mask = np.array([t in keep_tokens for t in table.column("sample_token").to_pylist()], dtype=bool)
    sub = table.filter(pa.array(mask)).set_column(
        table.column_names.index("split"), "split", pa.array([split] * int(mask.sum()), pa.string())) \
        if "split" in have else table.filter(pa.array(mask))
    out = {k: v for k, v in result.items() if k not in SUBSET_DROPPED and not k.startswith("_")}
    out.update(split=split, derived_from=f"{source}, restricted to the {split} samples (no prediction made)")
    if protocol == "pdms":
        ev_ = np.asarray(sub.column("evaluated").to_pylist(), bool)
        n = sub.num_rows

        def mean(name):
            v = np.asarray(sub.column(name).to_numpy(zero_copy_only=False), np.float64)[ev_]
            return float(v.mean()) if len(v) else float("nan")

        out.update(n_samples=n, n_evaluated=int(ev_.sum()), n_excluded_no_full_future=int(n - ev_.sum()),
                   pdms={("PDMS" if k == "pdms" else k.upper()): mean(k) for k in ("pdms", *pdms.SUBSCORES)})
        if "ref_pdms" in have:
            out["reference"] = {"PDMS": mean("ref_pdms"), "progress_m": mean("ref_progress_m")}
        if "progress_m" in have:
            out["progress_m"] = mean("progress_m")
        return public(out), sub
    tokens = sub.column("sample_token").to_pylist()
    steps = np.asarray(sub.column("step").to_numpy(), np.int64)
    T = int(steps.max()) + 1 if len(steps) else 6
    N = len(tokens) // T
    if N * T != len(tokens) or not (steps.reshape(N, T) == np.arange(T)).all() or \
            any(len(set(tokens[i * T:(i + 1) * T])) != 1 for i in range(N)):
        raise VLPError(f"{source}: not one row per (sample, step) in step order; evaluate the run again")

    def grid(name, kind):
        col = sub.column(name)
        if col.null_count == len(col) and len(col):
            return None
        return np.asarray(pc.fill_null(col, False).to_numpy(zero_copy_only=False), kind).reshape(N, T)

    l2, gt_mask = grid("l2", np.float64), grid("gt_valid", bool)
    aggregation = "stp3" if protocol == "vad" else protocol
    plan = planning_from_arrays(l2, grid("pred_col", bool), grid("gt_col", bool), gt_mask, aggregation)
    out.update(n_samples=plan["n_samples"], n_evaluated=plan["n_evaluated"], n_excluded_no_full_future=plan["n_excluded"],
               n_masked_steps=plan["n_masked_steps"], n_gt_collision_steps=plan["n_gt_collision_steps"],
               L2=plan["L2"], col=plan["col"], per_step=plan["per_step"])
    if isinstance(out.get("collision_setup"), dict):
        out["collision_setup"] = {k: v for k, v in out["collision_setup"].items() if k != "n_obstacle_box_steps"}
    curb = grid("curb", bool) if "curb" in have else None
    gt_curb = grid("gt_curb", bool) if "gt_curb" in have else None
    if curb is not None:
        cr = aggregate_planning(l2, curb, gt_mask, aggregation)
        out["curb"], out["per_step"]["curb"] = cr["col"], cr["per_step"]["col"]
        if gt_curb is not None:
            out["gt_curb"] = aggregate_planning(l2, gt_curb, gt_mask, aggregation)["col"]
    else:
        out["curb"] = {k: float("nan") for k in plan["col"]}
        out.pop("gt_curb", None)
    res = {"_arrays": {"gt_mask": gt_mask, "curb": curb, **plan["_arrays"]}, "n_evaluated": plan["n_evaluated"]}
    out["scene_dependent"] = scene_dependent_result(res, aggregation, grid("scene_dependent", bool)[:, 0])
    return public(out), sub


def public(result: dict) -> dict:
    """The JSON-serialisable part of a result (no per-sample arrays), NaN -> null."""

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if not k.startswith("_")}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, (float, np.floating)):
            return None if not np.isfinite(v) else float(v)
        if isinstance(v, np.integer):
            return int(v)
        return v

    return clean(result)


# --------------------------------------------------------------------------- table


def _fmt(v, nd: int = 2) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{nd}f}"


def _fmt_params(n) -> str:
    if n is None:
        return "n/a"
    return f"{n / 1e6:.2f}M" if n >= 1e5 else str(int(n))


def format_table(rows: list[tuple[str, dict]]) -> str:
    """An aligned text table: one line per (name, result); IoU per class below when present."""
    if rows and rows[0][1].get("protocol") == "pdms":
        return pdms.format_table(rows)
    keys = ("1s", "2s", "3s", "avg")
    head = ["", *(f"L2 {k}" for k in keys), *(f"Col% {k}" for k in keys), *(f"Curb% {k}" for k in keys),
            "params", "ms/sample", "n"]
    lines = []
    for name, r in rows:
        curb = r.get("curb") or {}
        lines.append([
            name, *(_fmt(r["L2"][k]) for k in keys), *(_fmt(r["col"][k]) for k in keys),
            *(_fmt(curb.get(k)) for k in keys),
            _fmt_params(r.get("n_params")), _fmt(r.get("latency_ms"), 3), str(r.get("n_evaluated", "")),
        ])
    iou_rows = [(name, r["iou"]) for name, r in rows if r.get("iou")]
    if iou_rows:
        classes = [c for c in iou_rows[0][1]]
        ihead = ["", *(f"IoU {c}" for c in classes)]
        ilines = [[name, *(_fmt(iou.get(c), 3) for c in classes)] for name, iou in iou_rows]
    blocks = [align_columns(head, lines)]
    dyn = [(name, r["scene_dependent"]) for name, r in rows if r.get("scene_dependent")]
    if dyn:
        dlines = [[name, *(_fmt(d["L2"][k]) for k in keys), *(_fmt(d["col"][k]) for k in keys),
                   *(_fmt((d.get("curb") or {}).get(k)) for k in keys), str(d.get("n_evaluated", ""))]
                  for name, d in dyn]
        dhead = ["scene-dependent split", *(f"L2 {k}" for k in keys), *(f"Col% {k}" for k in keys),
                 *(f"Curb% {k}" for k in keys), "n"]
        blocks.append(align_columns(dhead, dlines) + f"\nscene-dependent split: {dyn[0][1]['n_samples']} samples "
                      f"({100 * dyn[0][1]['share_of_evaluated']:.1f} % of the evaluated): {dyn[0][1]['rule']}")
    if iou_rows:
        blocks.append(align_columns(ihead, ilines))
    occ_rows = [(name, r["occupancy"]) for name, r in rows if r.get("occupancy")]
    if occ_rows:
        blocks.append(format_occupancy(occ_rows))
    per_rows = [(name, r["perception"]) for name, r in rows if r.get("perception")]
    if per_rows:
        blocks.append(format_perception(per_rows))
    r0 = rows[0][1] if rows else {}
    proto = r0.get("protocol", "")
    note = f"protocol {proto}" + {
        "stp3": " (horizon = mean over its steps; samples without a full future excluded)",
        "vad": " (VAD's metric_stp3 code: lidar positions, its two grids and obstacle selection; horizon = mean "
               "over its steps; samples without a full future excluded)",
    }.get(proto, " (value at the horizon's step; masked steps count 0)")
    note += "; Curb% = steps whose footprint crosses a road boundary (BEV-Planner's CCR)"
    if r0.get("rotate_footprint"):
        note += "; footprint turned with the planned heading (the trajectory's tangent)"
    elif proto != "vad":
        note += "; footprint axis-aligned (--no-rotate-footprint)"
    regimes = [f"{name}: regime {r['regime']}" for name, r in rows if r.get("regime")]
    cmds = sorted({r.get("command") or "gt-future" for _, r in rows})
    regimes.append("driving command: " + ", ".join(
        f"{name} {r.get('command') or 'gt-future'}" for name, r in rows) + " (" + "; ".join(
        COMMAND_NOTES[c] for c in cmds if c in COMMAND_NOTES) + ")")
    notes = [note] + regimes + [
        f"{name}: {r.get('n_samples')} samples, {r.get('n_excluded_no_full_future')} excluded without a full "
        f"future, {r.get('n_gt_collision_steps')} step(s) not counted (the GT trajectory collides there)"
        + (f"; GT Curb% avg {_fmt((r.get('gt_curb') or {}).get('avg'))}" if r.get("gt_curb") else "")
        for name, r in rows
    ]
    return "\n\n".join(blocks) + "\n\n" + "\n".join(notes)


# --------------------------------------------------------------------------- outputs


def _slug(text: str, empty: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-") or empty


def eval_stem(split: str, cfg: EvalConfig, checkpoint: str | None = None) -> str:
    """`eval-<split>` plus `-uniad` / `-vad` / `-axis-aligned` for non-default settings, plus `-<checkpoint
    stem>` when a given checkpoint (not the run's final one by default) was evaluated; split specs slugged."""
    proto = f"-{cfg.protocol}" if cfg.protocol != "stp3" else ""
    tag = f"-{_slug(Path(checkpoint).stem, 'checkpoint')}" if checkpoint else ""
    cx = f"-cx{cfg.ego_centre_x:g}" if cfg.protocol == "pdms" and cfg.ego_centre_x is not None else ""
    return f"eval-{_slug(split, 'split')}" + proto + cx + ("-axis-aligned" if cfg.protocol != "vad" and not cfg.rotated else "") + tag


def samples_path(json_path) -> Path:
    """The per-sample results file beside an eval JSON: `<stem>.samples.parquet`."""
    p = Path(json_path)
    return p.with_name(p.name[: -len(".json")] + ".samples.parquet" if p.name.endswith(".json") else p.name)


def load_result(path) -> tuple[str, dict]:
    """A saved eval JSON (or a run folder + split: see `vlp.cli.evaluate`) as (name, result)."""
    p = Path(path)
    if not p.is_file():
        raise VLPError(f"no eval result file {p}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise VLPError(f"{p} is not valid JSON: {e}") from None
    for key in (("pdms",) if data.get("protocol") == "pdms" else ("L2", "col", "per_step")):
        if key not in data:
            raise VLPError(f"{p} is not an eval result (no field {key!r})")
    return data.get("name") or p.parent.name, data


def write_outputs(out_dir, name: str, split: str, result: dict, samples, agents, work, cfg: EvalConfig,
                  compare: list[tuple[str, dict]] = (), lanes=None, checkpoint=None) -> dict:
    """Write `OUT/<stem>.json`, `OUT/<stem>.samples.parquet` and the plots; return the public result."""
    out_dir = Path(out_dir)
    stem = eval_stem(split, cfg, checkpoint)
    pub = public(result)
    pub["name"] = name
    files = {"samples": str(samples_path(out_dir / f"{stem}.json"))}
    write_parquet_atomic(files["samples"], sample_results(result, samples, result.get("_run_id", name)))
    if cfg.plots > 0 and cfg.protocol != "pdms":  # the plots show L2 / collision
        pdir = out_dir / "plots"
        files["horizon_png"] = str(pdir / f"{stem}-horizon.png")
        plots.plot_horizon([(name, pub), *compare], files["horizon_png"], title=f"{name} on {split}")
        lanes = lanes if lanes is not None else table_or_none(work, "lanes")
        items = plots.bev_items(result, samples, agents, lanes, n=cfg.plots)
        files["bev_png"] = str(pdir / f"{stem}-bev.png")
        plots.plot_bev_grid(items, files["bev_png"], title=f"{name} on {split}: GT (green) vs predicted (red)")
    path = out_dir / f"{stem}.json"
    files["json"] = str(path)
    pub["files"] = files
    write_json_atomic(path, pub)
    return pub


def table_or_none(work, name):
    try:
        return load_table(work, name)
    except VLPError as e:
        log.warning(f"{e}; plots without {name}")
        return None


# --------------------------------------------------------------------------- runs and baselines


def reference_param_count(config: dict) -> int:
    """Parameters of the same preset's driving model without VLP (what inference must run)."""
    from vlp.model.model import DrivingModel, count_params

    cfg = from_dict(config)
    cfg.vlp.mode = "none"
    return count_params(DrivingModel(cfg.model))


def _read_run_config(run_dir: Path) -> dict:
    path = run_dir / "config.json"
    if not path.is_file():
        raise VLPError(f"{run_dir} is not a run folder (no config.json)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise VLPError(f"{path} is not valid JSON: {e}") from None


def run_id(run_dir) -> str:
    """The `run` of per-sample results: the folder's name, with its parent for experiment runs (`<key>/seed-<s>`)."""
    p = Path(run_dir).resolve()
    return f"{p.parent.name}/{p.name}" if re.fullmatch(r"seed-\d+", p.name) else p.name


def _regime(config: dict) -> str:
    """camera-only | camera+ego of a run's saved config (vlp.model.config.regime_of)."""
    return regime_of(from_dict({k: v for k, v in config.items() if not k.startswith("_")}).model)


def checkpoint_run_dir(checkpoint) -> Path:
    """The run folder of a checkpoint file: `RUN/checkpoints/<name>.pt` -> RUN (VLPError when it is not one)."""
    p = Path(checkpoint)
    if not p.is_file():
        raise VLPError(f"--checkpoint {p}: no such file")
    run = p.resolve().parent.parent
    if not (run / "config.json").is_file():
        raise VLPError(f"--checkpoint {p}: {run} is not its run folder (no config.json); pass --run RUN")
    return run


REFERENCE_KEYS = ("protocol", "rotate_footprint", "L2", "col", "curb", "gt_curb", "per_step", "n_samples", "n_evaluated",
                  "n_excluded_no_full_future", "n_gt_collision_steps", "scene_dependent", "regime", "command",
                  "n_params", "latency_ms")
PDMS_REFERENCE_KEYS = ("protocol", "rotate_footprint", "pdms", "reference", "progress_m", "horizon_s", "n_waypoints",
                       "n_samples", "n_evaluated", "n_excluded_no_full_future", "regime", "command", "n_params",
                       "latency_ms")  # the same, for --protocol pdms


def reference_results(samples, agents, lanes, split: str, train_split: str, cfg: EvalConfig, seed: int = 0,
                      command: str = "gt-future", dataroot=None) -> list[tuple[str, dict]]:
    """The reference planners (`vlp.eval.baselines.BASELINES`: const-vel, const-vel-yaw, ego-mlp, ego-mlp-full) on
    `split` through the same metrics, the MLPs fit on `train_split` with `seed`; (name, public result) each.
    A reference the tables cannot feed (a missing column) is skipped with a warning."""
    eval_rows = split_rows(samples, split)
    train_rows = split_rows(samples, train_split)
    out = []
    for name in baselines.BASELINES:
        try:
            mlp = baselines.EgoMLPConfig(seed=seed)
            pred, _ = baselines.baseline_predict(name, samples, train_rows if name in baselines.MLP_BASELINES else None,
                                                 eval_rows, mlp, command=command)
        except (VLPError, KeyError) as e:
            log.warning(f"reference {name} skipped: {e}")
            continue
        res = evaluate_predictions(pred, samples, agents, cfg, split, lanes=lanes, dataroot=dataroot)
        res["regime"] = BASELINE_REGIMES[name]
        res["command"] = command if name in baselines.MLP_BASELINES else "none"
        out.append((name, public(res)))
    return out


def _perception(pred: dict, samples, agents, config: dict, train_split: str) -> dict | None:
    """Visible-agent occupancy AP / IoU and centre-distance AP, beside the location prior from `train_split`
    (`vlp.eval.occupancy.perception_beside_prior`); None (with a warning) when the agents table lacks a column."""
    from vlp.model.model import grid_of  # torch: imported when a run is evaluated

    grid = grid_of(from_dict({k: v for k, v in config.items() if not k.startswith("_")}).model)
    names = set(agents.column_names) if hasattr(agents, "column_names") else set(agents)
    need = {"sample_token", "label", "num_lidar_pts", "num_radar_pts", "x", "y", "l", "w", "yaw"}
    if not need <= names:
        log.warning(f"perception beside its prior skipped: the agents table has no {sorted(need - names)[0]!r}")
        return None
    train_tokens = table_column(samples, "sample_token").astype(str)[split_rows(samples, train_split)].tolist()
    train_vis = agent_occupancy(agents, train_tokens, grid)["visible"]
    return perception_beside_prior(pred["occ_prob"], pred["sample_token"], agents, grid, train_vis,
                                   pred.get("occ_thresholds"))


def evaluate_run(run_dir, split: str, work=None, dataroot=None, cfg: EvalConfig = EvalConfig(),
                 batch_size: int = 8, compare: list[tuple[str, dict]] = (), checkpoint=None,
                 references: bool = False) -> dict:
    """Predict with a trained run (`vlp.train.infer.predict`) and evaluate; writes into the run folder.
    `checkpoint`: a sealed checkpoint file to evaluate instead of RUN/checkpoints/last.pt (e.g. best.pt);
    the outputs are then named after it (`eval-<split>...-<stem>`) and the result records its path."""
    run_dir = Path(run_dir) if run_dir is not None else checkpoint_run_dir(checkpoint)
    config = _read_run_config(run_dir)
    work = work or config.get("data", {}).get("work") or None
    if not work:
        raise VLPError(f"{run_dir}/config.json has no data.work; pass --work")

    pred = predict(str(run_dir), split, dataroot=dataroot, work=work, batch_size=batch_size, checkpoint=checkpoint)
    train_split = config.get("data", {}).get("train_split") or "train"
    if pred.get("occ_prob") is not None and train_split != split:  # occupancy thresholds chosen on (up to 256 evenly spaced) train samples, never on `split`

        tr = predict(str(run_dir), train_split, dataroot=dataroot, work=work, batch_size=batch_size, limit=256,
                     checkpoint=checkpoint)
        pred["occ_thresholds"] = best_thresholds(tr["occ_prob"], tr["occ_gt"]).tolist()
    samples, agents = load_table(work, "samples"), load_table(work, "agents")
    lanes = table_or_none(work, "lanes")
    if cfg.protocol == "pdms":
        dataroot = pdms.dataroot_for(work, dataroot or config.get("data", {}).get("dataroot"))
    result = evaluate_predictions(pred, samples, agents, cfg, split, lanes=lanes, dataroot=dataroot)
    if cfg.protocol != "pdms" and pred.get("occ_prob") is not None and pred["occ_prob"].shape[1] >= 2:
        result["perception"] = _perception(pred, samples, agents, config, train_split)
    tag = Path(checkpoint).stem if checkpoint else None
    result["_run_id"] = run_id(run_dir) + (f"@{tag}" if tag else "")
    result["checkpoint"] = str(Path(checkpoint).resolve()) if checkpoint else str(run_dir.resolve() / "checkpoints" / "last.pt")
    ref = reference_param_count(config)
    result["n_params_without_vlp"] = ref
    result["params_equal_baseline"] = bool(pred.get("n_params") == ref)
    result["vlp_mode"] = config.get("vlp", {}).get("mode")
    result["regime"] = _regime(config)
    result["command"] = config.get("data", {}).get("command", "gt-future")
    if not result["params_equal_baseline"]:
        log.warning(f"inference runs {pred.get('n_params')} parameters, the preset without VLP has {ref}")
    name = run_dir.name + (f"@{tag}" if tag else "")
    if references:  # the reference rows, same split and metrics: the table shows what the cameras add
        refs = reference_results(samples, agents, lanes, split, train_split, cfg, config.get("train", {}).get("seed", 0),
                                 result["command"], dataroot=dataroot)
        keys = PDMS_REFERENCE_KEYS if cfg.protocol == "pdms" else REFERENCE_KEYS
        result["references"] = {n: {k: r.get(k) for k in keys} for n, r in refs}
        compare = [*compare, *refs]
    return write_outputs(run_dir, name, split, result, samples, agents, work, cfg, compare, lanes, checkpoint=checkpoint)


BASELINE_REGIMES = {"const-vel": "ego status only", "const-vel-yaw": "ego status only",
                    "ego-mlp": "ego status + command", "ego-mlp-full": "every camera+ego ego input, no images",
                    "gt": "ground truth (privileged)", "pdm-ref": "privileged map, route and object futures"}


def evaluate_baseline(name: str, work, split: str, out=None, train_split: str = "train",
                      cfg: EvalConfig = EvalConfig(), mlp_cfg=None, compare: list[tuple[str, dict]] = (),
                      command: str = "gt-future", dataroot=None) -> dict:
    """Fit (ego-mlp) and evaluate a reference baseline; writes into `out` (default WORK/baselines/<name>).
    `gt` (the GT future) and `pdm-ref` (the PDM score's reference planner) come from `vlp.eval.pdms`;
    `dataroot` (default: the tables manifest's) is read by `pdm-ref` and `protocol="pdms"`."""
    if name not in BASELINES + PDMS_BASELINES:
        raise VLPError(f"unknown baseline {name!r}; baselines: {', '.join(BASELINES + PDMS_BASELINES)}")
    mlp_cfg = mlp_cfg or baselines.EgoMLPConfig()
    out = Path(out) if out else Path(work) / "baselines" / name
    samples, agents = load_table(work, "samples"), load_table(work, "agents")
    eval_rows = split_rows(samples, split)
    train_rows = split_rows(samples, train_split) if name in baselines.MLP_BASELINES else None
    if train_rows is not None and len(np.intersect1d(train_rows, eval_rows)):
        log.warning(f"train split {train_split!r} and eval split {split!r} share "
                    f"{len(np.intersect1d(train_rows, eval_rows))} samples")
    if cfg.protocol == "pdms" or name == "pdm-ref":
        dataroot = pdms.dataroot_for(work, dataroot)
    if name in PDMS_BASELINES:
        pcfg = pdms.PDMSConfig() if cfg.ego_centre_x is None else pdms.PDMSConfig(ego_centre_x=cfg.ego_centre_x)
        pred, model = pdms.baseline_predict(name, samples, agents, eval_rows, dataroot, pcfg), None
    else:
        pred, model = baselines.baseline_predict(name, samples, train_rows, eval_rows, mlp_cfg, progress=True,
                                                 command=command)
    config = {"baseline": name, "work": str(work), "train_split": train_split if model else None, "command": command,
              "ego_mlp": asdict(mlp_cfg) if model else None, "train_info": model.info if model else None}
    write_json_atomic(out / "config.json", config)
    if model is not None:
        import torch

        with atomic_path(out / "model.pt") as tmp:
            torch.save(model.state(), tmp)
    lanes = table_or_none(work, "lanes")
    result = evaluate_predictions(pred, samples, agents, cfg, split, lanes=lanes, dataroot=dataroot)
    result["baseline"] = name
    result["regime"] = BASELINE_REGIMES[name]  # no camera: the reference baselines read past-only ego inputs
    result["command"] = command if name in baselines.MLP_BASELINES else "none"
    return write_outputs(out, name, split, result, samples, agents, work, cfg, compare, lanes)
