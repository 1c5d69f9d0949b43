"""BEV occupancy metrics beyond IoU at 0.5: average precision and IoU at a threshold chosen on train.

A focal-loss occupancy head is not calibrated at 0.5 (its probabilities of sparse classes sit
low), so IoU@0.5 alone can read "learns nothing" when the ranking is good. Reported per class:
- `iou@0.5`: IoU of `prob > 0.5` (the same as `vlp.eval.metrics.bev_iou` on the logits > 0);
- `iou@best`: IoU at the class's threshold from `best_thresholds` on *train* predictions
  (chosen on train, applied to the evaluated split: no peeking at val);
- `ap`: average precision over all cells of the split (exact: every distinct score a threshold;
  AP = sum over thresholds of (R_n - R_{n-1}) P_n, as scikit-learn's average_precision_score).
  A class with no positive cell gets NaN.

Beside them (issue 19, `evaluate --run`):
- **visible agents**: vehicle and pedestrian occupancy scored against the boxes of the agents a sensor saw
  (`vlp.core.contracts.visible`: >= 1 lidar or radar point, the rule ALP's agents use); the cells only unseen
  agents cover are ignored (neither positive nor negative): `agent_occupancy`, `occupancy_metrics(ignore=)`;
- **the location prior**: each BEV cell's frequency of the class on the train split, the same map for every
  sample (`location_prior`): the AP a model reaches without looking;
- **centre-distance detection AP** at 0.5 / 1 / 2 m (nuScenes' matching by centre distance): detections are
  the occupancy's local peaks (a cell at least as high as its 8 neighbours, prob >= `PEAK_MIN`) at their
  cell centres, matched greedily by score to the visible agents' centres in the grid (`centre_distance_ap`).
"""
from __future__ import annotations

import numpy as np

from vlp.eval.report import align_columns
from vlp.core.contracts import visible
from vlp.core.raster import box_masks
from vlp.eval.metrics import table_column
from vlp.model.data import VEHICLE_LABELS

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


def occupancy_metrics(prob, gt, classes, thresholds=None, ignore=None) -> dict:
    """{class: {"iou@0.5", "iou@best", "threshold", "ap"}, "mean": {...}} over the split.
    `ignore (N, K, H, W)` bool: cells left out of every count (e.g. those only unseen agents cover)."""
    prob, gt = _split(prob, gt)
    K = prob.shape[1]
    if len(classes) != K:
        raise ValueError(f"{K} occupancy channels but {len(classes)} class names")
    if ignore is not None:  # an ignored cell is neither predicted nor true: it drops out of IoU and AP
        ignore = np.asarray(ignore, dtype=bool)
        prob, gt = np.where(ignore, np.float32(-1.0), prob), gt & ~ignore
    thr = np.full(K, 0.5) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    i05 = iou_at(prob, gt, np.full(K, 0.5))
    ibest = iou_at(prob, gt, thr)
    keep = None if ignore is None else ~ignore
    ap = np.array([average_precision(prob[:, k] if keep is None else prob[:, k][keep[:, k]],
                                     gt[:, k] if keep is None else gt[:, k][keep[:, k]]) for k in range(K)])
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


# --------------------------------------------------------------------------- visible agents, prior, detection

AGENT_CLASSES = ("vehicle", "pedestrian")  # the occupancy channels that hold agents (vlp.model.data.OCC_CLASSES order)
PEAK_MIN = 0.05  # a local peak below this probability is no detection
CENTRE_DISTANCES_M = (0.5, 1.0, 2.0)


def agent_occupancy(agents, tokens, grid) -> dict:
    """Per sample of `tokens` (the agents table's rows of it): `visible (N, 2, H, W)` the vehicle / pedestrian
    cells of the agents a sensor saw (`vlp.core.contracts.visible`), `hidden` the cells only unseen agents cover,
    `centres` per class a list of (M, 2) centres of the visible agents inside the grid. The classes are the
    occupancy GT's (`vlp.model.data`: VEHICLE_LABELS, pedestrian)."""
    N, H, W = len(tokens), grid.bev_h, grid.bev_w
    vis = np.zeros((N, 2, H, W), bool)
    hid = np.zeros((N, 2, H, W), bool)
    centres = {c: [np.zeros((0, 2)) for _ in range(N)] for c in AGENT_CLASSES}
    index = {str(t): i for i, t in enumerate(tokens)}
    stok = table_column(agents, "sample_token").astype(str)
    label = table_column(agents, "label").astype(str)
    seen = visible(table_column(agents, "num_lidar_pts").astype(np.int64) + table_column(agents, "num_radar_pts").astype(np.int64))
    box = np.stack([table_column(agents, k).astype(np.float64) for k in ("x", "y", "l", "w", "yaw")], -1)
    cls = np.where(np.isin(label, list(VEHICLE_LABELS)), 0, np.where(label == "pedestrian", 1, -1))
    rows = np.flatnonzero(np.array([t in index for t in stok], bool) & (cls >= 0))
    for r_ in np.array_split(rows, max(1, len(rows) // 4096)) if len(rows) else []:
        masks = box_masks(box[r_], grid)  # (R, H, W)
        for j, r in enumerate(r_):
            (vis if seen[r] else hid)[index[stok[r]], cls[r]] |= masks[j]
    inside = grid.contains(box[:, 0], box[:, 1])
    for r in rows:
        if seen[r] and inside[r]:
            i, c = index[stok[r]], AGENT_CLASSES[cls[r]]
            centres[c][i] = np.vstack([centres[c][i], box[r, :2]])
    return {"visible": vis, "hidden": hid & ~vis, "centres": centres}


def location_prior(gt) -> np.ndarray:
    """`(K, H, W)` float32: each cell's frequency of each class over the samples `gt (N, K, H, W)` (train)."""
    gt = np.asarray(gt, dtype=bool)
    return gt.mean(axis=0).astype(np.float32) if len(gt) else np.zeros(gt.shape[1:], np.float32)


def peaks(prob, min_score: float = PEAK_MIN) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local maxima of `prob (N, H, W)`: (sample, row, col) of every cell >= its 8 neighbours and >= min_score."""
    p = np.asarray(prob, dtype=np.float32)
    pad = np.pad(p, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    H, W = p.shape[1:]
    nb = np.max(np.stack([pad[:, 1 + di:1 + di + H, 1 + dj:1 + dj + W] for di in (-1, 0, 1) for dj in (-1, 0, 1)
                          if (di, dj) != (0, 0)]), axis=0)
    n, r, c = np.nonzero((p >= nb) & (p >= min_score))
    return n, r, c


def centre_distance_ap(prob, centres: list, grid, distances=CENTRE_DISTANCES_M, min_score: float = PEAK_MIN) -> dict:
    """Detection AP of one class at each centre distance (nuScenes' matching, without its 10 % recall and
    precision floors): the peaks of `prob (N, H, W)` at their cell centres, sorted by score over the split, each
    matched to the nearest unmatched GT centre of its sample (`centres[n] (M, 2)`) within the distance; AP =
    sum over the ranked detections of (R_i - R_(i-1)) P_i. NaN without a GT centre; {"ap@0.5m": ...}."""
    n, r, c = peaks(prob, min_score)
    score = np.asarray(prob, dtype=np.float32)[n, r, c]
    xs, ys = grid.cell_centres()
    det = np.stack([np.asarray(xs)[r], np.asarray(ys)[c]], -1)
    order = np.argsort(-score, kind="stable")
    n_gt = sum(len(g) for g in centres)
    out = {}
    for d in distances:
        if n_gt == 0:
            out[f"ap@{d:g}m"] = float("nan")
            continue
        used = [np.zeros(len(g), bool) for g in centres]
        tp = np.zeros(len(order), bool)
        for k, j in enumerate(order):
            g = centres[n[j]]
            if len(g) == 0:
                continue
            dist = np.hypot(*(g - det[j]).T)
            dist[used[n[j]]] = np.inf
            m = int(np.argmin(dist))
            if dist[m] <= d:
                used[n[j]][m] = True
                tp[k] = True
        ctp = np.cumsum(tp)
        precision = ctp / np.arange(1, len(tp) + 1)
        recall = ctp / n_gt
        out[f"ap@{d:g}m"] = float(np.sum(np.diff(np.r_[0.0, recall]) * precision)) if len(tp) else 0.0
    out["n_gt"] = int(n_gt)
    out["n_detections"] = int(len(order))
    return out


def perception_beside_prior(prob, tokens, agents, grid, train_gt_visible, thresholds=None) -> dict:
    """The model's visible-agent occupancy metrics and centre-distance AP beside the location prior's.

    `prob (N, K, H, W)` the model's occupancy (channels 0, 1: vehicle, pedestrian), `train_gt_visible
    (M, 2, H, W)` the visible-agent GT of train samples (the prior's source), `thresholds` the model's
    per-class IoU thresholds chosen on train. -> {"rule", "model": {...}, "prior": {...}}."""
    occ = agent_occupancy(agents, tokens, grid)
    prior = location_prior(train_gt_visible)  # (2, H, W)
    prob = np.asarray(prob, dtype=np.float32)[:, : len(AGENT_CLASSES)]
    prior_prob = np.broadcast_to(prior, prob.shape)
    thr = None if thresholds is None else list(thresholds)[: len(AGENT_CLASSES)]
    prior_thr = best_thresholds(np.broadcast_to(prior, np.shape(train_gt_visible)), train_gt_visible) if len(train_gt_visible) else None
    out = {"rule": "agents with >= 1 lidar or radar point (vlp.core.contracts.visible); cells only unseen agents cover "
                   "are ignored; the prior is each cell's train frequency; detections are occupancy peaks",
           "n_train_samples_prior": int(len(train_gt_visible))}
    for name, p, t in (("model", prob, thr), ("prior", prior_prob, prior_thr)):
        m = occupancy_metrics(p, occ["visible"], AGENT_CLASSES, t, ignore=occ["hidden"])
        for k, c in enumerate(AGENT_CLASSES):
            m[c].update(centre_distance_ap(p[:, k], occ["centres"][c], grid))
        out[name] = m
    return out


def format_perception(rows: list[tuple[str, dict]]) -> str:
    """Per row: vehicle / pedestrian AP, IoU@best and centre-distance AP of the model and its location prior."""
    head = [""] + [f"{c} {m}" for c in AGENT_CLASSES for m in ("AP", "IoU@best", "cAP@0.5m", "cAP@1m", "cAP@2m")]
    lines = []
    f = lambda v: "-" if not isinstance(v, (int, float)) or not np.isfinite(v) else f"{v:.3f}"  # noqa: E731
    for name, per in rows:
        for who in ("model", "prior"):
            m = per[who]
            lines.append([f"{name} ({'location prior' if who == 'prior' else 'visible agents'})"]
                         + [f(m[c].get(k)) for c in AGENT_CLASSES for k in ("ap", "iou@best", "ap@0.5m", "ap@1m", "ap@2m")])
    return align_columns(head, lines) + ("\n(visible agents: >= 1 lidar or radar point, cells only unseen agents cover ignored; "
                                  "location prior: each BEV cell's train frequency; cAP: centre-distance AP of the "
                                  "occupancy's local peaks)")
