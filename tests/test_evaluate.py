"""`cli.py evaluate` end to end on a hand-made world: a run (predict faked) and the baselines."""
from __future__ import annotations

import json

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")

import cli  # noqa: E402
from vlp.eval import evaluate as ev  # noqa: E402

T = 0.5 * np.arange(1, 7)
STRAIGHT = np.stack([5.0 * T, np.zeros(6)], -1)  # 5 m/s along x
STOP = np.zeros((6, 2))


def fsl(rows, *shape, kind=None):
    """A fixed_size_list Arrow column (like the derived tables) from nested rows."""
    kind = kind or pa.float32()
    t = kind
    for n in reversed(shape):
        t = pa.list_(t, n)
    arr = np.asarray(rows)
    return pa.array((arr.astype(bool) if kind == pa.bool_() else arr).tolist(), type=t)


def world():
    """Val samples v0..v3 and train samples t0..t3; the ego drives at 5 m/s in all of them.

    v0: GT straight on, a car far ahead.   v1: GT stops; a parked car at x = 12 m.
    v2: GT future only 4 steps (excluded under stp3).   v3: GT straight, a pedestrian well to the left.
    """
    toks = ["v0", "v1", "v2", "v3", "t0", "t1", "t2", "t3"]
    fut = [STRAIGHT, STOP, STRAIGHT, STRAIGHT, STRAIGHT, STRAIGHT, STOP, STRAIGHT]
    mask = [[1] * 6, [1] * 6, [1, 1, 1, 1, 0, 0], [1] * 6] + [[1] * 6] * 4
    samples = pa.table({
        "sample_token": toks,
        "scene_name": [f"scene-{t}" for t in toks],
        "split": ["val"] * 4 + ["train"] * 4,
        "ego_fut_traj": fsl(fut, 6, 2),
        "ego_fut_mask": fsl(mask, 6, kind=pa.bool_()),
        "ego_status": fsl([[5.0, 0, 0, 0, 0, 5.0]] * 8, 6),
        "command_id": pa.array([2] * 8, pa.int64()),
    })
    agents_rows = [  # sample, category, x, y, l, w
        ("v0", "vehicle.car", 45.0, 0.0, 4.0, 2.0),
        ("v1", "vehicle.car", 12.0, 0.0, 4.0, 2.0),
        ("v1", "movable_object.barrier", 5.0, 0.0, 0.5, 2.0),  # not an obstacle for the metric
        ("v3", "human.pedestrian.adult", 5.0, 8.0, 0.6, 0.6),
    ]
    agents = pa.table({
        "token": [f"a{i}" for i in range(len(agents_rows))],
        "sample_token": [r[0] for r in agents_rows],
        "category": [r[1] for r in agents_rows],
        "label": ["car", "car", "barrier", "pedestrian"],
        "num_lidar_pts": pa.array([5] * len(agents_rows), pa.int32()),
        "x": pa.array([r[2] for r in agents_rows], pa.float32()),
        "y": pa.array([r[3] for r in agents_rows], pa.float32()),
        "l": pa.array([r[4] for r in agents_rows], pa.float32()),
        "w": pa.array([r[5] for r in agents_rows], pa.float32()),
        "yaw": pa.array([0.0] * len(agents_rows), pa.float32()),
        "fut_traj": fsl([[[r[2], r[3]]] * 6 for r in agents_rows], 6, 2),
        "fut_yaw": fsl([[0.0] * 6] * len(agents_rows), 6),
        "fut_mask": fsl([[True] * 6] * len(agents_rows), 6, kind=pa.bool_()),
    })
    lanes = pa.table({
        "token": ["v1/e0", "v1/e1"],
        "sample_token": ["v1", "v1"],
        "element_token": ["e0", "e1"],
        "kind": ["lane_divider", "boundary"],
        "points": pa.array([[[-30.0, 2.0], [30.0, 2.0]], [[-30.0, -4.0], [30.0, -4.0]]],
                           type=pa.list_(pa.list_(pa.float32(), 2))),
    })
    return {"samples": samples, "agents": agents, "lanes": lanes}


@pytest.fixture
def setup(tmp_path, monkeypatch):
    tables = world()
    monkeypatch.setattr(ev, "load_table", lambda work, name: tables[name])
    monkeypatch.setattr(ev, "split_rows", lambda samples, spec: np.flatnonzero(
        np.array(samples.column("split").to_pylist()) == spec))
    monkeypatch.setattr(ev, "reference_param_count", lambda config: 1234)
    occ = np.zeros((4, 5, 4, 4), dtype=bool)
    occ[:, 0, :2] = True
    fake = {
        "sample_token": ["v0", "v1", "v2", "v3"],
        "traj": np.stack([STRAIGHT] * 4).astype(np.float32),
        "traj_all": np.stack([np.stack([STRAIGHT] * 3)] * 4).astype(np.float32),
        "occ_pred": occ, "occ_gt": occ.copy(), "n_params": 1234, "latency_ms": 12.5,
    }
    calls, checkpoints = [], []

    def predict(run_dir, split, dataroot=None, work=None, batch_size=8, checkpoint=None):
        calls.append((split, work))
        checkpoints.append((str(run_dir), checkpoint))
        return dict(fake)

    monkeypatch.setattr("vlp.eval.evaluate.predict", predict)  # where evaluate looks it up
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"data": {"work": str(tmp_path / "work")}, "vlp": {"mode": "alp,slp"}}))
    return {"run": run, "work": tmp_path / "work", "fake": fake, "calls": calls, "checkpoints": checkpoints}


# hand values over v0, v1, v3 (v2 excluded): only v1 is off (GT stops: L2 2.5, 5, ..., 15 m) and collides
# with the parked car at steps 3, 4, 5 (footprint x in [x_w - 0.602, x_w + 3.482], car x in [10, 14]).
HAND_STP3_L2 = {"1s": 3.75 / 3, "2s": 6.25 / 3, "3s": 8.75 / 3}
HAND_STP3_COL = {"1s": 0.0, "2s": 100 * (2 / 4) / 3, "3s": 100 * (3 / 6) / 3}


def test_evaluate_run_writes_the_result_json_plots_and_prints_a_table(setup, capsys):
    rc = cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    assert setup["calls"] == [("val", str(setup["work"]))]  # work taken from the run's config.json
    res = json.loads((setup["run"] / "eval-val.json").read_text())
    assert res["protocol"] == "stp3" and res["split"] == "val"
    assert (res["n_samples"], res["n_evaluated"], res["n_excluded_no_full_future"]) == (4, 3, 1)
    for k, v in HAND_STP3_L2.items():
        assert res["L2"][k] == pytest.approx(v)
    for k, v in HAND_STP3_COL.items():
        assert res["col"][k] == pytest.approx(v)
    assert res["n_gt_collision_steps"] == 0
    assert res["iou"]["vehicle"] == 1.0 and res["iou"]["pedestrian"] is None  # empty union -> null
    assert res["n_params"] == res["n_params_without_vlp"] == 1234 and res["params_equal_baseline"]
    assert res["latency_ms"] == 12.5
    for key in ("horizon_png", "bev_png"):
        with open(res["files"][key], "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    assert "L2 1s" in out and "Col% 3s" in out and f"{HAND_STP3_L2['1s']:.2f}" in out
    assert "IoU vehicle" in out and "1 excluded without a full future" in out
    assert "equal" in out


def test_uniad_protocol_keeps_all_samples_and_writes_its_own_file(setup):
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--protocol", "uniad", "--plots", "0"]) == 0
    res = json.loads((setup["run"] / "eval-val-uniad.json").read_text())
    assert not (setup["run"] / "eval-val.json").exists()
    assert res["n_excluded_no_full_future"] == 0 and res["n_evaluated"] == 4
    # per-step values at steps 2, 4, 6 over 4 samples: only v1 is off (5, 10, 15 m); v2's step 6 is masked
    assert res["L2"]["1s"] == pytest.approx(5 / 4) and res["L2"]["3s"] == pytest.approx(15 / 4)
    assert res["col"] == pytest.approx({"1s": 0.0, "2s": 25.0, "3s": 0.0, "avg": 25 / 3})
    assert res["files"] == {"json": str(setup["run"] / "eval-val-uniad.json"),
                            "samples": str(setup["run"] / "eval-val-uniad.samples.parquet")}


def test_vad_protocol_end_to_end_on_the_hand_made_world(setup):
    """VAD also draws v1's barrier (category index 18, class barrier): 0.5 m deep at x = 5 m, it covers
    grid rows 91..92, which the footprint reaches at steps 1 and 2 (rows 91-98, 86-93); the parked car
    (rows 74..82) at steps 3..5 as in the default. v0's car (lidar y 44 m) is outside VAD's window, v3's
    adult is not in VAD's lists. Headings are 0 throughout, so L2 on lidar positions equals the default's."""
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--protocol", "vad", "--plots", "0"]) == 0
    res = json.loads((setup["run"] / "eval-val-vad.json").read_text())
    assert res["protocol"] == "vad" and res["n_evaluated"] == 3
    assert res["col"] == pytest.approx({"1s": 100 / 3, "2s": 100 / 3, "3s": 100 * (5 / 6) / 3,
                                        "avg": (200 / 3 + 500 / 18) / 3})
    for k, v in HAND_STP3_L2.items():
        assert res["L2"][k] == pytest.approx(v, abs=1e-5)
    assert (setup["run"] / "eval-val-vad.samples.parquet").exists()


def test_vad_protocol_refuses_a_rotated_footprint(setup, capsys):
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--protocol", "vad",
                     "--rotate-footprint", "--plots", "0"]) == 2
    assert "axis-aligned" in capsys.readouterr().err


def test_vad_protocol_names_the_agents_column_it_needs(setup, monkeypatch, capsys):
    tables = world()
    tables["agents"] = tables["agents"].drop(["num_lidar_pts"])
    monkeypatch.setattr(ev, "load_table", lambda work, name: tables[name])
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--protocol", "vad", "--plots", "0"]) == 2
    assert "agents table has no column 'num_lidar_pts'" in capsys.readouterr().err


def test_curb_rate_counts_steps_whose_footprint_crosses_a_boundary(setup):
    """v1 has a road boundary along y = -4 (and a lane divider along y = 2, not a boundary). A prediction
    drifting right, (2.5 k, -k), heads atan2(-1, 2.5) = -21.8 deg; the rotated footprint (centre 1.44 m ahead)
    spans y in [-k - 2.15, -k + 1.08], so it meets y = -4 at k = 2..5 (at k = 6 it lies wholly beyond)."""
    traj = setup["fake"]["traj"].copy()
    traj[1, :, 1] = -np.arange(1, 7)
    setup["fake"]["traj"] = traj
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0"]) == 0
    res = json.loads((setup["run"] / "eval-val.json").read_text())
    assert res["curb"] == pytest.approx({"1s": 100 * (1 / 2) / 3, "2s": 100 * (3 / 4) / 3, "3s": 100 * (4 / 6) / 3,
                                         "avg": 100 * (1 / 2 + 3 / 4 + 4 / 6) / 9})
    assert res["gt_curb"]["avg"] == 0.0 and res["per_step"]["curb"][5] == 0.0


def test_per_sample_results_hold_every_step_with_its_scene(setup):
    import pyarrow.parquet as pq

    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0"]) == 0
    t = pq.read_table(setup["run"] / "eval-val.samples.parquet").to_pydict()
    assert len(t["sample_token"]) == 4 * 6 and set(t["run"]) == {"run"} and set(t["protocol"]) == {"stp3"}
    v1 = [i for i, tok in enumerate(t["sample_token"]) if tok == "v1"]
    assert [t["step"][i] for i in v1] == list(range(6)) and t["scene_name"][v1[0]] == "scene-v1"
    assert [t["l2"][i] for i in v1] == pytest.approx([2.5, 5.0, 7.5, 10.0, 12.5, 15.0])  # GT stops, pred 5 m/s
    assert [t["col"][i] for i in v1] == [False, False, True, True, True, False]  # the parked car, steps 3..5
    assert [t["evaluated"][i] for i, tok in enumerate(t["sample_token"]) if tok == "v2"] == [False] * 6
    # the horizon values are means of these rows: L2 1s over the evaluated samples' first two steps
    l2_1s = [t["l2"][i] for i in range(len(t["l2"])) if t["evaluated"][i] and t["step"][i] < 2]
    res = json.loads((setup["run"] / "eval-val.json").read_text())
    assert np.mean(l2_1s) == pytest.approx(res["L2"]["1s"], abs=1e-6)


def test_inference_params_differing_from_the_preset_without_vlp_are_flagged(setup, capsys):
    setup["fake"]["n_params"] = 1300  # e.g. adapters left in the inference model
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0"]) == 0
    captured = capsys.readouterr()
    assert "NOT equal" in captured.out and "1300" in captured.err
    assert json.loads((setup["run"] / "eval-val.json").read_text())["params_equal_baseline"] is False


def test_prediction_for_an_unknown_sample_is_a_user_error(setup, capsys):
    setup["fake"]["sample_token"] = ["v0", "v1", "v2", "zz"]
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val"]) == 2
    assert "samples table has no sample_token 'zz'" in capsys.readouterr().err


def test_baselines_go_through_the_same_metrics_and_compare_side_by_side(setup, capsys):
    work = setup["work"]
    assert cli.main(["evaluate", "--baseline", "const-vel", "--work", str(work), "--split", "val", "--plots", "0"]) == 0
    cv = json.loads((work / "baselines" / "const-vel" / "eval-val.json").read_text())
    # the ego drives at 5 m/s in every sample: constant velocity predicts exactly the fake run's trajectories
    for k, v in HAND_STP3_L2.items():
        assert cv["L2"][k] == pytest.approx(v)
    assert cv["col"]["3s"] == pytest.approx(HAND_STP3_COL["3s"]) and cv["n_params"] == 0
    assert cli.main(["evaluate", "--baseline", "ego-mlp", "--work", str(work), "--split", "val", "--plots", "0"]) == 0
    mlp_dir = work / "baselines" / "ego-mlp"
    cfg = json.loads((mlp_dir / "config.json").read_text())
    assert cfg["train_split"] == "train" and cfg["train_info"]["n_train"] == 4 and (mlp_dir / "model.pt").is_file()
    capsys.readouterr()
    rc = cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0",
                   "--compare", str(work / "baselines" / "const-vel" / "eval-val.json"),
                   str(mlp_dir / "eval-val.json")])
    out = capsys.readouterr().out
    assert rc == 0
    table_rows = [line.split()[0] for line in out.splitlines() if line.split()[:1] in (["run"], ["const-vel"], ["ego-mlp"])]
    assert table_rows[:3] == ["run", "const-vel", "ego-mlp"]


def test_compare_refuses_a_result_of_another_protocol(setup, capsys):
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--protocol", "uniad", "--plots", "0"]) == 0
    rc = cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0",
                   "--compare", str(setup["run"] / "eval-val-uniad.json")])
    assert rc == 2 and "protocol uniad" in capsys.readouterr().err


def test_eval_file_names_are_safe_for_split_specs():
    assert ev.eval_stem("val&city:boston", ev.EvalConfig()) == "eval-val-city-boston"
    assert ev.eval_stem("val", ev.EvalConfig(protocol="uniad", rotate_footprint=True)) == "eval-val-uniad"  # the default rule
    assert ev.eval_stem("val", ev.EvalConfig(protocol="uniad", rotate_footprint=False)) == "eval-val-uniad-axis-aligned"
    assert ev.eval_stem("val", ev.EvalConfig(protocol="vad")) == "eval-val-vad"


def test_baselines_on_tables_built_from_a_nuscenes_format_dataroot(tmp_path, capsys):
    """The real path: build-tables output, split resolution from vlp_splits.json, the agents' futures."""
    pytest.importorskip("data.tables")
    from nusc_fixture import parked_car_world

    # val: the ego moves at 5 m/s for one keyframe, then stops at x = 5; a car is parked at x = 15 (x in [13, 17])
    root, work = parked_car_world(tmp_path)

    assert cli.main(["evaluate", "--baseline", "const-vel", "--work", str(work), "--split", "val", "--plots", "1"]) == 0
    res = json.loads((work / "baselines" / "const-vel" / "eval-val.json").read_text())
    # 8 val keyframes, only the first two have 6 future keyframes. The ego status is past-only: the
    # scene's first keyframe has no earlier pose, so its speed is 0 (no peeking at the next keyframe),
    # and constant velocity stays put: errors 2.5, 5, 5, 5, 5, 5. Sample 1 (5 m/s from the pose 0.5 s
    # before) errors 0, 2.5, 5, 7.5, 10, 12.5.
    assert (res["n_samples"], res["n_evaluated"], res["n_excluded_no_full_future"]) == (8, 2, 6)
    assert res["L2"]["1s"] == pytest.approx((3.75 + 1.25) / 2, abs=1e-4)
    assert res["L2"]["3s"] == pytest.approx((27.5 / 6 + 37.5 / 6) / 2, abs=1e-4)
    # sample 0 never moves (no collision); sample 1's footprints reach the car at steps 3-5
    assert res["col"]["2s"] == pytest.approx(100 * (0 + 2 / 4) / 2)
    assert res["col"]["3s"] == pytest.approx(100 * (0 + 3 / 6) / 2)
    assert res["files"]["bev_png"].endswith("eval-val-bev.png")
    assert cli.main(["evaluate", "--baseline", "ego-mlp", "--work", str(work), "--split", "val", "--plots", "0"]) == 0
    cfg = json.loads((work / "baselines" / "ego-mlp" / "config.json").read_text())
    assert cfg["train_info"]["n_train"] == 10


@pytest.mark.slow
def test_evaluate_a_trained_tiny_run_with_the_real_predict(tmp_path, capsys):
    """Train 2 steps of the tiny preset, then `evaluate --run`: real inference, IoU, the params check."""
    from test_data import build_work

    from data.io import write_parquet_atomic
    from vlp.model import config as C
    from vlp.train.train import train

    dataroot, work = build_work(tmp_path / "w")
    import pyarrow.parquet as pq

    agents = pq.read_table(work / "tables" / "agents.parquet")
    n = agents.num_rows
    for name, col in (  # the fixture's agents lack the future columns: parked boxes
        ("category", pa.array(["vehicle.car"] * n)),
        ("fut_traj", fsl(np.repeat(np.stack([agents.column("x"), agents.column("y")], 1)[:, None], 6, 1), 6, 2)),
        ("fut_yaw", fsl(np.repeat(np.asarray(agents.column("yaw"))[:, None], 6, 1), 6)),
        ("fut_mask", fsl(np.ones((n, 6), bool), 6, kind=pa.bool_())),
    ):
        if name not in agents.column_names:
            agents = agents.append_column(name, col)
    write_parquet_atomic(work / "tables" / "agents.parquet", agents)
    cfg = C.build("tiny", {"data": {"dataroot": str(dataroot), "work": str(work), "lm": "fake"},
                           "train": {"epochs": 1, "max_steps": 2}})
    train(cfg, tmp_path / "run", progress=False)
    assert cli.main(["evaluate", "--run", str(tmp_path / "run"), "--split", "val", "--plots", "2"]) == 0
    res = json.loads((tmp_path / "run" / "eval-val.json").read_text())
    assert res["n_samples"] == 4 and res["params_equal_baseline"] and res["latency_ms"] > 0
    assert set(res["iou"]) == {"vehicle", "pedestrian", "divider", "ped_crossing", "boundary", "mean"}
    assert "equal" in capsys.readouterr().out


def test_an_agents_table_without_the_future_columns_is_named(setup, monkeypatch, capsys):
    tables = world()
    tables["agents"] = tables["agents"].drop_columns(["fut_yaw"])
    monkeypatch.setattr(ev, "load_table", lambda work, name: tables[name])
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val"]) == 2
    assert "agents table has no column 'fut_yaw'" in capsys.readouterr().err


def test_evaluate_checkpoint_finds_its_run_and_names_the_outputs_after_it(setup, capsys):
    """`evaluate --checkpoint RUN/checkpoints/best.pt`: the run is the folder above checkpoints/, the
    outputs are eval-val-best.*, and the eval of the run's final checkpoint (eval-val.json) stays."""
    run = setup["run"]
    assert cli.main(["evaluate", "--run", str(run), "--split", "val", "--plots", "0"]) == 0
    final = (run / "eval-val.json").read_text()
    (run / "checkpoints").mkdir()
    best = run / "checkpoints" / "best.pt"
    best.write_bytes(b"predict is faked here; tests/test_train.py evaluates a real sealed one")
    assert cli.main(["evaluate", "--checkpoint", str(best), "--split", "val", "--plots", "0"]) == 0
    assert setup["checkpoints"][-1] == (str(run.resolve()), str(best))
    res = json.loads((run / "eval-val-best.json").read_text())
    assert res["checkpoint"] == str(best.resolve()) and res["name"] == "run@best"
    assert (run / "eval-val-best.samples.parquet").exists()
    assert (run / "eval-val.json").read_text() == final  # not overwritten
    assert json.loads(final)["checkpoint"] == str(run.resolve() / "checkpoints" / "last.pt")
    assert "run@best" in capsys.readouterr().out


def test_evaluate_checkpoint_outside_a_run_needs_run_and_refuses_a_baseline(setup, tmp_path, capsys):
    loose = tmp_path / "elsewhere" / "ckpts" / "epoch-002.pt"
    loose.parent.mkdir(parents=True)
    loose.write_bytes(b"x")
    assert cli.main(["evaluate", "--checkpoint", str(loose), "--split", "val", "--plots", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no config.json" in err and "--run RUN" in err
    assert cli.main(["evaluate", "--checkpoint", str(loose), "--run", str(setup["run"]), "--split", "val",
                     "--plots", "0"]) == 0  # --run says where the run is
    assert setup["checkpoints"][-1] == (str(setup["run"]), str(loose))
    assert (setup["run"] / "eval-val-epoch-002.json").exists()
    assert cli.main(["evaluate", "--checkpoint", str(loose), "--baseline", "const-vel", "--work", "w"]) == 2
    assert "does not go with --baseline" in capsys.readouterr().err
    assert cli.main(["evaluate", "--checkpoint", str(tmp_path / "nope.pt"), "--split", "val"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_evaluate_run_shows_the_reference_planners_on_the_same_split(setup, capsys):
    """Every planning table carries the references: const-vel, const-vel-yaw and the MLPs, through the same
    metrics and split; a reference the tables cannot feed (this world has no CAN bus: ego-mlp-full) is skipped
    with a warning. const-vel drives on at 5 m/s: exactly the GT but for v1, which stops."""
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0"]) == 0
    cap = capsys.readouterr()
    res = json.loads((setup["run"] / "eval-val.json").read_text())
    assert set(res["references"]) == {"const-vel", "const-vel-yaw", "ego-mlp"}
    assert "reference ego-mlp-full skipped" in cap.err and "can_bus" in cap.err
    cv = res["references"]["const-vel"]
    stop_l2 = 5.0 * 0.5 * np.arange(1, 7) - np.asarray(STOP)[:, 0]
    assert cv["L2"]["3s"] == pytest.approx(stop_l2.mean() / 3) and cv["command"] == "none"
    assert [line.split()[0] for line in cap.out.splitlines()[2:6]] == ["run", "const-vel", "const-vel-yaw", "ego-mlp"]
    assert "driving command: run gt-future" in cap.out
    assert cli.main(["evaluate", "--run", str(setup["run"]), "--split", "val", "--plots", "0", "--no-references"]) == 0
    assert "references" not in json.loads((setup["run"] / "eval-val.json").read_text())
