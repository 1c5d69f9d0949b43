"""Issue 19's model options: the ego-MLP planner base with its zero-initialised BEV residual, the blind
twin (camera branch removed), and the positives-normalised occupancy loss."""
import numpy as np
import pytest
import torch

from vlp.model import config as C
from vlp.core.errors import VLPError
from vlp.model.model import EGO_FEATURES, DrivingModel, EgoBase, ego_features, fit_ego_base
from vlp.train.train import occupancy_loss

from tests.test_model import _with_history, tiny_batch

pytestmark = pytest.mark.usefixtures("one_thread")

BASE = {"planner_base": "ego-mlp", "use_ego_hist": True}


def batch_for(cfg, B=2, seed=0):
    return _with_history(cfg, tiny_batch(cfg, B=B, seed=seed), cfg.model.history or 1, seed=seed + 1)


def test_ego_features_are_status_command_can_bus_and_the_masked_past_trajectory():
    cmd = torch.tensor([0, 2])
    status = torch.arange(12.0).view(2, 6)
    can = torch.full((2, 9), 7.0)
    hist = torch.tensor([[[1.0, 2], [3, 4], [5, 6], [7, 8]]] * 2)
    hmask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    hist[0, 2] = float("nan")  # a masked step may hold NaN: it reads as 0
    f = ego_features(cmd, status, can, hist, hmask)
    assert f.shape == (2, EGO_FEATURES) == (2, 30)
    assert f[0, :6].tolist() == list(range(6)) and f[0, 6:9].tolist() == [1, 0, 0] and f[1, 6:9].tolist() == [0, 0, 1]
    assert f[0, 9:18].tolist() == [7.0] * 9
    assert f[0, 18:26].tolist() == [1, 2, 3, 4, 0, 0, 0, 0]
    assert f[1, 18:26].tolist() == [1, 2, 3, 4, 5, 6, 7, 8]
    assert f[0, 26:].tolist() == [1, 1, 0, 0] and f[1, 26:].tolist() == [1, 1, 1, 1]


def test_at_init_the_planner_outputs_exactly_its_ego_mlp_base_for_every_command():
    cfg = C.build("tiny", {"model": BASE})
    torch.manual_seed(0)
    model = DrivingModel(cfg.model).eval()
    b = batch_for(cfg)
    with torch.no_grad():
        out = model(b)
        blind = model.planner.base(ego_features(b["command"], b["ego_status"], b["can_bus"], b["ego_hist"], b["ego_hist_mask"]))
    assert out["traj"].shape == (2, 3, 6, 2)
    for k in range(3):
        assert torch.equal(out["traj"][:, k], blind)
    # the images reach the residual's input but not (yet) its output; the ego inputs reach the base
    with torch.no_grad():
        other = model(dict(b, images=255 - b["images"]))
        moved = model(dict(b, ego_status=b["ego_status"] + 1))
    assert not torch.equal(other["ego_feat"], out["ego_feat"]) and torch.equal(other["traj"], out["traj"])
    assert not torch.allclose(moved["traj"], out["traj"])


def test_the_frozen_base_gets_no_gradient_and_the_residual_does():
    cfg = C.build("tiny", {"model": BASE})
    torch.manual_seed(0)
    model = DrivingModel(cfg.model).train()
    b = batch_for(cfg)
    model(b)["traj"].square().sum().backward()
    assert all(p.grad is None and not p.requires_grad for p in model.planner.base.parameters())
    assert model.planner.head[-1].weight.grad.abs().sum() > 0
    assert not model.planner.base.training  # the frozen base stays in eval mode inside a training forward


def test_fit_ego_base_learns_a_linear_map_and_standardises_its_inputs():
    g = torch.Generator().manual_seed(0)
    n = 512
    feats = torch.randn(n, EGO_FEATURES, generator=g) * 3 + 10
    w = torch.randn(EGO_FEATURES, 12, generator=g) * 0.1
    traj = ((feats - 10) @ w).view(n, 6, 2)
    mask = torch.ones(n, 6, dtype=torch.bool)
    mask[:50, 3:] = False  # masked steps are not fitted (their GT may be anything)
    traj[:50, 3:] = 1e6
    base = EgoBase(6)
    with torch.no_grad():
        before = (base(feats) - traj)[mask].abs().mean()
    info = fit_ego_base(base, feats, traj, mask, seed=0)
    assert info["steps"] == min(150 * 2, 2000)  # 150 epochs of 2 batches of 256
    assert torch.allclose(base.mean, feats.mean(0)) and torch.allclose(base.std, feats.std(0, unbiased=False))
    with torch.no_grad():
        err = (base(feats) - traj)[mask].abs().mean()
    assert err < 0.25 * before and err < 0.3
    again = EgoBase(6)
    fit_ego_base(again, feats, traj, mask, seed=0)
    assert all(torch.equal(a, b) for a, b in zip(base.state_dict().values(), again.state_dict().values()))  # seeded


def test_blind_twin_reads_no_image_and_keeps_the_rest_of_the_network():
    cfg = C.build("tiny", {"model": {**BASE, "blind": True}})
    torch.manual_seed(0)
    model = DrivingModel(cfg.model).eval()
    b = batch_for(cfg)
    with torch.no_grad():
        out = model(b)
        other = model(dict(b, images=255 - b["images"], hist_images=255 - b["hist_images"]))
        moved = model(dict(b, can_bus=b["can_bus"] + 1))
    assert out["depth_logits"] is None
    assert torch.equal(out["bev"], other["bev"]) and torch.equal(out["ego_feat"], other["ego_feat"])
    assert not torch.equal(out["bev"], moved["bev"])  # the CAN bus still reaches the BEV
    seeing = DrivingModel(C.build("tiny", {"model": BASE}).model)
    assert set(model.state_dict()) == set(seeing.state_dict())  # the same network, parameter for parameter


def test_residual_ego_starts_at_the_base_and_its_head_reads_the_standardised_ego_inputs():
    cfg = C.build("tiny", {"model": dict(BASE, residual_ego=True)})
    torch.manual_seed(0)
    model = DrivingModel(cfg.model).train()
    base = model.planner.base
    base.mean.copy_(torch.linspace(-1, 1, EGO_FEATURES))
    base.std.copy_(torch.linspace(0.5, 2, EGO_FEATURES))
    b = batch_for(cfg)
    feats = ego_features(b["command"], b["ego_status"], b["can_bus"], b["ego_hist"], b["ego_hist_mask"])
    out = model(b)
    for k in range(3):  # the residual's last layer starts at 0: the base's trajectory
        assert torch.equal(out["traj"][:, k].detach(), base(feats).detach())
    assert model.planner.head[0].in_features == cfg.model.bev_channels + EGO_FEATURES
    # the head's input is [ego query feature, (feats - mean) / std]: recompute its first layer by hand
    seen = {}
    h = model.planner.head[0].register_forward_hook(lambda m, i, o: seen.update(x=i[0]))
    model(b)
    h.remove()
    assert torch.allclose(seen["x"][:, cfg.model.bev_channels:], (feats - base.mean) / base.std)
    out["traj"].square().sum().backward()
    g = model.planner.head[-1].weight.grad
    assert g is not None and g.abs().sum() > 0
    assert all(p.grad is None for p in base.parameters())  # the base stays frozen
    with pytest.raises(VLPError, match="residual_ego.*planner_base=ego-mlp"):
        C.build("tiny", {"model": {"residual_ego": True}})
    from vlp.model.config import REGIMES

    C.apply(cfg, {"model": REGIMES["camera-only"]})  # camera-only reads no ego input: both go off together
    assert cfg.model.planner_base == "none" and not cfg.model.residual_ego


def test_planner_base_needs_the_ego_inputs_and_camera_only_turns_it_off():
    with pytest.raises(VLPError, match="planner_base=ego-mlp"):
        C.build("tiny", {"model": {"planner_base": "ego-mlp"}})  # use_ego_hist is off by default
    with pytest.raises(VLPError, match="planner_base"):
        C.build("tiny", {"model": {"planner_base": "mlp"}})
    from vlp.model.config import REGIMES

    cfg = C.build("tiny", {"model": BASE})
    C.apply(cfg, {"model": REGIMES["camera-only"]})
    assert cfg.model.planner_base == "none"


def test_positives_normalised_occupancy_loss_matches_a_hand_computed_case():
    # one image, K = 2 classes, 2 x 2 cells; class 0 has 1 positive, class 1 none
    logits = torch.tensor([[[[0.0, 2.0], [-1.0, 0.5]], [[1.0, -2.0], [0.0, 3.0]]]])
    target = torch.tensor([[[[1, 0], [0, 0]], [[0, 0], [0, 0]]]], dtype=torch.bool)

    def bce(x, y):
        p = 1 / (1 + np.exp(-x))
        return -(y * np.log(p) + (1 - y) * np.log(1 - p))

    x, t = logits.numpy()[0], target.numpy()[0].astype(float)
    # gamma 0, pos_weight 3: class 0 = (3 * bce(0, 1) + bce(2, 0) + bce(-1, 0) + bce(.5, 0)) / 1 positive
    c0 = (3 * bce(0.0, 1) + bce(2.0, 0) + bce(-1.0, 0) + bce(0.5, 0)) / 1
    c1 = (bce(1.0, 0) + bce(-2.0, 0) + bce(0.0, 0) + bce(3.0, 0)) / 1  # no positive: divided by 1
    got = occupancy_loss(logits, target, 0.0, 3.0, "positives")
    assert got.item() == pytest.approx((c0 + c1) / 2, rel=1e-6)
    # focal gamma 2: each term times (1 - p_t)^2, p_t = exp(-bce)
    foc = lambda v: (1 - np.exp(-v)) ** 2 * v  # noqa: E731
    w = 1 + 2 * t
    terms = w * foc(bce(x, t))
    expect = np.mean([terms[0].sum() / 1, terms[1].sum() / 1])
    assert occupancy_loss(logits, target, 2.0, 3.0, "positives").item() == pytest.approx(expect, rel=1e-6)
    assert occupancy_loss(logits, target, 2.0, 3.0, "mean").item() == pytest.approx(terms.mean(), rel=1e-6)
    # two positives in class 0 halve its term
    t2 = target.clone()
    t2[0, 0, 1, 1] = True
    terms2 = (1 + 2 * t2.numpy()[0]) * foc(bce(x, t2.numpy()[0].astype(float)))
    assert occupancy_loss(logits, t2, 2.0, 3.0, "positives").item() == pytest.approx(
        np.mean([terms2[0].sum() / 2, terms2[1].sum()]), rel=1e-6)


def test_occ_norm_is_checked():
    with pytest.raises(VLPError, match="occ_norm"):
        C.build("tiny", set_items=["train.occ_norm=sum"])
