"""scripts/pair_runs.py: two committed runs paired by sample, with the experiment tables' own interval."""
import importlib.util
import json
from pathlib import Path

import pytest

from vlp.core.errors import VLPError

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("pair_runs", REPO / "scripts" / "pair_runs.py")
P = importlib.util.module_from_spec(spec)
spec.loader.exec_module(P)
RUNS = REPO / "docs" / "results" / "runs"
BASE, TWIN = RUNS / "none_train-2becda6555", RUNS / "none_train-13c1b3e0af"  # learned planner, its blind twin
TABLE = REPO / "docs" / "results" / "issue23" / "learned-planner-5-seeds" / "planning" / "results.json"  # every seed both runs have


def _ci_row(text: str, label: str) -> list:
    line = next(ln for ln in text.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_it_gives_the_committed_tables_interval_with_the_sign_turned():
    """A = the baseline, B = its blind twin: the experiment table's 'blind twin minus baseline', negated."""
    if not (BASE.is_dir() and TWIN.is_dir() and TABLE.is_file()):
        pytest.fail("the committed learned-planner runs are part of the repository")
    ci = next(e for e in json.loads(TABLE.read_text())["rows"] if "blind twin" in e["name"])["paired_ci"]
    text = P.table(BASE, TWIN)
    both = sorted({p.name for p in BASE.glob("seed-*")} & {p.name for p in TWIN.glob("seed-*")})
    assert len(both) == ci["L2 avg"]["n_seeds"] >= 2  # the seeds both runs have, as the table pairs them
    assert f"seeds {', '.join(b.split('-')[1] for b in both)}," in text
    for label, key in (("L2 avg (m)", "L2 avg"), ("L2 scene-dep. (m)", "L2 avg scene-dep.")):
        cells = _ci_row(text, label)
        assert int(cells[1]) == ci[key]["n"] and int(cells[2]) == ci[key]["n_clusters"]
        c = ci[key]
        assert cells[5] == f"{-c['mean']:+.3f} [{-c['hi']:+.3f}, {-c['lo']:+.3f}]"
        assert float(cells[3]) - float(cells[4]) == pytest.approx(-c["mean"], abs=1.5e-3)
    assert _ci_row(P.table(BASE, TWIN, seeds={0}), "L2 avg (m)")[1] == str(ci["L2 avg"]["n"] // len(both))


def test_one_seeds_folder_and_missing_seeds_are_clear(tmp_path):
    one = P.table(BASE / "seed-1", TWIN, seeds={1})
    assert _ci_row(one, "L2 avg (m)")[5] == _ci_row(P.table(BASE, TWIN, seeds={1}), "L2 avg (m)")[5]
    with pytest.raises(VLPError, match="one seed's folder: pick the other side's seed with --seeds"):
        P.table(BASE / "seed-1", TWIN)
    with pytest.raises(VLPError, match="have no seed in common"):
        P.table(BASE, TWIN, seeds={7})
    run = tmp_path / "run" / "seed-0"
    run.mkdir(parents=True)
    with pytest.raises(VLPError, match=r"seed-0: no eval-val.samples.parquet"):
        P.table(tmp_path / "run", TWIN)
    assert P.main([str(tmp_path / "nothing"), str(TWIN)]) == 2
