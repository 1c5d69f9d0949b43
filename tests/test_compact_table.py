"""scripts/compact_table.py: docs/results.md's compact tables, read from an experiment's results.json."""
import importlib.util
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("compact_table", Path(__file__).resolve().parents[1] / "scripts" / "compact_table.py")
C = importlib.util.module_from_spec(spec)
spec.loader.exec_module(C)


def _metric(vals, status=None):
    ok = [v for v in vals if v is not None]
    mean = sum(ok) / len(ok) if ok else float("nan")
    std = (sum((v - mean) ** 2 for v in ok) / (len(ok) - 1)) ** 0.5 if len(ok) > 1 else 0.0
    return {"mean": mean, "std": std, "per_seed": vals, "status": status or ["ok" if v is not None else "not run" for v in vals]}


def _row(name, l2, ci=None):
    m = {k: _metric([1.0, 2.0]) for k, _ in C.VALUES}
    m["L2 avg"] = _metric(l2)
    m["AP vehicle"] = _metric([None, None], ["n/a", "n/a"])
    e = {"name": name, "metrics": m}
    if ci is not None:
        e["paired_ci"] = {"L2 avg": ci, "Col% avg": None}
    return e


def test_compact_reads_means_seeds_and_intervals_from_the_summary():
    summary = {"rows": [_row("baseline", [1.0, 1.2]),
                        _row("VLP", [0.9, None], {"mean": -0.1234, "lo": -0.2, "hi": -0.01})], "versus": None}
    text = C.compact(summary)
    base, vlp = [ln for ln in text.splitlines() if ln.startswith("| baseline") or ln.startswith("| VLP")]
    assert base.startswith("| baseline | 2 | 1.100 +- 0.141 |") and "| n/a |" in base
    assert vlp.startswith("| VLP | 1 | 0.900 |")  # one seed with results: its value alone
    assert "| -0.123 [-0.200, -0.010] |" in vlp
    assert "d = row minus the baseline" in text
    summary["versus"] = "VLP"
    assert "d = row minus `VLP`" in C.compact(summary)
    assert C.compact(summary, ["VLP"]).count("\n| VLP") == 1 and "| baseline" not in C.compact(summary, ["VLP"])
    summary["rows"][1]["paired_ci"]["L2 avg"].update(n_seeds=1, n_seeds_asked=2)  # paired on the common seed
    assert "| -0.123 [-0.200, -0.010] (1/2 seeds) |" in C.compact(summary)
    summary["rows"].append(_row("baseline, blind twin (images zeroed)", [1.0, 1.0]))  # a name with a comma
    assert C.compact(summary, "VLP,baseline, blind twin (images zeroed)".split(",")).count("\n| ") == 2
    with pytest.raises(SystemExit, match="no row"):
        C.compact(summary, ["nope"])
