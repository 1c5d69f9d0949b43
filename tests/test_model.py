"""The driving model: output shapes, Lift-Splat geometry by hand, the ego-status flag, config and presets."""
import json

import numpy as np
import pytest
import torch

from vlp.core.errors import VLPError
from vlp.model import config as C
from vlp.model.model import DrivingModel, count_params, select_command

# nuScenes-like front camera (docs/contracts.md, "Dataroot"): 1600x900, fx = fy = 1266, cx = 816, cy = 491,
# mounted 1.5 m ahead of the ego origin and 1.5 m high, looking forward (yaw 0).
FRONT_K = np.array([[1266.0, 0, 816], [0, 1266, 491], [0, 0, 1]])
CAM_TO_EGO_AXES = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # cam z -> ego x, cam x -> -y, cam y -> -z


pytestmark = pytest.mark.usefixtures("one_thread")


def front_cam2ego(t=(1.5, 0.0, 1.5)):
    T = np.eye(4)
    T[:3, :3] = CAM_TO_EGO_AXES
    T[:3, 3] = t
    return T


def yaw_cam2ego(yaw_deg):
    y = np.deg2rad(yaw_deg)
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    T = front_cam2ego()
    T[:3, :3] = rz @ CAM_TO_EGO_AXES
    return T


def tiny_batch(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = cfg.model
    K = torch.tensor(FRONT_K, dtype=torch.float32)
    K[0] *= m.image_w / 1600
    K[1] *= m.image_h / 900
    yaws = (0, -55, 55, 180, 110, -110)
    T = torch.tensor(np.stack([yaw_cam2ego(y) for y in yaws]), dtype=torch.float32)
    b = {
        "images": torch.randint(0, 256, (B, 6, 3, m.image_h, m.image_w), generator=g, dtype=torch.uint8),
        "intrinsics": K.expand(B, 6, 3, 3).clone(),
        "cam2ego": T.expand(B, 6, 4, 4).clone(),
        "command": torch.tensor([2, 0][:B] + [1] * max(0, B - 2)),
        "ego_status": torch.randn(B, 6, generator=g),
        "can_bus": torch.randn(B, 9, generator=g),
    }
    return _with_history(cfg, b, m.history, seed=seed + 1) if m.history else b


def test_forward_returns_the_contract_shapes():
    cfg = C.build("tiny")
    m = cfg.model
    out = DrivingModel(m)(tiny_batch(cfg, B=2))
    assert out["bev"].shape == (2, m.bev_channels, m.bev_h, m.bev_w) == (2, 32, 50, 25)
    assert out["ego_feat"].shape == (2, m.bev_channels)
    assert out["traj"].shape == (2, 3, 6, 2)
    assert out["occ_logits"].shape == (2, 5, m.bev_h, m.bev_w)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_select_command_picks_the_gt_commands_waypoints():
    traj = torch.arange(2 * 3 * 6 * 2, dtype=torch.float32).view(2, 3, 6, 2)
    sel = select_command(traj, torch.tensor([2, 0]))
    assert torch.equal(sel[0], traj[0, 2]) and torch.equal(sel[1], traj[1, 0])


def test_a_front_camera_point_at_known_depth_lands_in_the_hand_computed_cell():
    from data.synth import CAMERAS

    # the synthetic front camera: at (1.70079, 0.01594, 1.51095) m in the ego frame, yaw 0,
    # fx = fy = 1266.42, cx = 816.27, cy = 491.51 at 1600x900
    t, yaw, fx, fy, cx, cy, _ = CAMERAS["CAM_FRONT"]
    assert (t, yaw, fx, cx, cy) == ((1.70079, 0.01594, 1.51095), 0.0, 1266.42, 816.27, 491.51)
    cfg = C.build("tiny")  # images 128x72, stride 8 -> features 16x9; depths linspace(1, 45, 24); BEV 50x25 at 1.2 m
    lift = DrivingModel(cfg.model).lift
    s = 128 / 1600  # = 72 / 900 = 0.08: fx' = 101.3136, cx' = 65.3016, cy' = 39.3208
    K = torch.tensor([[fx * s, 0, cx * s], [0, fy * s, cy * s], [0, 0, 1]], dtype=torch.float32)
    T = torch.tensor(front_cam2ego(t), dtype=torch.float32)
    pts = lift.geometry(K.view(1, 1, 3, 3), T.view(1, 1, 4, 4), (9, 16), (72, 128))  # (1, 1, 24, 9, 16, 3)
    assert pts.shape == (1, 1, 24, 9, 16, 3)
    # feature cell (row 4, col 8) sits at pixel (u, v) = (8.5 * 8, 4.5 * 8) = (68, 36); depth bin 12 = 1 + 12 * 44 / 23
    # d = 23.95652 m; camera x = (68 - 65.3016) / 101.3136 * d = 0.63806, camera y = (36 - 39.3208) / 101.3136 * d = -0.78523
    # ego: x = 1.70079 + d = 25.65731, y = 0.01594 - 0.63806 = -0.62212, z = 1.51095 + 0.78523 = 2.29618
    np.testing.assert_allclose(pts[0, 0, 12, 4, 8].numpy(), [25.65731, -0.62212, 2.29618], atol=1e-4)
    # row floor((25.65731 + 30) / 1.2) = floor(46.38) = 46; col floor((-0.62212 + 15) / 1.2) = floor(11.98) = 11
    idx, valid = lift.cell_index(pts)
    assert bool(valid[0, 0, 12, 4, 8]) and int(idx[0, 0, 12, 4, 8]) == 46 * 25 + 11
    # splat: all depth mass of that pixel at bin 12 and a feature only there -> exactly that BEV cell lights up
    depth = torch.zeros(1, 1, 24, 9, 16)
    depth[0, 0, 12, 4, 8] = 1.0
    feats = torch.zeros(1, 1, 32, 9, 16)
    feats[0, 0, :, 4, 8] = torch.arange(1.0, 33.0)
    bev = lift.splat(depth, feats, pts)  # (1, 32, 50, 25)
    nz = bev.abs().sum(1)[0].nonzero().tolist()
    assert nz == [[46, 11]]
    assert torch.equal(bev[0, :, 46, 11], torch.arange(1.0, 33.0))


def test_points_behind_the_range_or_above_the_height_limit_are_dropped():
    cfg = C.build("tiny")
    lift = DrivingModel(cfg.model).lift
    pts = torch.tensor([[0.0, 0.0, 0.0], [31.0, 0.0, 0.0], [0.0, -15.5, 0.0], [0.0, 0.0, 10.0], [-29.9, 14.9, -3.9]])
    idx, valid = lift.cell_index(pts)
    assert valid.tolist() == [True, False, False, False, True]
    assert int(idx[0]) == 25 * 25 + 12 and int(idx[4]) == 0 * 25 + 24  # (x=0 -> row 25, y=0 -> col 12); rear-left corner


def test_ego_status_is_ignored_unless_the_flag_is_on():
    cfg = C.build("tiny", {"model": {"use_ego_status": False}})
    torch.manual_seed(0)
    off = DrivingModel(cfg.model).eval()
    b = tiny_batch(cfg)
    b2 = dict(b, ego_status=b["ego_status"] + 5)
    assert torch.equal(off(b)["traj"], off(b2)["traj"])
    cfg.model.use_ego_status = True
    on = DrivingModel(cfg.model).eval()
    assert count_params(on) > count_params(off)
    assert not torch.allclose(on(b)["traj"], on(b2)["traj"])


def test_presets_list_only_what_they_change_and_build_distinct_sizes():
    sizes = {}
    for name in ("tiny", "small", "base"):
        doc = json.loads((C.PRESET_DIR / f"{name}.json").read_text())
        defaults = C.Config().to_dict()
        for section, fields in doc.items():
            if section.startswith("_"):
                continue
            for k, v in fields.items():
                d = defaults[section][k]
                assert (list(d) if isinstance(d, tuple) else d) != v, f"{name}.json repeats the default {section}.{k}"
        sizes[name] = count_params(DrivingModel(C.build(name).model))
    assert sizes["tiny"] < sizes["small"] < sizes["base"]
    base = C.build("base").model
    assert (base.bev_h, base.bev_w, base.bev_channels) == (100, 50, 256)  # 0.6 m cells over VAD's 60 x 30 m


def test_set_overrides_are_type_checked_and_unknown_keys_rejected():
    cfg = C.build("tiny", set_items=["model.bev_channels=64", "vlp.mode=alp", "train.lr=1e-3", "model.z_range=[-3, 2]"])
    assert cfg.model.bev_channels == 64 and cfg.vlp.mode == "alp" and cfg.train.lr == 1e-3
    assert cfg.model.z_range == (-3.0, 2.0)
    with pytest.raises(VLPError, match="unknown config key model.bev_chanels"):
        C.build("tiny", set_items=["model.bev_chanels=64"])
    with pytest.raises(VLPError, match="model.bev_channels: expected an integer"):
        C.build("tiny", set_items=["model.bev_channels=6.5"])
    with pytest.raises(VLPError, match="vlp.mode"):
        C.build("tiny", set_items=["vlp.mode=clip"])
    with pytest.raises(VLPError, match="unknown preset"):
        C.build("huge")


def test_config_round_trips_through_its_json():
    cfg = C.build("small", set_items=["vlp.w_alp=0.5"])
    again = C.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


def _lift_inputs(cfg, seed=0):
    """Depth probabilities, features and frustum points of the tiny model on the tiny batch."""
    torch.manual_seed(seed)
    model = DrivingModel(cfg.model)
    b = tiny_batch(cfg, B=2, seed=seed)
    m = cfg.model
    B, N = 2, 6
    fH, fW = m.image_h // model.backbone.stride, m.image_w // model.backbone.stride
    dp = torch.randn(B, N, m.depth_bins, fH, fW).softmax(2).requires_grad_()
    ft = torch.randn(B, N, m.image_channels, fH, fW).requires_grad_()
    pts = model.lift.geometry(b["intrinsics"], b["cam2ego"], (fH, fW), (m.image_h, m.image_w))
    return model.lift, dp, ft, pts


def test_the_matmul_splat_sums_exactly_what_the_index_add_reference_sums():
    cfg = C.build("tiny")
    lift, dp, ft, pts = _lift_inputs(cfg)
    ref = lift.splat_index_add(dp, ft, pts)  # (B, C, H, W)
    g_ref = torch.autograd.grad((ref * torch.arange(ref.numel()).view_as(ref).sin()).sum(), (dp, ft))
    out = lift.splat_matmul(dp, ft, pts)
    g_out = torch.autograd.grad((out * torch.arange(out.numel()).view_as(out).sin()).sum(), (dp, ft))
    assert out.shape == ref.shape == (2, cfg.model.image_channels, cfg.model.bev_h, cfg.model.bev_w)
    assert ref.abs().sum() > 0 and (ref != 0).float().mean() > 0.05  # the cameras do fill the grid
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_out, g_ref):  # the gradients reach depth and features alike
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)


def test_channels_last_and_bf16_autocast_keep_the_models_outputs():
    from vlp.model import precision as P

    cfg = C.build("tiny")
    torch.manual_seed(0)
    model = DrivingModel(cfg.model).eval()
    b = tiny_batch(cfg)
    with torch.no_grad():
        ref = model(b)
        model.channels_last()
        cl = model(b)
        with P.autocast("bf16", "cpu"):
            half = model(b)
    assert cl["bev"].is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(cl["traj"], ref["traj"], rtol=1e-4, atol=1e-4)
    assert half["traj"].dtype == torch.float32  # the waypoint head stays float32 under autocast
    assert half["bev"].dtype == torch.bfloat16  # ... while the convolutions ran in bf16
    err = (half["traj"] - ref["traj"]).abs().max() / ref["traj"].abs().max()
    assert 0 < err < 0.05, err  # bf16 changes the numbers a little, not the model


def test_precision_auto_resolves_per_device_and_bad_names_are_refused():
    from vlp.model import precision as P

    assert P.resolve("auto", "cpu") == ("bf16" if P.native_bf16("cpu") else "fp32")
    assert P.resolve("fp32", "cpu") == "fp32" and P.resolve("fp16", "cpu") == "fp16"
    assert P.grad_scaler("fp16", "cpu").is_enabled() and not P.grad_scaler("bf16", "cpu").is_enabled()
    with pytest.raises(VLPError, match="train.precision"):
        C.build("tiny", set_items=["train.precision=fp8"])
    with pytest.raises(VLPError, match="model.splat"):
        C.build("tiny", set_items=["model.splat=scatter"])


def _with_history(cfg, b, K, seed=1):
    """`b` plus K history frames (random images, the same rig, 3 m behind per step), CAN bus and past trajectory."""
    g = torch.Generator().manual_seed(seed)
    B = b["images"].shape[0]
    T = torch.eye(4).expand(B, K, 4, 4).clone()
    T[..., 0, 3] = -torch.arange(1, K + 1, dtype=torch.float32) * 3.0  # history frames 3 m behind per step
    return dict(b, hist_images=torch.randint(0, 256, (B, K, *b["images"].shape[1:]), generator=g, dtype=torch.uint8),
                hist_intrinsics=b["intrinsics"][:, None].expand(B, K, 6, 3, 3).clone(),
                hist_cam2ego=b["cam2ego"][:, None].expand(B, K, 6, 4, 4).clone(), hist_T=T,
                hist_can_bus=torch.randn(B, K, 9, generator=g), can_bus=torch.randn(B, 9, generator=g),
                ego_hist=torch.randn(B, 4, 2, generator=g), ego_hist_mask=torch.ones(B, 4, dtype=torch.bool))


def test_camera_only_reads_nothing_derived_from_the_ego_poses_and_camera_ego_does():
    from vlp.model.config import REGIMES, regime_of

    for regime in ("camera-only", "camera+ego"):
        cfg = C.build("tiny", {"model": {**REGIMES[regime], "history": 2, "use_ego_hist": regime == "camera+ego"}})
        assert regime_of(cfg.model) == regime
        torch.manual_seed(0)
        model = DrivingModel(cfg.model).eval()
        b = _with_history(cfg, tiny_batch(cfg), 2)
        poses_changed = dict(b, hist_T=b["hist_T"] + torch.tensor([[0, 0, 0, 2.0]] + [[0.0] * 4] * 3),
                             can_bus=b["can_bus"] + 3, hist_can_bus=b["hist_can_bus"] + 3, ego_status=b["ego_status"] + 3,
                             ego_hist=b["ego_hist"] + 3)
        with torch.no_grad():
            same = torch.equal(model(b)["traj"], model(poses_changed)["traj"])
        assert same == (regime == "camera-only"), regime


def test_history_bevs_have_no_gradient_keep_batchnorm_stats_and_are_aligned_by_the_poses(monkeypatch):
    cfg = C.build("tiny", {"model": {"history": 2, "align_history": True}})
    torch.manual_seed(0)
    model = DrivingModel(cfg.model).train()
    b = _with_history(cfg, tiny_batch(cfg), 2)
    seen = []
    real = model.encode

    def spy(images, intrinsics, cam2ego, can_bus=None, **kw):
        seen.append((torch.is_grad_enabled(), model.training, cam2ego.clone()))
        return real(images, intrinsics, cam2ego, can_bus, **kw)

    monkeypatch.setattr(model, "encode", spy)
    bn = model.bev_encoder[0][1]
    model(b)  # one pass: the current frame (grad, train mode) then the history (no grad, eval mode)
    (g0, t0, _), (g1, t1, hist_cam) = seen
    assert (g0, t0) == (True, True) and (g1, t1) == (False, False) and model.training
    want = (b["hist_T"][:, :, None] @ b["hist_cam2ego"]).flatten(0, 1)  # (B*K, 6, 4, 4) in the current ego frame
    torch.testing.assert_close(hist_cam, want)
    assert hist_cam[:, :, 0, 3].min() < -2.0  # 3 m behind: the cameras moved back
    before = bn.running_mean.clone()
    with torch.no_grad():
        model.history_bev(b)
    assert torch.equal(bn.running_mean, before)  # eval-mode BN: the no-grad history does not move the stats
    out = model(b)
    out["traj"].sum().backward()
    assert model.temporal[0].weight.grad is not None and model.temporal[0].weight.grad.abs().sum() > 0


def test_history_parts_computed_before_give_the_same_outputs_in_eval_mode():
    """A history frame's `image_features` (and, not re-aligned, its BEV: `frame_bev` of the step where it
    was the current frame) passed in give the outputs recomputing gives, bit for bit, in eval mode."""
    from vlp.model.model import stack_history

    for align in (True, False):
        cfg = C.build("tiny", {"model": {"history": 1, "align_history": align}})
        torch.manual_seed(0)
        model = DrivingModel(cfg.model).eval()
        b = tiny_batch(cfg, B=1)
        # the history frame as a current frame of its own (its own pose, cameras and CAN bus)
        prev = dict(b, images=b["hist_images"][:, 0], intrinsics=b["hist_intrinsics"][:, 0],
                    cam2ego=b["hist_cam2ego"][:, 0], can_bus=b["hist_can_bus"][:, 0])
        with torch.inference_mode():
            was = model(prev, keep_frame=True)
            ref = model(b)
            got = model(dict(b, hist_feats=was["frame_feats"]))
            assert torch.equal(got["traj"], ref["traj"]) and torch.equal(got["bev"], ref["bev"])
            if not align:
                got = model(dict(b, hist_bev=stack_history(was["frame_bev"], 1, 1)))
                assert torch.equal(got["traj"], ref["traj"]) and torch.equal(got["bev"], ref["bev"])
            else:  # aligned by the poses, the frame's own BEV is not its history BEV
                assert not torch.equal(model(dict(b, hist_bev=was["frame_bev"]))["bev"], ref["bev"])
