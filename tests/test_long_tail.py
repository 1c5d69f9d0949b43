"""Long-tail results from a run's committed per-sample results (issue 23): the runs committed on another
machine have no checkpoint here, and every planning metric is a mean over the per-sample (and per-step)
values the committed Parquet holds, so the long-tail samples' results are those values restricted to them.
The restriction must give what evaluating the same predictions on the subset gives."""
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from data.tables import build_tables, load_table
from vlp.core.errors import VLPError
from vlp.eval import evaluate as ev
from vlp.experiments import experiment as X
from vlp.experiments import results as R

from test_experiment_results import _setup, runner  # noqa: F401 (the fixture)


@pytest.fixture(scope="module")
def work(synth_root_noimg, tmp_path_factory):
    w = tmp_path_factory.mktemp("long_tail_work")
    build_tables(synth_root_noimg, None, w, progress=False)
    return w


def _noisy_predictions(samples, split="val", seed=0):
    """GT futures (the split's samples) plus noise that makes some of them collide and leave the road."""
    rows = ev.split_rows(samples, split)
    tokens = [str(t) for t in np.asarray(samples.column("sample_token").to_pylist(), dtype=object)[rows]]
    fut, mask, _ = ev.gt_futures_of(samples, tokens)
    rng = np.random.default_rng(seed)
    traj = np.where(mask[..., None], fut, 0.0) + rng.normal(0, 1.5, fut.shape) * np.arange(1, 7)[None, :, None] / 3
    return {"sample_token": tokens, "traj": traj}


@pytest.mark.parametrize("protocol", ["stp3", "vad", "uniad", "pdms"])
def test_restricting_committed_results_equals_evaluating_the_subset(work, synth_root_noimg, protocol):
    samples, agents, lanes = load_table(work, "samples"), load_table(work, "agents"), load_table(work, "lanes")
    pred = _noisy_predictions(samples)
    cfg = ev.EvalConfig(protocol=protocol)
    dataroot = synth_root_noimg if protocol == "pdms" else None
    full = ev.evaluate_predictions(pred, samples, agents, cfg, split="val", lanes=lanes, dataroot=dataroot)
    table = ev.sample_results(full, samples, "run-a")
    # every third sample, as a long-tail subset would be: scattered over the scenes
    keep = set(pred["sample_token"][::3])
    idx = [i for i, t in enumerate(pred["sample_token"]) if t in keep]
    sub_pred = {"sample_token": [pred["sample_token"][i] for i in idx], "traj": pred["traj"][idx]}
    split = "val (long-tail samples)"
    want = ev.public(ev.evaluate_predictions(sub_pred, samples, agents, cfg, split=split, lanes=lanes, dataroot=dataroot))
    got, got_table = ev.subset_result(json.loads(json.dumps(ev.public(full))), table, keep, split, "x.samples.parquet")
    assert got["derived_from"].startswith("x.samples.parquet") and got["split"] == split
    if protocol == "pdms":
        assert 0 < want["pdms"]["PDMS"] < 1 and want["n_evaluated"] > 10
        keys = ("n_samples", "n_evaluated", "n_excluded_no_full_future")
        assert {k: got[k] for k in keys} == {k: want[k] for k in keys}
        for k, v in want["pdms"].items():
            assert got["pdms"][k] == pytest.approx(v, abs=1e-6), k
        assert got["reference"]["PDMS"] == pytest.approx(want["reference"]["PDMS"], abs=1e-6)
        assert got["progress_m"] == pytest.approx(want["progress_m"], abs=1e-4)
    else:
        assert want["col"]["avg"] > 0 and want["curb"]["avg"] > 0  # the comparison covers collisions and curbs
        keys = ("n_samples", "n_evaluated", "n_excluded_no_full_future", "n_masked_steps", "n_gt_collision_steps")
        assert {k: got[k] for k in keys} == {k: want[k] for k in keys}
        for block in ("L2", "col", "curb", "gt_curb"):
            for h, v in want[block].items():
                assert got[block][h] == pytest.approx(v, abs=1e-5), (block, h)
        for k in ("L2", "col", "curb"):
            np.testing.assert_allclose(got["per_step"][k], want["per_step"][k], atol=1e-5)
        sd_g, sd_w = got["scene_dependent"], want["scene_dependent"]
        assert sd_g["n_samples"] == sd_w["n_samples"] > 0 and sd_g["n_evaluated"] == sd_w["n_evaluated"]
        for block in ("L2", "col", "curb"):
            for h, v in sd_w[block].items():
                assert sd_g[block][h] == pytest.approx(v, abs=1e-5), (block, h)
        assert "iou" not in got and "occupancy" not in got  # perception is not a per-sample mean
    # the per-sample table is the subset evaluation's, row for row
    again = ev.sample_results(ev.evaluate_predictions(sub_pred, samples, agents, cfg, split=split, lanes=lanes,
                                                      dataroot=dataroot), samples, "run-a")
    assert got_table.column_names == again.column_names and got_table.num_rows == again.num_rows
    for c in got_table.column_names:
        a, b = got_table.column(c).to_pylist(), again.column(c).to_pylist()
        if c in ("l2", "nc", "dac", "ttc", "ep", "c", "pdms", "progress_m", "ref_progress_m", "ref_pdms"):
            np.testing.assert_allclose(np.array(a, float), np.array(b, float), atol=1e-5, equal_nan=True)
        else:
            assert a == b, c


def test_a_table_out_of_order_is_refused_naming_the_file(work):
    samples, agents = load_table(work, "samples"), load_table(work, "agents")
    pred = _noisy_predictions(samples)
    full = ev.evaluate_predictions(pred, samples, agents, ev.EvalConfig(), split="val")
    table = ev.sample_results(full, samples, "r")
    shuffled = table.take(pa.array(np.random.default_rng(0).permutation(table.num_rows)))
    with pytest.raises(VLPError, match="bad.samples.parquet: not one row per"):
        ev.subset_result(ev.public(full), shuffled, set(pred["sample_token"]), "val (long-tail samples)", "bad.samples.parquet")
    with pytest.raises(VLPError, match="old.samples.parquet: no column 'pred_col'"):
        ev.subset_result(ev.public(full), table.drop(["pred_col"]), set(pred["sample_token"]), "x", "old.samples.parquet")


def _full_columns(path):
    """The stand-in runner's per-sample file with the columns a real evaluation writes beside them."""
    t = pq.read_table(path)
    if "step" in t.column_names:
        t = t.append_column("pred_col", t.column("col")).append_column("gt_col", pa.array([False] * t.num_rows))
    pq.write_table(t, path)


def test_long_tail_of_a_run_without_its_checkpoint_restricts_the_committed_results(tmp_path, monkeypatch, runner):  # noqa: F811
    setup = _setup(tmp_path, seeds=(0,), drive_routes=0, rows=("baseline",))
    X.run_experiment("planning", setup)  # trains (stand-in) and commits
    row = X.plan_rows("long-tail", setup)[0]
    folder, run_dir = X.results_dir_for(row, 0, setup), X.run_dir_for(row, 0, setup)
    for p in run_dir.glob("eval-*.samples.parquet"):  # committed again as a real evaluation writes them
        _full_columns(p)
    R.commit(run_dir, folder, X.identity(row, 0, setup))
    times_before = json.loads((folder / "experiment-times.json").read_text())
    shutil.rmtree(setup.out)  # a fresh clone: no checkpoint, only the committed results
    keep = {f"s{i}" for i in range(0, 24, 5)}
    monkeypatch.setattr(X, "long_tail_tokens", lambda s: keep)
    monkeypatch.setattr(X, "predict", lambda *a, **k: pytest.fail("long-tail predicted without a checkpoint"))
    X.run_experiment("long-tail", setup)
    man = R.read_committed(folder)
    assert {"eval-long-tail-val.json", "eval-long-tail-val.samples.parquet", "eval-long-tail-val-vad.json",
            "eval-long-tail-val-pdms.samples.parquet", "eval-val.json", "config.json"} <= set(man["files"])
    lt = json.loads((folder / "eval-long-tail-val.json").read_text())
    whole = pq.read_table(folder / "eval-val.samples.parquet").to_pydict()
    l2 = [v for t, v in zip(whole["sample_token"], whole["l2"]) if t in keep]
    assert lt["L2"]["avg"] == pytest.approx(np.mean(l2), abs=1e-6) and lt["n_samples"] == len(keep)
    assert set(pq.read_table(folder / "eval-long-tail-val.samples.parquet").column("sample_token").to_pylist()) == keep
    times = json.loads((folder / "experiment-times.json").read_text())
    assert times["stages"]["train"] == times_before["stages"]["train"] and "long-tail" in times["stages"]
    assert times["cpu"] == times_before["cpu"] and times["threads"] == times_before["threads"]
    # and the table reads it back from the repository alone
    md = (X.run_experiment("long-tail", X.Setup(**{**setup.__dict__, "tables_only": True})) / "results.md").read_text()
    assert f"| {lt['L2']['avg']:.3f} |" in next(x for x in md.splitlines() if x.startswith("| baseline |"))


def test_the_dataset_check_reads_the_eval_split_of_the_work_tables(work, tmp_path):
    samples = load_table(work, "samples")
    setup = X.Setup(dataroot=tmp_path / "d", work=work, out=tmp_path / "o")
    assert X.split_tokens(setup, "val") == set(_noisy_predictions(samples)["sample_token"])
    assert X.split_tokens(X.Setup(dataroot=tmp_path, work=tmp_path / "none", out=tmp_path), "val") is None
