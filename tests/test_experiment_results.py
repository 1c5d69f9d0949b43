"""Results that live in the repository (vlp/experiments/results.py) and the runner built on them: a
committed run is skipped on a fresh clone, a file failing its checksum is a one-line error naming it,
`--tables-only` reproduces the live run's tables from the results folder alone, columns not run say so,
closed-loop intervals pair routes, and `--plan` sizes what is left from measured times.

The runs are stand-ins: `run_cli` is replaced by a writer of the files `cli.py train / evaluate / drive`
write (the same names and columns), with values chosen per row and seed."""
import json
import math
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from vlp.core.errors import VLPError
from vlp.core.fileio import forget_verified, write_parquet_atomic
from vlp.experiments import experiment as X
from vlp.experiments import results as R
from vlp.experiments import tables as T

N_SCENES, PER_SCENE = 6, 4


def _offset(run_dir: Path) -> float:
    """A value per run (row key and seed), so the rows differ and the seeds differ."""
    return (zlib.crc32(f"{run_dir.parent.name}/{run_dir.name}".encode()) % 1000) / 2000.0


def _samples(path: Path, l2: np.ndarray) -> None:
    n = len(l2)
    write_parquet_atomic(path, pa.table({
        "sample_token": np.repeat([f"s{i}" for i in range(n)], 6),
        "scene_token": np.repeat([f"sc{i // PER_SCENE}" for i in range(n)], 6),
        "scene_name": [""] * 6 * n, "step": np.tile(np.arange(6), n), "evaluated": [True] * 6 * n,
        "gt_valid": [True] * 6 * n, "l2": np.repeat(l2, 6), "col": np.tile([False] * 5 + [True], n) & (l2 > 1.2).repeat(6),
        "curb": [False] * 6 * n, "scene_dependent": np.repeat(np.arange(n) % 2 == 0, 6)}))


def _eval(run_dir: Path, stem: str, protocol: str, reference: bool) -> None:
    off = _offset(run_dir)
    n = N_SCENES * PER_SCENE
    rng = np.random.default_rng(zlib.crc32(stem.encode()))
    if protocol == "pdms":
        pdms = np.clip(0.6 + off - 0.05 * rng.random(n), 0, 1)
        write_parquet_atomic(run_dir / f"{stem}.samples.parquet", pa.table({
            "sample_token": [f"s{i}" for i in range(n)], "scene_token": [f"sc{i // PER_SCENE}" for i in range(n)],
            "scene_name": [""] * n, "evaluated": [True] * n, "pdms": pdms, "nc": [1.0] * n, "dac": [1.0] * n,
            "ttc": [1.0] * n, "ep": pdms, "c": [1.0] * n}))
        (run_dir / f"{stem}.json").write_text(json.dumps({"protocol": "pdms", "n_evaluated": n, "pdms": {
            "PDMS": float(pdms.mean()), "NC": 1.0, "DAC": 1.0, "TTC": 1.0, "EP": float(pdms.mean()), "C": 1.0}}))
        return
    l2 = 1.0 + off + 0.1 * rng.random(n)
    _samples(run_dir / f"{stem}.samples.parquet", l2)
    m = float(l2.mean())
    res = {"protocol": protocol, "n_evaluated": n, "L2": {"1s": m / 2, "2s": m, "3s": 1.5 * m, "avg": m},
           "col": {"1s": 0.0, "2s": 0.5, "3s": 1.0, "avg": 0.5}, "curb": {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": 0.0},
           "scene_dependent": {"L2": {"avg": m}, "col": {"avg": 0.5}, "curb": {"avg": 0.0}},
           "n_params": 0 if reference else 1234, "latency_ms": 1.0, "regime": "camera+ego"}
    if not reference:
        res["iou"] = {"vehicle": 0.1 + off, "pedestrian": None}
        res["occupancy"] = {"vehicle": {"ap": 0.2 + off}}
    (run_dir / f"{stem}.json").write_text(json.dumps(res))


def _drive(out: Path, run_dir: Path, n_routes: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    off = _offset(run_dir)
    ds = [min(100.0, 50.0 + 100 * off + 5 * j) for j in range(n_routes)]
    order = list(range(n_routes))[::-1] if off > 0.25 else list(range(n_routes))  # row order is not the pairing
    write_parquet_atomic(out / "drive.routes.parquet", pa.table({
        "route": order, "location": ["boston-seaport"] * n_routes, "seed": [json.dumps([0, 0, j, 20]) for j in order],
        "driving_score": [ds[j] for j in order], "completion": [ds[j] / 100 for j in order],
        "success": [ds[j] > 60 for j in order]}))
    (out / "drive.json").write_text(json.dumps({"driving_score": float(np.mean(ds)), "route_completion": float(np.mean(ds)),
                                                "success_rate": 100.0 * float(np.mean([d > 60 for d in ds])),
                                                "per_route": []}))


def fake_cli(calls: list, n_routes: int = 4):
    def run(argv, log, threads=0):
        calls.append(argv)
        if argv[0] == "train":
            d = Path(argv[argv.index("--out") + 1])
            (d / "checkpoints").mkdir(parents=True, exist_ok=True)
            (d / "checkpoints" / "last.pt").write_bytes(b"weights")
            (d / "config.json").write_text(json.dumps({"argv": [a for a in argv if a != "--resume"]}))
        elif argv[0] == "evaluate":
            ref = "--baseline" in argv
            d = Path(argv[argv.index("--out" if ref else "--run") + 1])
            d.mkdir(parents=True, exist_ok=True)
            if ref:
                (d / "config.json").write_text(json.dumps({"baseline": argv[2]}))
                (d / "model.pt").write_bytes(b"mlp")
            proto = argv[argv.index("--protocol") + 1]
            _eval(d, X.eval_name("val", proto)[: -len(".json")], proto, ref)
        elif argv[0] == "drive":
            out = Path(argv[argv.index("--out") + 1])
            _drive(out, out.parent, n_routes)
        return 0.25  # CPU seconds

    return run


def _setup(tmp_path, out="o", **kw):
    kw = {"seeds": (0, 1), "pdms": True, "vad": True, "drive_routes": 2, "results": tmp_path / "results",
          "figures": False, **kw}
    return X.Setup(dataroot=tmp_path / "d", work=tmp_path / "w", out=tmp_path / out, **kw)


@pytest.fixture
def runner(monkeypatch):
    calls = []
    monkeypatch.setattr(X, "run_cli", fake_cli(calls))
    monkeypatch.setattr(X, "ensure_inputs", lambda rows, setup, exp_dir: calls.append(["inputs", *(r.name for r in rows)]))
    forget_verified()
    return calls


def _live(tmp_path, runner, **kw):
    setup = _setup(tmp_path, **kw)
    setup.rows = ("baseline", "+SLP")
    exp = X.run_experiment("planning", setup)
    return setup, exp


def _tables(md: str) -> str:
    return "\n".join(line for line in md.splitlines() if not line.startswith("This invocation"))


def test_a_finished_run_is_committed_without_checkpoints_and_its_manifest_lists_every_file(tmp_path, runner):
    setup, _ = _live(tmp_path, runner)
    row = X.plan_rows("planning", setup)[1]
    folder = X.results_dir_for(row, 0, setup)
    assert folder.parent.parent == tmp_path / "results" and folder.name == "seed-0"
    man = json.loads((folder / "manifest.json").read_text())
    assert man["kind"] == "results" and man["seed"] == 0 and man["train_args"] == X.train_args(row, setup)
    on_disk = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != "manifest.json")
    assert sorted(man["files"]) == on_disk
    assert {"config.json", "experiment-times.json", "eval-val.json", "eval-val.samples.parquet", "eval-val-vad.json",
            "eval-val-pdms.samples.parquet", "drive-all-2x-seed0/drive.routes.parquet"} <= set(on_disk)
    assert not any("checkpoints" in f or f.endswith(".pt") for f in on_disk)
    ref = next(r for r in X.reference_rows([row]) if r.reference == "ego-mlp")
    assert "model.pt" not in R.read_committed(X.results_dir_for(ref, 0, setup))["files"]
    times = json.loads((folder / "experiment-times.json").read_text())
    assert set(times["stages"]) == {"train", "eval", "vad", "pdms", "drive"} and times["stages"]["train"]["cpu_s"] == 0.25
    assert not list(tmp_path.glob("results/*/*.tmp-*"))


def test_a_fresh_clone_skips_every_committed_run_and_runs_the_rest(tmp_path, runner):
    setup, _ = _live(tmp_path, runner)
    runner.clear()
    clone = _setup(tmp_path, out="fresh-clone")  # no out/ folder, no checkpoints: the results folder alone
    clone.rows = ("baseline", "+SLP", "+ALP")
    X.run_experiment("planning", clone)
    assert ["inputs", "+ALP"] in runner  # prompts / embeddings for the run to train alone
    runner[:] = [c for c in runner if c[0] != "inputs"]
    trained = {Path(c[c.index("--out") + 1]).parent for c in runner if c[0] == "train"}
    alp = X.plan_rows("planning", clone)[2]
    assert trained == {X.run_dir_for(alp, 0, clone).parent}  # +ALP alone; baseline, +SLP and the references skipped
    assert all(str(X.run_dir_for(alp, 0, clone).parent) in " ".join(c) for c in runner)
    assert R.read_committed(X.results_dir_for(alp, 1, clone)) is not None


def test_a_results_file_that_fails_its_checksum_is_a_one_line_error_naming_it(tmp_path, runner):
    setup, _ = _live(tmp_path, runner)
    row = X.plan_rows("planning", setup)[0]
    bad = X.results_dir_for(row, 1, setup) / "eval-val.samples.parquet"
    bad.write_bytes(bad.read_bytes()[:-8] + b"xxxxxxxx")
    forget_verified()
    runner.clear()
    with pytest.raises(VLPError) as e:
        X.run_experiment("planning", _setup(tmp_path, out="again", rows=("baseline",)))
    assert str(bad) in str(e.value) and "sha256" in str(e.value) and "\n" not in str(e.value)
    assert runner == []  # nothing run over a damaged results folder
    with pytest.raises(VLPError, match="eval-val.samples.parquet"):
        X.run_experiment("planning", _setup(tmp_path, out="tables", rows=("baseline",), tables_only=True))


def test_tables_only_prints_the_live_runs_tables_from_the_results_folder_alone(tmp_path, runner):
    setup, exp = _live(tmp_path, runner)
    live = (exp / "results.md").read_text()
    runner.clear()
    again = _setup(tmp_path, out="clone", tables_only=True, rows=("baseline", "+SLP"), figures=True)
    exp2 = X.run_experiment("planning", again)
    assert runner == []  # nothing trained or evaluated, no data read
    X.run_experiment("planning", _setup(tmp_path, out="clone2", rows=("baseline", "+SLP")))
    assert runner == []  # the same without --tables-only: every run is committed, no inputs built
    assert _tables((exp2 / "results.md").read_text()) == _tables(live)
    assert "--tables-only" in (exp2 / "results.md").read_text().splitlines()[-1]
    assert (exp2 / "paired.png").read_bytes()[:4] == b"\x89PNG" and (exp2 / "results.png").exists()
    for line in live.splitlines():  # every column of the live rows was run (const-vel-yaw has no closed loop)
        if line.startswith(("| baseline |", "| +SLP |")):
            assert "not run" not in line
        if line.startswith("| const-vel-yaw (") and "not run" in line:
            assert set(c.strip() for c in line.strip("|").split("|")[3:]) == {"not run"}


def test_columns_not_run_say_so_and_never_zero(tmp_path, runner):
    setup, exp = _live(tmp_path, runner, pdms=False, drive_routes=0)
    md = (exp / "results.md").read_text()
    pdms = md.split("### PDM score")[1].split("###")[0]
    drive = md.split("### Closed loop")[1].split("###")[0]
    for section in (pdms, drive):
        body = [line for line in section.splitlines() if line.startswith("| baseline |") or line.startswith("| +SLP |")]
        assert len(body) == 2
        for line in body:
            cells = [c.strip() for c in line.strip("|").split("|")][3:]
            assert cells and all(c in ("not run", "-") for c in cells), line
    # a reference planner has no perception: the evaluation ran, the value does not exist
    perception = md.split("### Perception")[1].split("Scenes resampled")[0]
    const = next(line for line in perception.splitlines() if line.startswith("| const-vel ("))
    assert "n/a" in const and "not run" not in const and "0.000" not in const
    base = next(line for line in perception.splitlines() if line.startswith("| baseline |"))
    assert "n/a" in base  # IoU pedestrian recorded as null


def test_a_partial_table_says_it_is_partial(tmp_path, runner):
    setup, _ = _live(tmp_path, runner)
    more = _setup(tmp_path, out="clone", tables_only=True, rows=("baseline", "+SLP", "+ALP"))
    md = (X.run_experiment("planning", more) / "results.md").read_text()
    n = 2 * (3 + len(X.REFERENCES))
    assert f"**Partial: {n - 2} of {n} runs have results**" in md
    alp = next(line for line in md.splitlines() if line.startswith("| +ALP |"))
    assert set(c.strip() for c in alp.strip("|").split("|")[3:]) <= {"not run", "-"}


def test_closed_loop_intervals_pair_the_same_route_and_resample_routes(tmp_path, runner):
    setup, exp = _live(tmp_path, runner)
    s = json.loads((exp / "results.json").read_text())
    slp = next(e for e in s["rows"] if e["name"] == "+SLP")
    ci = slp["paired_ci"]["DS"]
    rows = {r.name: r for r in X.plan_rows("planning", setup)}
    d = []
    for seed in setup.seeds:  # by hand: the same route's driving score, row minus baseline
        tab = {}
        for name in ("+SLP", "baseline"):
            f = X.results_dir_for(rows[name], seed, setup) / X.drive_dir(rows[name], setup) / "drive.routes.parquet"
            t = pa.parquet.read_table(f).to_pydict()
            tab[name] = dict(zip(t["seed"], t["driving_score"]))
        d += [tab["+SLP"][k] - tab["baseline"][k] for k in tab["baseline"]]
    assert ci["mean"] == pytest.approx(float(np.mean(d))) and ci["n"] == 8 and ci["n_clusters"] == 4
    assert ci["lo"] <= ci["mean"] <= ci["hi"]
    assert slp["metrics"]["DS"]["paired_delta"]["n"] == 2
    md = (exp / "results.md").read_text()
    assert f"{ci['mean']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]" in md.split("### Closed loop")[1]


def test_route_values_key_routes_by_location_and_seed():
    from vlp.eval.stats import paired_interval, route_values

    a = route_values({"route": [0, 1], "location": ["x", "x"], "seed": ["[1]", "[2]"], "driving_score": [10.0, 80.0],
                      "completion": [0.5, 1.0], "success": [False, True]})
    b = route_values({"route": [0, 1], "location": ["x", "x"], "seed": ["[2]", "[1]"], "driving_score": [70.0, 20.0],
                      "completion": [1.0, 0.5], "success": [True, False]})
    ci = paired_interval([a], [b], "DS", n_boot=200)
    assert ci["mean"] == pytest.approx(((10 - 20) + (80 - 70)) / 2) and ci["n_clusters"] == 2
    assert a["x/[2]"][1] == {"DS": 80.0, "RC %": 100.0, "success %": 100.0}


def test_a_later_stage_is_added_to_the_committed_run_and_keeps_what_was_there(tmp_path, runner):
    setup, _ = _live(tmp_path, runner, pdms=False)
    row = X.plan_rows("planning", setup)[0]
    before = R.read_committed(X.results_dir_for(row, 0, setup))["files"]
    runner.clear()
    _live(tmp_path, runner, pdms=True)
    assert {c[c.index("--protocol") + 1] for c in runner if c[0] == "evaluate"} == {"pdms"}  # only the new stage
    after = R.read_committed(X.results_dir_for(row, 0, setup))["files"]
    assert set(after) == set(before) | {"eval-val-pdms.json", "eval-val-pdms.samples.parquet"}
    assert after["eval-val.json"] == before["eval-val.json"]


def test_a_missing_stage_without_a_checkpoint_stays_not_run(tmp_path, runner):
    _live(tmp_path, runner, pdms=False)
    runner.clear()
    clone = _setup(tmp_path, out="clone", rows=("baseline", "+SLP"))  # pdms asked for, no checkpoints here
    md = (X.run_experiment("planning", clone) / "results.md").read_text()
    assert not any(c[0] == "train" for c in runner)  # never a silent retraining of a committed run
    assert all("--baseline" in c for c in runner)  # the reference planners need no checkpoint
    base = next(line for line in md.split("### PDM score")[1].splitlines() if line.startswith("| baseline |"))
    assert "not run" in base
    const = next(line for line in md.split("### PDM score")[1].splitlines() if line.startswith("| const-vel ("))
    cells = [c.strip() for c in const.strip("|").split("|")[3:]]
    assert "not run" not in cells[:7] and set(cells[7:]) == {"not run"}  # run; no baseline PDMS to pair with


def test_a_killed_commit_leaves_the_former_folder(tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "eval-val.json").write_text('{"a": 1}')
    folder = tmp_path / "results" / "key" / "seed-0"
    R.commit(run, folder, {"run": "key/seed-0"})
    before = (folder / "manifest.json").read_text()
    (run / "eval-val.json").write_text('{"a": 2}')
    (run / "eval-val-vad.json").write_text('{"b": 1}')
    real = R.shutil.copyfile
    n = [0]

    def dies(src, dst):
        n[0] += 1
        if n[0] == 2:
            raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(R.shutil, "copyfile", dies)
    with pytest.raises(KeyboardInterrupt):
        R.commit(run, folder, {"run": "key/seed-0"})
    assert (folder / "manifest.json").read_text() == before and json.loads((folder / "eval-val.json").read_text()) == {"a": 1}
    assert R.read_committed(folder) is not None and list(folder.parent.iterdir()) == [folder]


def test_plan_lists_what_is_done_and_sizes_the_rest_from_measured_times(tmp_path, runner, monkeypatch):
    setup, _ = _live(tmp_path, runner)
    rows = {r.name: r for r in X.plan_rows("planning", setup)}
    # measured: every train stage took 100 s wall, 150 s CPU (the stand-in runs measured ~0 s)
    for name in ("baseline", "+SLP"):
        for seed in setup.seeds:
            p = X.run_dir_for(rows[name], seed, setup) / "experiment-times.json"
            t = json.loads(p.read_text())
            t["stages"]["train"] = {"wall_s": 100.0, "cpu_s": 150.0}
            p.write_text(json.dumps(t))
    runner.clear()
    more = _setup(tmp_path, rows=("baseline", "+SLP", "+ALP"))
    text = X.plan("planning", more)
    assert runner == [] and not X.run_dir_for(rows["+ALP"], 0, more).exists()  # nothing run or made
    lines = text.splitlines()
    assert sum("| done (committed) |" in x for x in lines) == 2 * (2 + len(X.REFERENCES))
    alp = [x for x in lines if x.startswith("| +ALP |")]
    assert len(alp) == 2 and all("train, eval, vad, pdms, drive" in x for x in alp)
    cells = [c.strip() for c in alp[0].strip("|").split("|")]
    assert float(cells[4]) == pytest.approx(100.0 / 60, abs=0.05) and float(cells[5]) == pytest.approx(150.0 / 60, abs=0.05)
    assert "2 to do" in text and "nothing is run" in text


def test_plan_says_what_it_cannot_estimate(tmp_path, monkeypatch):
    monkeypatch.setattr(X, "run_cli", lambda *a, **k: pytest.fail("plan ran something"))
    text = X.plan("planning", _setup(tmp_path, rows=("baseline",), seeds=(0,)))
    assert "0 of 5 (row, seed) runs done; 5 to do" in text and "Not in the estimate" in text and "--rows baseline" in text
    # nothing measured: no row reads as 0 minutes, and the total is a lower bound
    base = [x for x in text.splitlines() if x.startswith("| baseline | 0 |")]
    assert len(base) == 1 and base[0].rstrip().endswith("| not measured | not measured |")
    assert "wall at least 0.0 min, CPU at least 0.0 min" in text


def test_paired_figure_has_a_panel_per_interval_metric(tmp_path, runner):
    setup, exp = _live(tmp_path, runner)
    s = json.loads((exp / "results.json").read_text())
    panels = T.paired_panels(s)
    assert [p[0] for p in panels] == list(T.INTERVAL_METRICS)
    slp = dict((name, (m, lo, hi)) for name, m, lo, hi in panels[0][1])["+SLP"]
    ci = next(e for e in s["rows"] if e["name"] == "+SLP")["paired_ci"]["L2 avg"]
    assert slp == (ci["mean"], ci["lo"], ci["hi"]) and all(math.isfinite(v) for v in slp)


def test_pdms_on_the_scene_dependent_split_averages_the_samples_the_open_loop_file_flags(tmp_path, runner):
    setup, exp = _live(tmp_path, runner, seeds=(0,))
    base = X.plan_rows("planning", setup)[0]
    folder = X.results_dir_for(base, 0, setup)
    pd = pa.parquet.read_table(folder / "eval-val-pdms.samples.parquet").to_pydict()
    flagged = {t for t, f in zip(*pa.parquet.read_table(folder / "eval-val.samples.parquet",
                                                        columns=["sample_token", "scene_dependent"]).to_pydict().values()) if f}
    want = 100.0 * np.mean([v for t, v in zip(pd["sample_token"], pd["pdms"]) if t in flagged])
    s = json.loads((exp / "results.json").read_text())
    got = s["rows"][0]["metrics"]["PDMS % scene-dep."]["mean"]
    assert 0 < len(flagged) < len(pd["sample_token"]) and got == pytest.approx(want)
    assert got != pytest.approx(s["rows"][0]["metrics"]["PDMS %"]["mean"])


def test_the_command_line_tables_only_and_plan_need_no_data_and_a_bad_file_is_exit_2(tmp_path, runner, capsys):
    import cli

    _live(tmp_path, runner, seeds=(0,))
    runner.clear()
    common = ["experiment", "planning", "--out", str(tmp_path / "cli-out"), "--results", str(tmp_path / "results"),
              "--seeds", "1", "--rows", "baseline,+SLP", "--drive-routes", "2"]
    assert cli.main([*common, "--plan"]) == 0
    out = capsys.readouterr().out
    assert "nothing is run" in out and f"{2 + len(X.REFERENCES)} of {2 + len(X.REFERENCES)} (row, seed) runs done" in out
    assert cli.main([*common, "--tables-only"]) == 0
    out = capsys.readouterr().out
    assert "### Closed loop" in out and "| +SLP |" in out and runner == []
    assert cli.main(["experiment", "planning", "--out", str(tmp_path / "x")]) == 2  # running needs the data
    assert "--dataroot and --work" in capsys.readouterr().err
    bad = next((tmp_path / "results").glob("none_*/seed-0/eval-val.json"))
    bad.write_text(bad.read_text().replace("1", "2", 1))
    forget_verified()
    assert cli.main([*common, "--tables-only"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err


def test_long_tail_reads_its_committed_results_and_says_what_to_run_without_them(tmp_path, monkeypatch):
    monkeypatch.setattr(X, "predict", lambda *a, **k: pytest.fail("long-tail predicted with committed results"))
    setup = _setup(tmp_path, seeds=(0,), pdms=False, vad=False, drive_routes=0, rows=("baseline",))
    row = X.plan_rows("long-tail", setup)[0]
    with pytest.raises(VLPError, match="experiment planning"):  # no checkpoint, nothing committed
        X.run_experiment("long-tail", setup)
    run = X.run_dir_for(row, 0, setup)
    run.mkdir(parents=True, exist_ok=True)
    _eval(run, X.long_tail_name("val", "stp3")[: -len(".json")], "stp3", False)
    R.commit(run, X.results_dir_for(row, 0, setup), X.identity(row, 0, setup))
    import shutil

    shutil.rmtree(setup.out)  # a fresh clone: the results folder alone
    md = (X.run_experiment("long-tail", setup) / "results.md").read_text()
    line = next(x for x in md.splitlines() if x.startswith("| baseline |"))
    l2 = json.loads((X.results_dir_for(row, 0, setup) / "eval-long-tail-val.json").read_text())["L2"]["avg"]
    assert f"| {l2:.3f} |" in line


def test_a_failing_stage_commits_what_was_done_before_it(tmp_path, monkeypatch):
    calls = []
    ok = fake_cli(calls)

    def no_drive(argv, log, threads=0):
        if argv[0] == "drive":
            raise VLPError("`python cli.py drive ...` failed (exit 2): not a synthetic dataroot")
        return ok(argv, log, threads)

    monkeypatch.setattr(X, "run_cli", no_drive)
    setup = _setup(tmp_path, seeds=(0,))
    row = X.plan_rows("planning", setup)[0]
    with pytest.raises(VLPError, match="not a synthetic dataroot"):
        X.run_one(row, 0, setup)
    files = R.read_committed(X.results_dir_for(row, 0, setup))["files"]
    assert {"eval-val.json", "eval-val-vad.json", "eval-val-pdms.json"} <= set(files)
    assert not any(f.startswith("drive-") for f in files)
    setup.drive_routes = 0
    calls.clear()
    assert X.run_one(row, 0, setup)["_pdms"] and calls == []  # the rest is committed: nothing redone


def test_the_header_names_the_training_options_every_trained_row_shares(tmp_path, runner):
    _, exp = _live(tmp_path, runner, set_items=["model.planner_base=none"])
    head = (exp / "results.md").read_text().split("###")[0]
    assert "preset small with `--set model.planner_base=none` for every trained row." in head
    _, plain = _live(tmp_path, runner, out="plain")
    assert "for every trained row" not in (plain / "results.md").read_text().split("###")[0]


def test_a_committed_run_of_another_dataset_is_refused_naming_it(tmp_path, runner, monkeypatch):
    """The run key names the training command, not the data: a results folder holds one dataset's runs, and a
    committed run whose samples are not the WORK's eval split is an error, not a silent reuse (a 176-scene
    experiment once read the default dataset's committed reference rows)."""
    setup = _setup(tmp_path, seeds=(0,), rows=("baseline",))
    X.run_experiment("planning", setup)  # commits the stand-in runs: samples s0 .. s23
    n = len(runner)
    monkeypatch.setattr(X, "split_tokens", lambda s, split: {f"s{i}" for i in range(N_SCENES * PER_SCENE)})
    X.run_experiment("planning", setup)  # the same dataset: read back, nothing run
    assert len(runner) == n
    other = {f"t{i}" for i in range(N_SCENES * PER_SCENE)}
    monkeypatch.setattr(X, "split_tokens", lambda s, split: other)
    with pytest.raises(VLPError, match=r"holds results of another dataset: 24 of the 24 samples .* --results DIR"):
        X.run_experiment("planning", setup)
    assert len(runner) == n  # nothing trained over it
    X.run_experiment("planning", X.Setup(**{**setup.__dict__, "tables_only": True}))  # tables read what is there

