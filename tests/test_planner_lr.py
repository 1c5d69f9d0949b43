"""train.planner_lr_mult: the planner's parameters in their own AdamW groups at lr x mult."""
import pytest
import torch

from vlp.core.errors import VLPError
from vlp.model import config as C
from vlp.train.train import TrainModule, cosine_lambda, make_adamw, param_groups


def _module(mult: float):
    cfg = C.build("tiny", {"vlp": {"mode": "none"}, "train": {"planner_lr_mult": mult}})
    torch.manual_seed(0)
    return TrainModule(cfg, None), cfg


def test_default_keeps_two_groups_and_every_parameter():
    m, cfg = _module(1.0)
    groups = param_groups(m, cfg.train)
    assert len(groups) == 2 and all("lr" not in g for g in groups)
    ids = [id(p) for g in groups for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in m.parameters() if p.requires_grad)
    assert len(set(ids)) == len(ids)


def test_planner_groups_get_the_multiplied_lr_under_the_schedule():
    m, cfg = _module(5.0)
    groups = param_groups(m, cfg.train)
    planner = {id(p) for p in m.model.planner.parameters() if p.requires_grad}
    fast = [g for g in groups if "lr" in g]
    assert {id(p) for g in fast for p in g["params"]} == planner
    assert all(abs(g["lr"] - 5.0 * cfg.train.lr) < 1e-12 for g in fast)
    slow = [g for g in groups if "lr" not in g]
    assert not ({id(p) for g in slow for p in g["params"]} & planner)
    opt = make_adamw(groups, lr=cfg.train.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, cosine_lambda(100, 0, 0.01))
    for _ in range(50):
        opt.step()
        sched.step()
    lrs = [g["lr"] for g in opt.param_groups]
    base = [lr for g, lr in zip(opt.param_groups, lrs) if g["lr"] and len(g["params"]) and id(g["params"][0]) not in planner]
    fastl = [lr for g, lr in zip(opt.param_groups, lrs) if len(g["params"]) and id(g["params"][0]) in planner]
    assert fastl and base and abs(fastl[0] / base[0] - 5.0) < 1e-9  # one schedule scales both


def test_range_checked():
    with pytest.raises(VLPError, match="planner_lr_mult"):
        C.build("tiny", {"train": {"planner_lr_mult": 0}})
