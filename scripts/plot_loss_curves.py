"""Loss curves of training runs from their RUN/metrics.jsonl: one PNG and a Markdown table (issue 23).

    python scripts/plot_loss_curves.py --key loss_slp --out docs/results/slp-negatives.png \\
        "batch 2, in-batch only=out/runs/b2" "batch 2, K=64=out/runs/k64" ...

Each curve is the per-step logged value (the training rows, not the val rows) as a rolling mean over
`--window` steps; the table gives that mean at `--at` steps (the window ending there), the share of
the last `--tail` steps whose value is below 0.01 (a solved task: no signal), and the same for the
loss's accuracy column (`slp_acc` for `loss_slp`). For `loss_slp` / `loss_alp` a second panel divides
the curve by its chance level, the loss of features that tell nothing apart: (log(B + K) + log B) / 2
for batch B (train.batch_size) and K bank negatives (vlp.negatives, where vlp.negatives_for names the
loss; read from RUN/config.json).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_rows(run: Path, key: str) -> list[tuple[int, float, float | None]]:
    acc_key = key.replace("loss_", "") + "_acc"
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        if r.get("split") == "val" or r.get(key) is None:
            continue
        out.append((int(r["step"]), float(r[key]), r.get(acc_key)))
    if not out:
        sys.exit(f"{run / 'metrics.jsonl'}: no training rows with {key!r}")
    return out


def chance_level(run: Path, key: str) -> float | None:
    """(log(B + K) + log B) / 2 of the run's contrastive loss `key` (SLP: B = the batch size), else None."""
    import math

    if key != "loss_slp":
        return None  # ALP's N is the agents of the batch, different at every step
    cfg = json.loads((run / "config.json").read_text())
    b, vlp = cfg["train"]["batch_size"], cfg["vlp"]
    k = vlp.get("negatives", 0) if "slp" in vlp.get("negatives_for", "alp,slp").split(",") else 0
    return (math.log(b + k) + math.log(b)) / 2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="LABEL=RUN_FOLDER")
    ap.add_argument("--key", default="loss_slp")
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--tail", type=int, default=500)
    ap.add_argument("--at", default="250,500,1000,1500,2000,3000,4000")
    ap.add_argument("--out", required=True, help="the PNG to write")
    ap.add_argument("--title", default="")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    at = [int(s) for s in args.at.split(",")]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.5), dpi=110)
    lines = [f"| run | steps | chance | " + " | ".join(f"step {s}" for s in at)
             + f" | last {args.tail}: share of chance | last {args.tail}: steps < 0.01 | last {args.tail}: acc |",
             "|---|---:|---:|" + "---:|" * len(at) + "---:|---:|---:|"]
    for item in args.runs:
        label, _, folder = item.rpartition("=")
        rows = read_rows(Path(folder), args.key)
        steps = np.array([r[0] for r in rows])
        vals = np.array([r[1] for r in rows])
        accs = np.array([np.nan if r[2] is None else r[2] for r in rows], dtype=float)
        w = min(args.window, len(vals))
        smooth = np.convolve(vals, np.ones(w) / w, mode="valid")  # (n - w + 1,)
        ax.plot(steps[w - 1:], smooth, label=label, lw=1.1)
        chance = chance_level(Path(folder), args.key)
        if chance:
            ax2.plot(steps[w - 1:], smooth / chance, label=label, lw=1.1)
        cells = []
        for s in at:
            sel = (steps > s - args.window) & (steps <= s)
            cells.append(f"{vals[sel].mean():.3f}" if sel.any() and steps.max() >= s else "")
        tail = vals[-args.tail:]
        share = f"{tail.mean() / chance:.2f}" if chance else ""
        lines.append(f"| {label} | {steps.max()} | {chance:.2f} | " + " | ".join(cells)
                     + f" | {share} | {100 * (tail < 0.01).mean():.0f} % | {np.nanmean(accs[-args.tail:]):.2f} |")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("training step")
    ax.set_ylabel(f"{args.key} (rolling mean of {args.window} steps)")
    ax.set_title(args.title or f"{args.key} per step")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("training step")
    ax2.set_ylabel("the same / its chance level (log(B+K) + log B) / 2")
    ax2.set_title("share of the chance-level loss (1: features tell nothing apart)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
