"""The training-only stop-point target (issue 19, train.w_stop): the synthetic ego's gap to where it must stop,
predicted from the ego query's feature by a head that training alone has."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from vlp.core.errors import VLPError
from vlp.model.data import STOP_CLIP_M, stop_target
from vlp.train.train import stop_loss

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_target_flags_a_stop_point_within_the_clip_and_scales_its_gap():
    assert stop_target(15.0).tolist() == [15.0 / STOP_CLIP_M, 1.0]
    assert stop_target(float("inf")).tolist() == [1.0, 0.0]
    assert stop_target(STOP_CLIP_M).tolist() == [1.0, 0.0]


def test_the_loss_is_bce_on_the_flag_plus_l1_on_the_gap_where_flagged():
    target = torch.tensor([[0.25, 1.0], [1.0, 0.0]])
    right = torch.tensor([[0.25, 20.0], [0.3, -20.0]])  # the unflagged sample's gap is not scored
    out = stop_loss(right, target)
    assert out["loss_stop"].item() < 1e-6 and out["stop_acc"].item() == 1.0
    wrong_gap = stop_loss(torch.tensor([[0.75, 20.0], [0.3, -20.0]]), target)["loss_stop"].item()
    assert wrong_gap == pytest.approx(0.5, abs=1e-6)  # the one flagged sample's |0.75 - 0.25|
    wrong_flag = stop_loss(torch.tensor([[0.25, -20.0], [0.3, -20.0]]), target)
    assert wrong_flag["loss_stop"].item() == pytest.approx(10.0, abs=1e-3) and wrong_flag["stop_acc"].item() == 0.5


def _cfg(data, work, w_stop: float, steps: int = 3):
    from vlp.model import config as C

    return C.build("tiny", {"data": {"dataroot": str(data), "work": str(work), "train_split": "all"},
                            "vlp": {"mode": "none"}, "train": {"w_stop": w_stop, "max_steps": steps, "batch_size": 8}})


def test_training_with_the_stop_target_learns_it_and_leaves_the_rest_as_it_was(synth_root, tmp_path):
    from conftest import SYNTH_VERSION
    from data.tables import build_tables
    from vlp.model.data import DrivingDataset
    from vlp.train.train import TrainModule, train

    work = tmp_path / "work"
    build_tables(synth_root, SYNTH_VERSION, work, progress=False, jobs=1)
    cfg = _cfg(synth_root, work, 1.0, steps=40)
    cfg.train.val_every, cfg.train.val_samples, cfg.data.val_split = 20, 16, "val"
    ds = DrivingDataset(cfg, "all", verbose=False)
    stops = np.stack([ds[i]["stop"] for i in range(len(ds))])
    assert 0.1 < stops[:, 1].mean() < 0.9  # both kinds of sample are in the data
    # the head is the only parameter it adds, made last: every other one starts as without it
    torch.manual_seed(0)
    on = TrainModule(cfg, text_dim=0)
    torch.manual_seed(0)
    off = TrainModule(_cfg(synth_root, work, 0.0), text_dim=0)
    assert off.stop is None and [n for n, _ in on.named_parameters() if n.startswith("stop.")] == ["stop.weight", "stop.bias"]
    assert all(torch.equal(a, b) for a, b in zip(on.model.state_dict().values(), off.model.state_dict().values()))

    out = train(cfg, tmp_path / "run", progress=False)
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if '"split"' not in x]
    assert out["step"] == 40 and all(np.isfinite(r["loss_stop"]) and 0 <= r["stop_acc"] <= 1 for r in rows)
    first, last = np.mean([r["loss_stop"] for r in rows[:10]]), np.mean([r["loss_stop"] for r in rows[-10:]])
    assert last < first  # it trains
    val = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if '"split"' in x]
    assert len(val) == 2 and all(np.isfinite(r["loss_stop"]) and 0 <= r["stop_acc"] <= 1 for r in val)
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert set(ckpt["losses"]["stop"]) == {"weight", "bias"}  # so that a resumed run goes on with it
    # the head is training's alone: the run plans on a dataset without stop points (as real nuScenes)
    from vlp.train.infer import predict

    root = tmp_path / "no-stops"
    shutil.copytree(synth_root, root)
    (root / SYNTH_VERSION / "vlp_stop_points.json").unlink()
    build_tables(root, SYNTH_VERSION, tmp_path / "w2", progress=False, jobs=1)
    pred = predict(tmp_path / "run", "val", dataroot=root, work=tmp_path / "w2", progress=False)
    assert len(pred["sample_token"]) == 80 and np.isfinite(pred["traj"]).all()


def test_a_dataset_without_stop_points_or_old_tables_is_an_error_naming_the_table(synth_root_noimg, tmp_path):
    from conftest import SYNTH_VERSION
    from data.tables import build_tables
    from vlp.model.data import DrivingDataset

    root = tmp_path / "d"
    shutil.copytree(synth_root_noimg, root)
    (root / SYNTH_VERSION / "vlp_stop_points.json").unlink()  # as real nuScenes: no stop points
    work = tmp_path / "w"
    build_tables(root, SYNTH_VERSION, work, progress=False, jobs=1)
    with pytest.raises(VLPError, match=rf"160 of 160 rows of the samples table in {work} have none.*nuScenes"):
        DrivingDataset(_cfg(root, work, 1.0), "all", verbose=False)
    from data.tables import load_table
    from vlp.model.data import stop_gaps

    old = load_table(work, "samples").drop_columns(["stop_gap_m"])  # tables built before the column
    with pytest.raises(VLPError, match=rf"stop_gap_m, which the samples table in {work} lacks.*rebuild"):
        stop_gaps(old, work)
