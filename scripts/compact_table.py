"""The compact table of docs/results.md, cut from an experiment's results.json (`cli.py experiment ...`).

    .venv/bin/python scripts/compact_table.py docs/results/issue23/camera-only/planning/results.json [--rows A,B]

One line per row: the number of seeds with results, the mean (+- std over seeds) of L2 avg, L2 on the
scene-dependent split, collision, PDMS, the closed-loop driving score and vehicle AP, then the paired
differences with their 95 % intervals as the full table has them (row minus the table's baseline, or minus
its `--versus` row). Nothing is recomputed: every number is read from results.json.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's packages (vlp, data), as bench/ does

from vlp.experiments.experiment import join_row_names  # noqa: E402
from vlp.experiments.tables import NA, NOT_RUN, seeds_note  # noqa: E402

VALUES = [("L2 avg", "L2 avg (m)"), ("L2 avg scene-dep.", "L2 scene-dep."), ("Col% avg", "Col% avg"),
          ("PDMS %", "PDMS"), ("DS", "DS"), ("AP vehicle", "veh. AP")]
DIFFS = [("L2 avg", "d L2 avg [95 %]", 3), ("Col% avg", "d Col% avg [95 %]", 2), ("PDMS %", "d PDMS % [95 %]", 2),
         ("DS", "d DS [95 %]", 1)]
DECIMALS = {"PDMS %": 1, "DS": 1}


def value_cell(m: dict, label: str) -> str:
    ok = [v for v, s in zip(m["per_seed"], m["status"]) if s == "ok" and v is not None]
    if not ok:
        return NOT_RUN if all(s == NOT_RUN for s in m["status"]) else NA
    d = DECIMALS.get(label, 3)
    return f"{m['mean']:.{d}f}" + (f" +- {m['std']:.{d}f}" if len(ok) > 1 else "")


def diff_cell(ci: dict | None, decimals: int) -> str:
    if not ci or not math.isfinite(ci.get("lo", float("nan"))):
        return ""
    return f"{ci['mean']:+.{decimals}f} [{ci['lo']:+.{decimals}f}, {ci['hi']:+.{decimals}f}]{seeds_note(ci)}"


def compact(summary: dict, rows: list[str] | None = None) -> str:
    entries = summary["rows"]
    if rows:
        known = {e["name"] for e in entries}
        rows = join_row_names(rows, known)  # a name with commas in it (the blind twin's) is one row
        missing = [r for r in rows if r not in known]
        if missing:
            raise SystemExit(f"--rows: no row {missing} in this results.json; its rows: {sorted(known)}")
        entries = [e for e in entries if e["name"] in rows]
    head = ["row", "seeds"] + [h for _, h in VALUES] + [h for _, h, _ in DIFFS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in entries:
        m = e["metrics"]
        seeds = sum(1 for s in m["L2 avg"]["status"] if s == "ok")
        cells = [e["name"], str(seeds)] + [value_cell(m[k], k) for k, _ in VALUES]
        cells += [diff_cell((e.get("paired_ci") or {}).get(k), d) for k, _, d in DIFFS]
        lines.append("| " + " | ".join(cells) + " |")
    versus = summary.get("versus")
    return "\n".join(lines) + f"\n\n(d = row minus {'`' + versus + '`' if versus else 'the baseline'}.)\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", help="an experiment's results.json")
    ap.add_argument("--rows", help="only these rows, comma-separated (as `cli.py experiment --rows`)")
    args = ap.parse_args()
    path = Path(args.results)
    try:
        summary = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        sys.exit(f"{path}: cannot read an experiment summary ({e})")
    print(compact(summary, [r.strip() for r in args.rows.split(",")] if args.rows else None), end="")


if __name__ == "__main__":
    main()
