"""The head stage (issue 19, `train.head_epochs`): after the main schedule, the planner's waypoint head, the front
band and the stop head train again at the front-band probe's pace on the frozen model's ego features. It must
train those parts alone, be deterministic, be in the checkpoint, and resume: a run killed before it ends redoes
it to the same weights, a finished one does not redo it."""
from __future__ import annotations

import json
import shutil

import pytest
import torch

from vlp.core.errors import VLPError

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tables(synth_root, tmp_path_factory):
    from conftest import SYNTH_VERSION
    from data.tables import build_tables

    work = tmp_path_factory.mktemp("head_work")
    build_tables(synth_root, SYNTH_VERSION, work, progress=False, jobs=1)
    return synth_root, work


def _cfg(root, work, head_epochs, **model):
    from vlp.model import config as C

    return C.build("tiny", {"data": {"dataroot": str(root), "work": str(work), "train_split": "train", "val_split": "val"},
                            "model": {"front_band": True, "front_band_w": 160, **model}, "vlp": {"mode": "none"},
                            "train": {"max_steps": 4, "epochs": 1, "batch_size": 4, "w_stop": 1.0,
                                      "head_epochs": head_epochs, "head_batch_size": 8, "val_every": 0}})


def _weights(run):
    return torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)


def test_the_head_stage_trains_the_head_band_and_stop_head_alone(tables, tmp_path):
    from vlp.train.train import train

    root, work = tables
    train(_cfg(root, work, 0), tmp_path / "plain", progress=False)
    out = train(_cfg(root, work, 3), tmp_path / "head", progress=False)
    plain, head = _weights(tmp_path / "plain"), _weights(tmp_path / "head")
    info = out["head_stage"]
    assert info == head["head_stage"] and info["epochs"] == 3 and info["steps"] == 3 * (info["samples"] // 8) > 0
    assert plain["head_stage"] is None and out["step"] == plain["step"]
    moved = {k for k, v in head["model"].items() if not torch.equal(v, plain["model"][k])}
    trained = ("planner.head.", "front_band.")
    assert moved and all(k.startswith(trained) for k in moved), sorted(moved)
    assert any(k.startswith("planner.head.") for k in moved) and any(k.startswith("front_band.") for k in moved)
    assert not torch.equal(head["losses"]["stop"]["weight"], plain["losses"]["stop"]["weight"])
    rows = [json.loads(x) for x in (tmp_path / "head" / "metrics.jsonl").read_text().splitlines()]
    assert [r["split"] for r in rows if r.get("split") == "head"] == ["head"] and rows[-1]["loss_plan"] > 0
    # deterministic: the same run again gives the same weights
    train(_cfg(root, work, 3), tmp_path / "again", progress=False)
    again = _weights(tmp_path / "again")
    assert all(torch.equal(v, again["model"][k]) for k, v in head["model"].items())


def test_a_run_killed_before_its_head_stage_redoes_it_on_resume_and_a_finished_one_does_not(tables, tmp_path):
    from vlp.train.train import train

    root, work = tables
    cfg = _cfg(root, work, 2)
    cfg.train.max_steps = 0  # whole epochs: the last epoch's checkpoint is the main schedule's end
    run = tmp_path / "run"
    train(cfg, run, progress=False)
    done = _weights(run)
    epochs = sorted((run / "checkpoints").glob("epoch-*.pt"))
    before = torch.load(epochs[-1], map_location="cpu", weights_only=False)
    assert before["head_stage"] is None and before["step"] == done["step"]
    shutil.copyfile(epochs[-1], run / "checkpoints" / "last.pt")  # as if killed during the head stage
    out = train(cfg, run, resume=True, progress=False)
    redone = _weights(run)
    assert out["head_stage"]["steps"] == done["head_stage"]["steps"]
    assert all(torch.equal(v, redone["model"][k]) for k, v in done["model"].items())
    mtime = (run / "checkpoints" / "last.pt").stat().st_mtime_ns

    def head_rows():
        return sum(json.loads(x).get("split") == "head" for x in (run / "metrics.jsonl").read_text().splitlines())

    rows = head_rows()
    out = train(cfg, run, resume=True, progress=False)  # finished: nothing to do
    assert out["head_stage"] == redone["head_stage"] and head_rows() == rows
    assert (run / "checkpoints" / "last.pt").stat().st_mtime_ns == mtime  # not trained, not saved again


def test_the_blind_twin_trains_its_head_on_a_zero_band_and_the_run_evaluates(tables, tmp_path):
    import numpy as np

    from vlp.train.infer import predict
    from vlp.train.train import train

    root, work = tables
    out = train(_cfg(root, work, 1, blind=True), tmp_path / "blind", progress=False)
    assert out["head_stage"]["steps"] > 0
    pred = predict(tmp_path / "blind", "val", progress=False)
    assert np.isfinite(pred["traj"]).all()


def test_the_head_stage_options_are_checked():
    from vlp.model import config as C

    for field, bad in (("head_epochs", -1), ("head_lr", 0), ("head_batch_size", 0)):
        with pytest.raises(VLPError, match=f"train.{field}"):
            C.build("tiny", {"train": {field: bad}})


def test_the_head_can_be_the_probes_and_is_unchanged_by_default(tables):
    from vlp.model.model import DrivingModel

    root, work = tables
    torch.manual_seed(0)
    default = DrivingModel(_cfg(root, work, 0).model).planner.head
    assert [type(m).__name__ for m in default] == ["Linear", "ReLU", "Linear"]  # the committed runs' head
    assert default[0].out_features == _cfg(root, work, 0).model.bev_channels
    probe = DrivingModel(_cfg(root, work, 0, head_layers=2, head_width=128).model).planner.head
    assert [m.out_features for m in probe if isinstance(m, torch.nn.Linear)] == [128, 128, default[-1].out_features]
    assert probe[0].in_features == default[0].in_features
    on_base = DrivingModel(_cfg(root, work, 0, head_layers=2, head_width=128, planner_base="ego-mlp",
                                use_ego_hist=True).model).planner.head
    assert not on_base[-1].weight.any() and not on_base[-1].bias.any()  # the residual still starts at the frozen base
    with pytest.raises(VLPError, match="model.head_layers"):
        _cfg(root, work, 0, head_layers=0)


def test_a_head_that_does_not_read_the_ego_query_plans_the_same_for_any_query_feature(tables):
    """model.head_query=false: the waypoints depend on the ego inputs and the band, not on the ego query's feature
    (the probe's residual); by default they do depend on it. A head with nothing left to read is refused."""
    from vlp.model.model import DrivingModel

    root, work = tables
    B = 5
    gen = torch.Generator().manual_seed(0)
    inputs = dict(command=torch.tensor([0, 1, 2, 2, 1]), ego_status=torch.randn(B, 6, generator=gen),
                  ego_hist=torch.randn(B, 4, 2, generator=gen), ego_hist_mask=torch.ones(B, 4, dtype=torch.bool),
                  can_bus=torch.randn(B, 9, generator=gen), band_feat=torch.randn(B, 8, generator=gen))
    plans = {}
    for reads in (True, False):
        torch.manual_seed(0)
        planner = DrivingModel(_cfg(root, work, 0, head_layers=2, head_width=16, planner_base="ego-mlp", use_ego_hist=True,
                                    residual_ego=True, head_query=reads).model).planner.eval()
        torch.nn.init.normal_(planner.head[-1].weight)  # a trained residual, not the zero one it starts at
        c = planner.norm.normalized_shape[0]
        with torch.no_grad():
            plans[reads] = [planner.decode(torch.randn(B, c, generator=gen), **inputs) for _ in range(2)]
    assert torch.equal(plans[False][0], plans[False][1])
    assert not torch.allclose(plans[True][0], plans[True][1])
    with pytest.raises(VLPError, match="model.head_query=false leaves the waypoint head nothing to read"):
        _cfg(root, work, 0, front_band=False, head_query=False)
