"""Evaluation plots (matplotlib, Agg backend, PNG): metrics over the horizon and BEV pictures.

BEV pictures are in the sample's ego frame drawn as a driver sees the map: x (forward) points up,
y (left) points left, so the picture's horizontal axis is -y. One metre is the same length on
both axes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vlp.core.fileio import atomic_path
from vlp.core.contracts import EGO_CENTRE_X_M, EGO_LENGTH_M, EGO_WIDTH_M
from vlp.eval.metrics import table_column, is_obstacle

EGO_BOX = (EGO_CENTRE_X_M, 0.0, EGO_LENGTH_M, EGO_WIDTH_M, 0.0)  # (x, y, l, w, yaw): the ego footprint

DT_S = 0.5
LANE_STYLE = {  # kind -> (colour, linestyle, linewidth)
    "lane_divider": ("#9e9e9e", "--", 0.8),
    "road_divider": ("#ffb300", "-", 1.0),
    "ped_crossing": ("#4fc3f7", "-", 0.8),
    "boundary": ("#424242", "-", 1.2),
}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> None:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)


def plot_horizon(results: list[tuple[str, dict]], path, title: str = "") -> None:
    """L2 (m) and collision (%) per future step, one line per (name, result) (result['per_step'])."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for name, r in results:
        ps = r["per_step"]
        t = DT_S * np.arange(1, len(ps["L2"]) + 1)
        l2 = np.array([np.nan if v is None else v for v in ps["L2"]], dtype=float)
        col = np.array([np.nan if v is None else v for v in ps["col"]], dtype=float)
        label = f"{name} (avg L2 {r['L2']['avg']:.2f} m, col {r['col']['avg']:.2f}%)" if r["L2"].get("avg") is not None else name
        axes[0].plot(t, l2, marker="o", label=label)
        axes[1].plot(t, col, marker="o", label=name)
    proto = results[0][1].get("protocol", "") if results else ""
    axes[0].set(xlabel="time ahead (s)", ylabel="L2 (m)", title=f"L2 per step ({proto})")
    axes[1].set(xlabel="time ahead (s)", ylabel="collision (%)", title=f"collision per step ({proto})")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_xticks(DT_S * np.arange(1, 7))
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=7, loc="upper left")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def choose_samples(result: dict, n: int) -> list[int]:
    """Up to n sample indices: first those where the prediction collides (at most half), then evenly spread."""
    arr = result["_arrays"]
    N = len(arr["tokens"])
    ok = arr["gt_mask"].all(1) if result.get("protocol", "stp3") == "stp3" else np.ones(N, bool)
    cand = np.flatnonzero(ok) if ok.any() else np.arange(N)
    hit = [int(i) for i in cand if arr["col"][i].any()][: n // 2]
    rest = np.array([i for i in cand if i not in set(hit)], dtype=int)
    k = min(n - len(hit), len(rest))
    spread = rest[np.linspace(0, len(rest) - 1, k).round().astype(int)].tolist() if k > 0 else []
    return sorted(set(hit) | set(int(i) for i in spread))


def bev_items(result: dict, samples, agents, lanes, n: int = 6) -> list[dict]:
    """Everything a BEV panel draws for n chosen samples of an evaluated result."""
    arr = result["_arrays"]
    idx = choose_samples(result, n)
    tokens = [arr["tokens"][i] for i in idx]
    a_tok = table_column(agents, "sample_token").astype(str)
    a_rows = {t: np.flatnonzero(a_tok == t) for t in tokens}
    box = np.stack([table_column(agents, k).astype(float) for k in ("x", "y", "l", "w", "yaw")], axis=1)  # (A, 5)
    cats = table_column(agents, "category").astype(str)
    lane_by = {t: [] for t in tokens}
    if lanes is not None and getattr(lanes, "num_rows", len(lanes) if hasattr(lanes, "__len__") else 0):
        l_tok = table_column(lanes, "sample_token").astype(str)
        kinds = table_column(lanes, "kind").astype(str)
        pts_col = lanes.column("points") if hasattr(lanes, "column") else lanes["points"]
        for t in tokens:
            for r in np.flatnonzero(l_tok == t):
                pts = pts_col[int(r)]
                pts = pts.as_py() if hasattr(pts, "as_py") else pts
                lane_by[t].append((kinds[r], np.asarray(pts, dtype=float).reshape(-1, 2)))
    items = []
    for i, t in zip(idx, tokens):
        rows = a_rows[t]
        items.append({
            "token": t, "pred": arr["pred"][i], "gt": arr["gt"][i], "gt_mask": arr["gt_mask"][i],
            "col": arr["col"][i], "l2": float(arr["l2"][i][arr["gt_mask"][i]].mean()) if arr["gt_mask"][i].any() else float("nan"),
            "boxes": box[rows], "obstacle": is_obstacle(cats[rows]), "categories": cats[rows], "lanes": lane_by[t],
        })
    return items


def _rect(cx, cy, l, w, yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    corners = np.array([[l / 2, w / 2], [l / 2, -w / 2], [-l / 2, -w / 2], [-l / 2, w / 2], [l / 2, w / 2]])
    return corners @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])  # (5, 2) closed


def _draw(ax, xy, *args, **kw):
    """Plot ego-frame points (x forward up, y left left): horizontal = -y, vertical = x."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    return ax.plot(-xy[:, 1], xy[:, 0], *args, **kw)


def plot_bev_grid(items: list[dict], path, title: str = "", cols: int = 3,
                  x_range=(-20.0, 40.0), y_range=(-15.0, 15.0), ego_box=EGO_BOX) -> None:
    """A grid of BEV panels: lanes, GT boxes (obstacles coloured), the ego footprint, GT and predicted waypoints.

    Predicted waypoints whose footprint collides (and counts) are marked with a black x.
    """
    plt = _plt()
    n = max(len(items), 1)
    cols = min(cols, n)
    rows = (n + cols - 1) // cols
    h_over_w = (x_range[1] - x_range[0]) / (y_range[1] - y_range[0])
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.7 * h_over_w * rows + 0.4), squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, it in zip(axes.flat, items):
        ax.set_axis_on()
        for kind, pts in it["lanes"]:
            colour, ls, lw = LANE_STYLE.get(kind, ("#bdbdbd", "-", 0.8))
            _draw(ax, pts, color=colour, linestyle=ls, linewidth=lw)
        for b, obst, cat in zip(it["boxes"], it["obstacle"], it["categories"]):
            colour = ("#e65100" if cat.startswith("human.") else "#1565c0") if obst else "#9e9e9e"
            _draw(ax, _rect(*b), color=colour, linewidth=0.9)
        _draw(ax, _rect(*ego_box), color="black", linewidth=1.2)
        m = np.asarray(it["gt_mask"], bool)
        gt = np.vstack([[0.0, 0.0], np.asarray(it["gt"])[m]])
        _draw(ax, gt, color="#66bb6a", marker="o", markersize=6, linewidth=3.0, alpha=0.8, label="GT")  # wide, below
        pred = np.vstack([[0.0, 0.0], it["pred"]])
        _draw(ax, pred, color="#c62828", marker="o", markersize=2.5, linewidth=1.0, label="pred")
        hit = np.asarray(it["col"], bool)
        if hit.any():
            _draw(ax, np.asarray(it["pred"])[hit], "x", color="black", markersize=7, markeredgewidth=1.6)
        ax.set_xlim(-y_range[1], -y_range[0])
        ax.set_ylim(*x_range)
        ax.set_aspect("equal")
        ticks = np.arange(np.ceil(y_range[0] / 10) * 10, y_range[1] + 1e-6, 10)
        ax.set_xticks(-ticks, [f"{v:g}" for v in ticks])  # label the horizontal axis in y (left positive)
        ax.tick_params(labelsize=6)
        ax.set_xlabel("y (m, left)", fontsize=6)
        ax.set_ylabel("x (m, forward)", fontsize=6)
        flag = f", collides at {', '.join(f'{DT_S * (t + 1):g}s' for t in np.flatnonzero(hit))}" if hit.any() else ""
        ax.set_title(f"{it['token'][:12]}  L2 {it['l2']:.2f} m{flag}", fontsize=7)
    if items:
        from matplotlib.lines import Line2D

        ax0 = axes.flat[0]
        handles, _ = ax0.get_legend_handles_labels()
        handles += [Line2D([], [], color=c, label=l) for c, l in
                    (("#1565c0", "vehicle"), ("#e65100", "pedestrian"), ("#9e9e9e", "other box"), ("black", "ego"))]
        handles.append(Line2D([], [], color="black", marker="x", linestyle="", label="collision"))
        ax0.legend(handles=handles, fontsize=6, loc="lower left")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def plot_paired_differences(panels: list[tuple[str, list[tuple[str, float, float, float]]]], path, title: str = "",
                            versus: str = "baseline") -> None:
    """One panel per metric: each row's paired difference to its baseline (or to the row `versus`: a dot)
    with its 95 % interval (a bar), rows top to bottom, a line at 0. `panels`: [(metric label, [(row, mean,
    lo, hi), ...]), ...]; a row without an interval (not run) is listed with no mark."""
    plt = _plt()
    n = max(len(panels), 1)
    cols = min(n, 4)
    nrows = (n + cols - 1) // cols
    n_rows = max((len(p[1]) for p in panels), default=1)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.4 * cols, 0.9 + 0.32 * n_rows * nrows), squeeze=False)
    for ax in axes.flat:
        ax.set_axis_off()
    for ax, (label, rows) in zip(axes.flat, panels):
        ax.set_axis_on()
        y = np.arange(len(rows))[::-1]
        for yi, (name, m, lo, hi) in zip(y, rows):
            if m is None or not np.isfinite(m):
                ax.text(0.0, yi, "not run", fontsize=6, ha="center", va="center", color="#9e9e9e")
                continue
            colour = "#c62828" if lo > 0 or hi < 0 else "#1565c0"  # red: the interval excludes 0
            ax.errorbar([m], [yi], xerr=[[m - lo], [hi - m]], fmt="o", color=colour, ms=4, capsize=3, lw=1.2)
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_yticks(y, [r[0] for r in rows], fontsize=6)
        ax.tick_params(axis="x", labelsize=6)
        ax.set_title(f"d {label}", fontsize=8)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle((title + "\n" if title else "") + f"row - {versus}, 95 % bootstrap interval (red: excludes 0)",
                 fontsize=8)
    fig.tight_layout()
    _save(fig, path)
