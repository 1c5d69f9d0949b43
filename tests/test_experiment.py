"""Experiment runner: the rows of each experiment, aggregation over seeds, resumability."""
import json
import math
from pathlib import Path

import pytest

from vlp.core.errors import VLPError
from vlp.experiments import experiment as X


def _res(l2, col, n=10):
    return {"L2": {"1s": l2 / 2, "2s": l2, "3s": l2 * 1.5, "avg": l2}, "col": {"1s": 0, "2s": col, "3s": col, "avg": col},
            "n_evaluated": n}


def _setup(tmp_path, seeds=(0, 1)):
    return X.Setup(dataroot=tmp_path / "d", work=tmp_path / "w", out=tmp_path / "o", seeds=seeds)


def test_planning_rows_are_the_papers_table_rows(tmp_path):
    rows = X.plan_rows("planning", _setup(tmp_path))
    assert [(r.name, r.vlp) for r in rows] == [("baseline", "none"), ("+SLP", "slp"), ("+ALP", "alp"),
                                                ("+ALP+SLP (VLP)", "alp,slp"), (X.BLIND_TWIN, "none")]
    assert [r.baseline for r in rows] == [True, False, False, False, False]
    # the blind twin is the baseline's training with the images zeroed: its own run key
    setup = _setup(tmp_path)
    assert X.train_args(rows[-1], setup) == X.train_args(rows[0], setup) + ["--set", "model.images=false"]
    assert X.run_dir_for(rows[-1], 0, setup) != X.run_dir_for(rows[0], 0, setup)
    # and every planning table carries the reference rows, one set per group, evaluated as baselines
    refs = X.reference_rows(rows)
    assert [r.reference for r in refs] == list(X.REFERENCES) and all(r.eval_split == "val" for r in refs)
    city = X.reference_rows(X.plan_rows("new-city", setup))
    assert len(city) == 2 * len(X.REFERENCES) and {r.group for r in city} == {"boston->singapore", "singapore->boston"}


def test_a_reference_row_is_evaluated_with_the_baseline_command_once(tmp_path, monkeypatch):
    setup = _setup(tmp_path, seeds=(1,))
    row = X.reference_rows(X.plan_rows("planning", setup))[3]
    assert row.reference == "ego-mlp-full"
    run_dir = X.run_dir_for(row, 1, setup)
    calls = []

    def fake_cli(argv, log, threads=0):
        calls.append(argv)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "eval-val.json").write_text(json.dumps(_res(0.5, 0.1)))

    monkeypatch.setattr(X, "run_cli", fake_cli)
    assert X.run_one(row, 1, setup)["L2"]["avg"] == 0.5
    argv = calls[0]
    assert argv[:3] == ["evaluate", "--baseline", "ego-mlp-full"]
    assert argv[argv.index("--seed") + 1] == "1" and argv[argv.index("--out") + 1] == str(run_dir)
    X.run_one(row, 1, setup)
    assert len(calls) == 1  # cached


def test_new_city_trains_on_one_city_and_tests_on_the_other(tmp_path):
    rows = X.plan_rows("new-city", _setup(tmp_path))
    assert {(r.train_split, r.eval_split) for r in rows} == {("train&city:boston", "city:singapore"),
                                                             ("train&city:singapore", "city:boston")}
    assert sum(r.baseline for r in rows) == 2  # one baseline per direction


def test_prompt_fields_has_every_variant(tmp_path):
    rows = X.plan_rows("prompt-fields", _setup(tmp_path))
    assert sorted(r.variant for r in rows if not r.baseline) == sorted(X.VARIANTS)


def test_lm_experiment_rows_are_two_lms_and_the_controls_plus_any_other_cache(tmp_path):
    rows = X.plan_rows("lm", _setup(tmp_path))
    vlp = [r for r in rows if not r.baseline]
    assert [r.lm for r in vlp] == ["minilm", "mpnet", "random", "shuffled:minilm", "fields"]
    assert [r.kind for r in vlp][:2] == ["pretrained LM"] * 2 and all(r.kind.startswith("control") for r in vlp[2:])
    (tmp_path / "w" / "embeddings" / "gpt2").mkdir(parents=True)
    (tmp_path / "w" / "embeddings" / "gpt2" / "manifest.json").write_text("{}")
    assert [r.lm for r in X.plan_rows("lm", _setup(tmp_path)) if not r.baseline][-1] == "gpt2"


def test_lm_rows_with_slp_alone_reuse_the_planning_slp_run(tmp_path):
    setup = _setup(tmp_path)
    setup.losses = "slp"
    rows = X.plan_rows("lm", setup)
    vlp = [r for r in rows if not r.baseline]
    assert [r.name for r in vlp] == ["+SLP minilm", "+SLP mpnet", "+SLP random", "+SLP shuffled:minilm", "+SLP fields"]
    assert {r.vlp for r in vlp} == {"slp"} and rows[0].vlp == "none"
    # the minilm row trains what the planning experiment's +SLP row trains: one run, shared
    slp = {r.name: r for r in X.plan_rows("planning", _setup(tmp_path))}["+SLP"]
    assert X.run_dir_for(vlp[0], 0, setup) == X.run_dir_for(slp, 0, _setup(tmp_path))
    assert X.run_dir_for(vlp[2], 0, setup) != X.run_dir_for(vlp[0], 0, setup)
    # ALP+SLP's rows keep their names and runs; the spelling of --losses does not matter
    setup.losses = "slp,alp"
    assert [r.name for r in X.plan_rows("lm", setup)][1] == "VLP minilm"
    assert [r.vlp for r in X.plan_rows("prompt-fields", setup)][1:] == ["alp,slp"] * len(X.VARIANTS)
    setup.losses = "alp"
    assert all(r.name.startswith("+ALP ") and r.vlp == "alp" for r in X.plan_rows("prompt-fields", setup)[1:])
    setup.losses = "slp,depth"
    with pytest.raises(VLPError, match="--losses 'slp,depth'.*alp,slp, slp, alp"):
        X.plan_rows("lm", setup)


def test_lm_table_names_each_rows_kind(tmp_path):
    setup = _setup(tmp_path, seeds=(0,))
    rows = X.plan_rows("lm", setup)
    s = X.summarise("lm", rows, {r.name: [_res(1.0, 0.1)] for r in rows}, setup)
    md = X.markdown(s, setup, 1.0)
    assert "| VLP minilm (pretrained LM) |" in md and "| VLP mpnet (pretrained LM) |" in md
    assert "| VLP random (control: random vector per text) |" in md and "| VLP fields (control: prompt fields, no LM) |" in md
    assert "| VLP shuffled:minilm (control: minilm vectors shuffled within kind) |" in md and "| baseline |" in md
    assert [e["kind"] for e in s["rows"]][:2] == ["", "pretrained LM"]


def test_lm_inputs_embed_an_lm_before_its_shuffled_control(tmp_path, monkeypatch):
    setup = _setup(tmp_path)
    calls = []
    monkeypatch.setattr(X, "run_cli", lambda argv, log: calls.append(argv))
    X.ensure_inputs(X.plan_rows("lm", setup), setup, tmp_path / "o")
    lms = [c[c.index("--lm") + 1] for c in calls if c[0] == "embed"]
    assert sorted(lms) == sorted(X.LM_ROWS) and lms.index("minilm") < lms.index("shuffled:minilm")


def test_unknown_experiment_is_an_error(tmp_path):
    with pytest.raises(VLPError, match="planning"):
        X.plan_rows("nope", _setup(tmp_path))


def test_summary_mean_std_and_change_vs_baseline(tmp_path):
    setup = _setup(tmp_path)
    rows = X.plan_rows("planning", setup)[:2]
    results = {"baseline": [_res(1.0, 0.4), _res(2.0, 0.6)], "+SLP": [_res(0.5, 0.2), _res(1.0, 0.4)]}
    s = X.summarise("planning", rows, results, setup)
    base, slp = s["rows"]
    assert base["metrics"]["L2 avg"]["mean"] == pytest.approx(1.5)
    assert base["metrics"]["L2 avg"]["std"] == pytest.approx(math.sqrt(0.5))  # sample std of (1, 2)
    assert slp["metrics"]["L2 avg"]["change_pct"] == pytest.approx(-50.0)
    assert slp["metrics"]["Col% avg"]["change_pct"] == pytest.approx(-40.0)
    md = X.markdown(s, setup, 60.0)
    assert "| +SLP |" in md and "-50.0 %" in md and "0.750 +- 0.354" in md
    # paired per seed: (0.5 - 1.0, 1.0 - 2.0) = (-0.5, -1.0)
    assert slp["metrics"]["L2 avg"]["paired_delta"] == pytest.approx({"mean": -0.75, "std": math.sqrt(0.125), "n": 2})
    assert "-0.750 +- 0.354" in md
    assert "| +SLP | 0.500 | 1.000 | 0.200 | 0.400 |" in md  # the per-seed table: L2 avg s0 s1, Col% avg s0 s1
    assert "paired_delta" not in base["metrics"]["L2 avg"]


def test_run_one_skips_a_finished_run_and_resumes_a_started_one(tmp_path, monkeypatch):
    setup = _setup(tmp_path, seeds=(0,))
    row = X.plan_rows("planning", setup)[0]
    run_dir = X.run_dir_for(row, 0, setup)
    calls = []

    def fake_cli(argv, log, threads=0):
        calls.append(argv)
        if argv[0] == "evaluate":  # as cli.py evaluate: the JSON and the per-sample results beside it
            (run_dir / "eval-val.json").write_text(json.dumps(_res(1.0, 0.1)))
            (run_dir / "eval-val.samples.parquet").write_bytes(b"x")

    monkeypatch.setattr(X, "run_cli", fake_cli)
    ckpt = run_dir / "checkpoints"
    ckpt.mkdir(parents=True)
    (ckpt / "last.pt").write_bytes(b"x")
    res = X.run_one(row, 0, setup)
    assert res["L2"]["avg"] == 1.0
    assert [c[0] for c in calls] == ["train", "evaluate"] and "--resume" in calls[0]
    calls.clear()
    assert X.run_one(row, 0, setup)["L2"]["avg"] == 1.0
    assert calls == []  # finished: not retrained, not re-evaluated
    assert X.results_dir_for(row, 0, setup).is_relative_to(setup.out / "results")  # committed
    # an eval from before per-sample results existed, never committed: evaluated again, not retrained
    import shutil

    shutil.rmtree(X.results_dir_for(row, 0, setup))
    (run_dir / "eval-val.samples.parquet").unlink()
    assert X.run_one(row, 0, setup)["_samples_file"].endswith("eval-val.samples.parquet")
    assert [c[0] for c in calls] == ["evaluate"]


def test_identical_runs_are_shared_across_experiments(tmp_path):
    setup = _setup(tmp_path)
    planning = {r.name: r for r in X.plan_rows("planning", setup)}
    fields = {r.name: r for r in X.plan_rows("prompt-fields", setup)}
    assert X.run_dir_for(planning["baseline"], 0, setup) == X.run_dir_for(fields["baseline"], 0, setup)
    assert X.run_dir_for(planning["+ALP+SLP (VLP)"], 1, setup) == X.run_dir_for(fields["VLP full"], 1, setup)
    assert X.run_dir_for(fields["VLP full"], 0, setup) != X.run_dir_for(fields["VLP no-label"], 0, setup)
    assert X.run_dir_for(planning["baseline"], 0, setup) != X.run_dir_for(planning["baseline"], 1, setup)
    longer = X.Setup(dataroot=setup.dataroot, work=setup.work, out=setup.out, epochs=20)
    assert X.run_dir_for(planning["baseline"], 0, setup) != X.run_dir_for(planning["baseline"], 0, longer)
    # a baseline never reads the LM cache: the LM does not change which run it is
    other_lm = X.Row("baseline", vlp="none", lm="gpt2", baseline=True)
    assert X.run_dir_for(other_lm, 0, setup) == X.run_dir_for(planning["baseline"], 0, setup)


def test_jobs_run_side_by_side_with_split_threads(tmp_path, monkeypatch):
    import threading

    setup = _setup(tmp_path, seeds=(0, 1))
    setup.jobs = 2
    rows = X.plan_rows("planning", setup)[:2]
    active, peak, seen_threads = [0], [0], set()
    gate = threading.Lock()

    def fake_run_one(row, seed, s, threads=0):
        with gate:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
            seen_threads.add(threads)
        import time
        time.sleep(0.05)
        with gate:
            active[0] -= 1
        return _res(1.0 + seed, 0.1)

    monkeypatch.setattr(X, "run_one", fake_run_one)
    monkeypatch.setattr(X.os, "cpu_count", lambda: 2)
    res = X.run_all("planning", rows, setup)
    assert peak[0] == 2 and seen_threads == {1}
    assert [r["L2"]["avg"] for r in res["baseline"]] == [1.0, 2.0]  # results land in seed order
    # --threads N overrides the split, also for one job (a 1-thread run beside other work)
    setup.jobs, setup.threads = 1, 1
    seen_threads.clear()
    X.run_all("planning", rows, setup)
    assert seen_threads == {1}
    setup.threads = 0
    seen_threads.clear()
    X.run_all("planning", rows, setup)
    assert seen_threads == {0}  # one job, no --threads: torch's default


def test_inputs_reembed_new_variants_with_the_caches_compute_dtype(tmp_path, monkeypatch):
    setup = _setup(tmp_path)
    rows = X.plan_rows("prompt-fields", setup)
    man = tmp_path / "w" / "embeddings" / "minilm" / "manifest.json"
    man.parent.mkdir(parents=True)
    man.write_text(json.dumps({"format": 1, "lm": "minilm", "compute_dtype": "bf16"}))
    calls = []
    monkeypatch.setattr(X, "run_cli", lambda argv, log: calls.append(argv))
    X.ensure_inputs(rows, setup, tmp_path / "o")
    assert calls[0][0] == "build-prompts" and calls[0][-1] == ",".join(sorted(X.VARIANTS))
    assert calls[1][:5] == ["embed", "--work", str(tmp_path / "w"), "--lm", "minilm"]
    assert calls[1][5:] == ["--dtype", "bf16"]  # a cache's dtype is part of its key: never mixed


def test_inputs_keep_the_variants_already_rendered(tmp_path, monkeypatch):
    setup = _setup(tmp_path)
    man = tmp_path / "w" / "prompts" / "manifest.json"
    man.parent.mkdir(parents=True)
    man.write_text(json.dumps({"inputs": {"variants": ["full", "no-traj"]}}))
    calls = []
    monkeypatch.setattr(X, "run_cli", lambda argv, log: calls.append(argv))
    X.ensure_inputs(X.plan_rows("planning", setup), setup, tmp_path / "o")
    assert calls[0][0] == "build-prompts" and calls[0][-1] == "full,no-traj"  # not a rebuild with `full` alone


def test_rows_selects_a_subset_and_names_the_rows_it_knows(tmp_path):
    rows = X.plan_rows("prompt-fields", _setup(tmp_path))
    assert [r.name for r in X.select_rows(rows, ("VLP no-traj", "baseline"))] == ["baseline", "VLP no-traj"]
    assert X.select_rows(rows, ()) == rows
    with pytest.raises(VLPError, match="'VLP no-thing'.*'VLP no-label'"):
        X.select_rows(rows, ("VLP no-thing",))


def _samples_file(path, l2_per_sample, n_scenes=8, per_scene=5):
    """A per-sample results file whose samples all have the given L2 at every step (no collisions)."""
    from data.io import write_parquet_atomic
    import numpy as np
    import pyarrow as pa

    n = n_scenes * per_scene
    toks = [f"s{i}" for i in range(n)]
    write_parquet_atomic(path, pa.table({
        "sample_token": np.repeat(toks, 6), "scene_token": np.repeat([f"sc{i // per_scene}" for i in range(n)], 6),
        "scene_name": [""] * 6 * n, "step": np.tile(np.arange(6), n), "evaluated": [True] * 6 * n,
        "gt_valid": [True] * 6 * n, "l2": np.repeat(np.asarray(l2_per_sample, float), 6),
        "col": [False] * 6 * n, "curb": [False] * 6 * n}))
    return str(path)


def test_tables_give_a_scene_bootstrap_interval_of_the_paired_difference(tmp_path):
    import numpy as np

    setup = _setup(tmp_path)
    rows = X.plan_rows("planning", setup)[:2]
    rng = np.random.default_rng(0)
    base_l2 = [1.0 + rng.normal(0, 0.3, 40) for _ in setup.seeds]  # per seed, 8 scenes x 5 frames
    results = {"baseline": [], "+SLP": []}
    for s, b in zip(setup.seeds, base_l2):
        scene_shift = np.repeat(rng.normal(0, 0.05, 8), 5)
        results["baseline"].append({**_res(b.mean(), 0.0), "_samples_file": _samples_file(tmp_path / f"b{s}.parquet", b)})
        results["+SLP"].append({**_res(b.mean() - 0.2, 0.0),
                                "_samples_file": _samples_file(tmp_path / f"r{s}.parquet", b - 0.2 + scene_shift)})
    summary = X.summarise("planning", rows, results, setup)
    ci = summary["rows"][1]["paired_ci"]["L2 avg"]
    assert ci["lo"] < -0.2 < ci["hi"] < 0 and ci["p"] < 0.01 and ci["n_clusters"] == 8 and ci["n"] == 80
    assert summary["rows"][1]["paired_ci"]["Col% avg"]["mean"] == 0.0
    assert "paired_ci" not in summary["rows"][0]
    md = X.markdown(summary, setup, 1.0)
    assert "d L2 avg 95% CI" in md and "p L2 avg" in md and "scene-clustered bootstrap" in md
    assert f"{ci['mean']:+.3f} [{ci['lo']:+.3f}, {ci['hi']:+.3f}]" in md
    assert "Scenes resampled by the bootstrap: 8." in md and "seeds)" not in md.split("| +SLP |")[1].split("\n")[0]
    # a row that lacks a seed's per-sample results is paired on the seeds it has, and its cell says so
    results["+SLP"][1] = _res(0.8, 0.0)
    summary = X.summarise("planning", rows, results, setup)
    one = summary["rows"][1]["paired_ci"]["L2 avg"]
    assert (one["n_seeds"], one["n_seeds_asked"], one["n"]) == (1, 2, 40)
    assert f"{one['mean']:+.3f} [{one['lo']:+.3f}, {one['hi']:+.3f}] (1/2 seeds)" in X.markdown(summary, setup, 1.0)


def test_versus_pairs_every_row_with_the_named_row_instead_of_the_baseline(tmp_path):
    import numpy as np

    setup = _setup(tmp_path)
    setup.versus = "+SLP"
    rows = X.plan_rows("planning", setup)[:3]  # baseline, +SLP, +ALP
    rng = np.random.default_rng(1)
    results = {"baseline": [], "+SLP": [], "+ALP": []}
    for s in setup.seeds:
        b = 1.0 + rng.normal(0, 0.3, 40)
        for name, shift in (("baseline", 0.0), ("+SLP", -0.2), ("+ALP", -0.1)):
            results[name].append({**_res(b.mean() + shift, 0.0),
                                  "_samples_file": _samples_file(tmp_path / f"{name}{s}.parquet", b + shift)})
    summary = X.summarise("planning", rows, results, setup)
    base, slp, alp = summary["rows"]
    assert summary["versus"] == "+SLP" and "paired_ci" not in slp
    assert alp["paired_ci"]["L2 avg"]["mean"] == pytest.approx(0.1)  # +ALP - +SLP, not +ALP - baseline
    assert base["paired_ci"]["L2 avg"]["mean"] == pytest.approx(0.2)
    assert alp["metrics"]["L2 avg"]["paired_delta"]["mean"] == pytest.approx(0.1)
    md = X.markdown(summary, setup, 1.0)
    assert "relative to the row `+SLP` (--versus)" in md and "(row - `+SLP`, the same sample" in md
    # a row that is not in the invocation is an error that lists the rows
    setup.versus = "VLP nope"
    with pytest.raises(VLPError, match="--versus: no row 'VLP nope'.*'baseline'"):
        X.experiment_rows("planning", setup)
    setup.versus, setup.rows = "+SLP", ("baseline",)
    with pytest.raises(VLPError, match=r"--versus: no row '\+SLP'.*'baseline', 'const-vel'"):
        X.experiment_rows("planning", setup)
    setup.rows = ("baseline", "+SLP")
    assert [r.name for r in X.experiment_rows("planning", setup)][:2] == ["baseline", "+SLP"]


def test_results_without_per_sample_files_show_no_interval(tmp_path):
    setup = _setup(tmp_path)
    rows = X.plan_rows("planning", setup)[:2]
    summary = X.summarise("planning", rows, {"baseline": [_res(1, 0)] * 2, "+SLP": [_res(0.5, 0)] * 2}, setup)
    assert summary["rows"][1]["paired_ci"]["L2 avg"] is None
    assert "| - | - |" in X.markdown(summary, setup, 1.0)


def test_a_run_that_another_process_is_training_is_waited_for_said_and_then_read(tmp_path):
    import fcntl
    import logging
    import threading
    import time

    setup = _setup(tmp_path, seeds=(0,))
    row = X.plan_rows("planning", setup)[0]
    run_dir = X.run_dir_for(row, 0, setup)
    run_dir.mkdir(parents=True)
    eval_path = run_dir / X.eval_name(row.eval_split, setup.protocol)
    said: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            said.append(record.getMessage())

    logger, keep = logging.getLogger("vlp.experiments.experiment"), Keep()
    logger.addHandler(keep)
    old = logger.level
    logger.setLevel(logging.INFO)
    with open(run_dir.parent / "seed-0.lock", "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # "another process" holds the run

        def other_process_finishes():
            time.sleep(0.3)
            eval_path.write_text(json.dumps(_res(1.0, 0.1)))  # its eval (no checkpoint left to redo it from)
            fcntl.flock(held, fcntl.LOCK_UN)

        t = threading.Thread(target=other_process_finishes)
        t.start()
        try:
            res = X.run_one(row, 0, setup)
        finally:
            t.join()
            logger.removeHandler(keep)
            logger.setLevel(old)
    assert res["L2"]["avg"] == 1.0
    assert any("is being trained by another process; waiting for it" in m for m in said)


def test_pdms_columns_come_from_each_runs_pdms_evaluation(tmp_path, monkeypatch):
    setup = X.Setup(dataroot=tmp_path / "d", work=tmp_path / "w", out=tmp_path / "o", seeds=(0,), pdms=True)
    rows = X.plan_rows("planning", setup)[:2]
    calls = []

    def fake_cli(argv, log, threads=0):
        calls.append(argv)
        if argv[0] != "evaluate":
            return
        run_dir = Path(argv[argv.index("--run") + 1])
        score = 0.8
        if argv[argv.index("--protocol") + 1] == "pdms":
            (run_dir / "eval-val-pdms.json").write_text(json.dumps(
                {"protocol": "pdms", "pdms": {"PDMS": score, "NC": 1.0, "DAC": 1.0, "TTC": 1.0, "EP": score, "C": 1.0}}))
        else:
            (run_dir / "eval-val.json").write_text(json.dumps(_res(1.0, 0.1)))
            (run_dir / "eval-val.samples.parquet").write_bytes(b"x")

    monkeypatch.setattr(X, "run_cli", fake_cli)
    results = {}
    for r in rows:
        d = X.run_dir_for(r, 0, setup)
        (d / "checkpoints").mkdir(parents=True)
        (d / "checkpoints" / "last.pt").write_bytes(b"x")
        res = X.run_one(r, 0, setup)
        res.pop("_samples_file")  # a stand-in file: no paired intervals here
        results[r.name] = [res]
    assert sum("pdms" in c for c in calls) == 2  # one PDM-score evaluation per run
    s = X.summarise("planning", rows, results, setup, X.PDMS_METRICS)
    vals = [e["metrics"]["PDMS %"]["mean"] for e in s["rows"]]
    assert vals == [pytest.approx(80.0)] * 2 and s["rows"][0]["metrics"]["DAC %"]["mean"] == 100.0
    assert "PDMS %" in X.markdown(s, setup, 1.0)
    calls.clear()
    assert X.run_one(rows[0], 0, setup)["_pdms"]["pdms"]["NC"] == 100.0 and calls == []  # not evaluated again


def test_rows_selects_a_name_that_holds_commas(tmp_path):
    setup = _setup(tmp_path)
    rows = X.plan_rows("planning", setup)
    # what the CLI hands on: --rows split at every comma
    pieces = tuple("baseline,+ALP+SLP (VLP),baseline, blind twin (images zeroed)".split(","))
    picked = [r.name for r in X.select_rows(rows, pieces)]
    assert picked == ["baseline", "+ALP+SLP (VLP)", X.BLIND_TWIN]
    assert [r.name for r in X.select_rows(rows, ("baseline",))] == ["baseline"]
    with pytest.raises(VLPError, match="no row 'blind'"):
        X.select_rows(rows, ("baseline", "blind"))


def test_seeds_take_a_count_or_a_list(tmp_path):
    import argparse

    from vlp.cli.experiment import seed_list

    assert seed_list("3") == (0, 1, 2) and seed_list("1,2") == (1, 2) and seed_list("4") == (0, 1, 2, 3)
    assert seed_list("3,") == (3,)  # one seed alone ("3" is three seeds)
    for bad in ("0", "-1", "1,1", "a", "1,-2", "", ",", "3,,3"):
        with pytest.raises(argparse.ArgumentTypeError):
            seed_list(bad)


def test_a_committed_run_on_other_embeddings_than_the_works_is_refused(tmp_path, monkeypatch):
    """The run key names the LM, not its vectors: a committed VLP run that recorded its embedding cache
    (RUN/embeddings.json) is only read beside this WORK when the WORK's cache is the same one."""
    setup = _setup(tmp_path, seeds=(0,))
    row = next(r for r in X.plan_rows("planning", setup) if r.vlp == "alp,slp")
    run_dir = X.run_dir_for(row, 0, setup)
    cache = setup.work / "embeddings" / row.lm / "manifest.json"
    cache.parent.mkdir(parents=True)
    fp32 = {"lm": row.lm, "cache_key": "a" * 64, "compute_dtype": "fp32", "dtype": "float16"}
    cache.write_text(json.dumps(fp32))
    calls = []

    def fake_cli(argv, log, threads=0):
        calls.append(argv[0])
        if argv[0] == "train":  # as cli.py train: the checkpoint and the record of its embeddings
            (run_dir / "checkpoints").mkdir(parents=True)
            (run_dir / "checkpoints" / "last.pt").write_bytes(b"x")
            (run_dir / "embeddings.json").write_text(json.dumps(fp32))
        if argv[0] == "evaluate":
            (run_dir / "eval-val.json").write_text(json.dumps(_res(1.0, 0.1)))
            (run_dir / "eval-val.samples.parquet").write_bytes(b"x")

    monkeypatch.setattr(X, "run_cli", fake_cli)
    assert X.run_one(row, 0, setup)["L2"]["avg"] == 1.0 and calls == ["train", "evaluate"]
    folder = X.results_dir_for(row, 0, setup)
    assert json.loads((folder / "embeddings.json").read_text()) == fp32  # committed with the results
    calls.clear()
    assert X.run_one(row, 0, setup)["L2"]["avg"] == 1.0 and calls == []  # the same cache: read
    cache.write_text(json.dumps({**fp32, "cache_key": "b" * 64, "compute_dtype": "bf16"}))  # embedded again in bf16
    with pytest.raises(VLPError, match=rf"{folder} was trained on {row.lm} cache aaaaaaaaaaaa \(computed in fp32.*"
                                       rf"holds {row.lm} cache bbbbbbbbbbbb \(computed in bf16.*--lm {row.lm} --dtype fp32 --rebuild"):
        X.run_one(row, 0, setup)
    assert calls == []
    # the tables alone (no WORK) read it as committed
    tables = X.Setup(dataroot=None, work=None, out=setup.out, seeds=(0,), tables_only=True)
    assert X.run_one(row, 0, tables)["L2"]["avg"] == 1.0


def test_keep_going_runs_the_others_marks_the_failed_run_and_fails_at_the_end(tmp_path, monkeypatch):
    setup = _setup(tmp_path, seeds=(0, 1))
    rows = [r for r in X.plan_rows("planning", setup) if r.name in ("baseline", "+SLP")]
    calls = []

    def fake_run_one(row, seed, s, threads=0):
        calls.append((row.name, seed))
        if (row.name, seed) == ("baseline", 0):
            raise VLPError("`python cli.py train ...` failed (exit 1); log x.log:\n  Traceback ...")
        return _res(1.0 + seed, 0.1)

    monkeypatch.setattr(X, "run_one", fake_run_one)
    with pytest.raises(VLPError, match="failed"):  # without --keep-going the first failure stops the invocation
        X.run_all("planning", rows, setup)
    setup.keep_going, setup.figures, failed, calls[:] = True, False, [], []
    with pytest.raises(VLPError, match="failed"):  # nowhere to report it: not swallowed
        X.run_all("planning", rows, setup)
    calls[:] = []
    res = X.run_all("planning", rows, setup, failed)
    assert sorted(calls) == [("+SLP", 0), ("+SLP", 1), ("baseline", 0), ("baseline", 1)]  # every run was tried
    assert res["baseline"][0] is None and res["baseline"][1]["L2"]["avg"] == 2.0 and res["+SLP"][0]["L2"]["avg"] == 1.0
    assert failed == [("baseline", 0, "`python cli.py train ...` failed (exit 1); log x.log:")]
    monkeypatch.setattr(X, "experiment_rows", lambda name, s: rows)
    monkeypatch.setattr(X, "ensure_inputs", lambda *a: None)
    with pytest.raises(VLPError, match=r"planning: 1 run\(s\) failed .*not run.*\n  baseline seed 0: `python cli.py train"):
        X.run_experiment("planning", setup)
    assert "not run" in (setup.out / "planning" / "results.md").read_text()  # the tables were written first
