"""BEV occupancy metrics beyond IoU at 0.5: average precision and IoU at a threshold chosen on train.

A focal-loss occupancy head is not calibrated at 0.5 (its probabilities of sparse classes sit
low), so IoU@0.5 alone can read "learns nothing" when the ranking is good. Reported per class:
- `iou@0.5`: IoU of `prob > 0.5` (the same as `vlp.eval.metrics.bev_iou` on the logits > 0);
- `iou@best`: IoU at the class's threshold from `best_thresholds` on *train* predictions
  (chosen on train, applied to the evaluated split: no peeking at val);
- `ap`: average precision over all cells of the split (exact: every distinct score a threshold;
  AP = sum over thresholds of (R_n - R_{n-1}) P_n, as scikit-learn's average_precision_score).
  A class with no positive cell gets NaN.
"""
from __future__ import annotations

import numpy as np

from vlp.eval.report import align_columns

THRESHOLDS = tuple(np.round(np.arange(0.05, 0.951, 0.05), 2))  # the grid best_thresholds searches


def _split(prob, gt):
    prob = np.asarray(prob, dtype=np.float32)
    gt = np.asarray(gt, dtype=bool)
    if prob.shape != gt.shape or prob.ndim != 4:
        raise ValueError(f"occupancy prob {prob.shape} and gt {gt.shape} must both be (N, K, H, W)")
    return prob, gt


def iou_at(prob, gt, thresholds) -> np.ndarray:
    """Per-class IoU (K,) of `prob > thresholds[k]` over the whole split; NaN for an empty union."""
    prob, gt = _split(prob, gt)
    t = np.asarray(thresholds, dtype=np.float32).reshape(1, -1, 1, 1)
    pred = prob > t
    inter = (pred & gt).sum(axis=(0, 2, 3)).astype(np.float64)
    union = (pred | gt).sum(axis=(0, 2, 3)).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


def best_thresholds(prob, gt, grid=THRESHOLDS) -> np.ndarray:
    """Per class, the threshold of `grid` with the highest IoU (ties: the lowest); 0.5 where no class cell is positive."""
    prob, gt = _split(prob, gt)
    K = prob.shape[1]
    ious = np.stack([iou_at(prob, gt, np.full(K, t)) for t in grid])  # (T, K)
    out = np.full(K, 0.5)
    for k in range(K):
        col = ious[:, k]
        if np.isfinite(col).any() and gt[:, k].any():
            out[k] = grid[int(np.nanargmax(col))]
    return out


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """Exact AP of one class: `scores`, `labels` flat; NaN without positives."""
    labels = np.asarray(labels, dtype=bool).ravel()
    n_pos = int(labels.sum())
    if n_pos == 0:
        return float("nan")
    scores = np.asarray(scores, dtype=np.float64).ravel()
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    tp = np.cumsum(y)
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]  # the last index of each distinct score
    tp_t = tp[last].astype(np.float64)
    precision = tp_t / (last + 1)
    recall = tp_t / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def occupancy_metrics(prob, gt, classes, thresholds=None) -> dict:
    """{class: {"iou@0.5", "iou@best", "threshold", "ap"}, "mean": {...}} over the split."""
    prob, gt = _split(prob, gt)
    K = prob.shape[1]
    if len(classes) != K:
        raise ValueError(f"{K} occupancy channels but {len(classes)} class names")
    thr = np.full(K, 0.5) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    i05 = iou_at(prob, gt, np.full(K, 0.5))
    ibest = iou_at(prob, gt, thr)
    ap = np.array([average_precision(prob[:, k], gt[:, k]) for k in range(K)])
    out = {c: {"iou@0.5": float(i05[k]), "iou@best": float(ibest[k]), "threshold": float(thr[k]), "ap": float(ap[k])}
           for k, c in enumerate(classes)}
    mean = lambda v: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")  # noqa: E731
    out["mean"] = {"iou@0.5": mean(i05), "iou@best": mean(ibest), "ap": mean(ap)}
    return out


def format_occupancy(rows: list[tuple[str, dict]]) -> str:
    """A text block: per row, per class IoU@0.5 / IoU@best(thr) / AP."""
    if not rows:
        return ""
    classes = [c for c in rows[0][1] if c != "mean"]
    head = ["", *(f"{c} IoU@.5/best/AP" for c in classes)]
    lines = []
    for name, occ in rows:
        cells = []
        for c in classes:
            m = occ[c]  # NaN (no positive cell) is None once the result went through JSON
            ok = all(isinstance(m.get(k), (int, float)) and np.isfinite(m[k]) for k in ("iou@0.5", "iou@best", "ap"))
            cells.append(f"{m['iou@0.5']:.3f}/{m['iou@best']:.3f}@{m['threshold']:.2f}/{m['ap']:.3f}" if ok else "-")
        lines.append([name, *cells])

    return align_columns(head, lines) + "\n(IoU@best: at the per-class threshold chosen on train predictions; AP over all BEV cells)"
