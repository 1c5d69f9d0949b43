"""The references every planning table carries and the splits and commands they are read with (issue 19):
ego-mlp-full's inputs, the blind twin (model.images=false), the scene-dependent split, the route's command."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


# ----------------------------------------------------------------------------- the scene-dependent split


def test_the_scene_dependent_split_keeps_braking_starting_and_turning_futures_only():
    from vlp.eval.metrics import departs_from_constant_velocity

    t = 0.5 * np.arange(1, 7)
    cruise = np.stack([8.0 * t, 0 * t], -1)  # 8 m/s straight
    brake = np.stack([8.0 * t - 0.5 * 1.0 * t ** 2, 0 * t], -1)  # -1 m/s^2: step speeds span 2.5 m/s
    gentle = np.stack([8.0 * t - 0.5 * 0.3 * t ** 2, 0 * t], -1)  # -0.3 m/s^2: they span 0.75 m/s
    r, w = 20.0, 0.1  # a left turn at 0.2 rad/s: 34 deg at 3 s
    th = w * np.arange(1, 7)
    turn = np.stack([r * np.sin(th), r * (1 - np.cos(th))], -1)
    drift = turn * np.array([1.0, 0.25])  # a slight curve: 9 deg at 3 s
    gt = np.stack([cruise, brake, gentle, turn, drift, brake])
    mask = np.ones((6, 6), bool)
    mask[5, 4:] = False  # the last future is cut short: never in the split
    assert departs_from_constant_velocity(gt, mask).tolist() == [False, True, False, True, False, False]


def test_every_evaluation_reports_the_scene_dependent_split_beside_the_whole(tmp_path):
    from vlp.eval.evaluate import evaluate_predictions
    import pyarrow as pa

    t = 0.5 * np.arange(1, 7)
    cruise = np.stack([8.0 * t, 0 * t], -1)
    brake = np.stack([8.0 * t - 0.5 * 1.0 * t ** 2, 0 * t], -1)
    fsl = lambda a, *shape: pa.FixedSizeListArray.from_arrays(pa.array(np.asarray(a, np.float32).ravel()), int(np.prod(shape)))  # noqa: E731
    samples = pa.table({"sample_token": ["a", "b"], "ego_fut_traj": fsl([cruise, brake], 6, 2),
                        "ego_fut_mask": pa.FixedSizeListArray.from_arrays(pa.array([True] * 12), 6)})
    agents = pa.table({"sample_token": pa.array([], pa.string()), "category": pa.array([], pa.string()),
                       "l": pa.array([], pa.float32()), "w": pa.array([], pa.float32()),
                       "fut_traj": fsl(np.zeros((0, 6, 2)), 6, 2), "fut_yaw": fsl(np.zeros((0, 6)), 6),
                       "fut_mask": pa.FixedSizeListArray.from_arrays(pa.array([], pa.bool_()), 6)})
    pred = {"sample_token": ["a", "b"], "traj": np.stack([cruise, cruise])}  # constant velocity for both
    res = evaluate_predictions(pred, samples, agents)
    d = res["scene_dependent"]
    assert d["n_samples"] == 1 and d["share_of_evaluated"] == 0.5
    l2_brake = np.abs(cruise[:, 0] - brake[:, 0])
    assert d["L2"]["3s"] == pytest.approx(l2_brake.mean())  # the braking sample alone
    assert res["L2"]["3s"] == pytest.approx(l2_brake.mean() / 2)  # the whole: halved by the cruising sample


# ----------------------------------------------------------------------------- ego-mlp-full


def test_ego_mlp_full_reads_every_ego_input_camera_and_ego_gets():
    from vlp.eval.baselines import ego_mlp_full_features

    rng = np.random.default_rng(0)
    n = 3
    samples = {"sample_token": np.array(["s0", "s1", "s2"]), "prev_sample_token": np.array(["", "s0", "s1"]),
               "ego_status": rng.normal(size=(n, 6)), "command_id": np.array([2, 0, 1]),
               "can_bus": rng.normal(size=(n, 9)), "ego_hist_traj": rng.normal(size=(n, 4, 2)),
               "ego_hist_mask": np.array([[False] * 4, [True, False, False, False], [True, True, False, False]])}
    f = ego_mlp_full_features(samples)
    assert f.shape == (3, 6 + 3 + 9 + 8 + 4 + 9)
    np.testing.assert_allclose(f[1, :6], samples["ego_status"][1], rtol=1e-6)
    assert f[1, 6:9].tolist() == [1, 0, 0]  # command 0 = right, one-hot
    np.testing.assert_allclose(f[1, 9:18], samples["can_bus"][1], rtol=1e-6)
    np.testing.assert_allclose(f[1, 18:26], (samples["ego_hist_traj"][1] * [[1], [0], [0], [0]]).ravel(), rtol=1e-6)
    assert f[1, 26:30].tolist() == [1, 0, 0, 0]
    np.testing.assert_allclose(f[1, 30:], samples["can_bus"][0], rtol=1e-6)  # the previous keyframe's CAN bus
    np.testing.assert_allclose(f[0, 30:], samples["can_bus"][0], rtol=1e-6)  # a first keyframe: its own


# ----------------------------------------------------------------------------- the blind twin


def test_the_blind_twin_sees_no_image_and_the_model_does():
    import torch

    from vlp.model.config import build
    from vlp.model.model import DrivingModel

    torch.manual_seed(0)
    cfg = build("tiny", {"model": {"history": 0}})
    B, N, H, W = 1, 6, cfg.model.image_h, cfg.model.image_w
    batch = {"intrinsics": torch.tensor([[[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]]]).expand(B, N, 3, 3),
             "cam2ego": torch.eye(4).expand(B, N, 4, 4).clone(), "command": torch.tensor([2]),
             "ego_status": torch.zeros(B, 6), "can_bus": torch.zeros(B, 9)}
    batch["cam2ego"][..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    imgs = [torch.randint(0, 256, (B, N, 3, H, W), dtype=torch.uint8, generator=torch.Generator().manual_seed(s))
            for s in (1, 2)]
    for images, differs in ((True, True), (False, False)):
        cfg.model.images = images
        model = DrivingModel(cfg.model).eval()
        with torch.no_grad():
            a, b = (model({**batch, "images": im})["traj"] for im in imgs)
        assert (not torch.equal(a, b)) == differs


# ----------------------------------------------------------------------------- the route's command


def _lane(kind, pts, turn="straight"):
    return SimpleNamespace(kind=kind, pts=np.asarray(pts, float), turn=turn)


def test_the_route_command_is_the_next_junctions_turn_known_before_the_ego_gets_there():
    """A route: road A (x 0..50), a left connector (to (60, 10)), road B (up to y 60), a right connector,
    road C. The command is `left` from the start (the junction ahead turns left) until the body leaves the
    left connector, then `right`, and `straight` once no junction is left."""
    from data.synth import route_commands

    xs = np.linspace(0, 50, 26)
    a = _lane("road", np.stack([xs, 0 * xs], 1))
    th = np.linspace(0, np.pi / 2, 10)
    left = _lane("connector", np.stack([50 + 10 * np.sin(th), 10 * (1 - np.cos(th))], 1), "left")
    ys = np.linspace(10, 60, 26)
    b = _lane("road", np.stack([60 + 0 * ys, ys], 1))
    right = _lane("connector", np.stack([60 + 10 * (1 - np.cos(th)), 60 + 10 * np.sin(th)], 1), "right")
    xc = np.linspace(70, 120, 26)
    c = _lane("road", np.stack([xc, 70 + 0 * xc], 1))
    cm = SimpleNamespace(lanes=[a, left, b, right, c])
    xy = np.array([[5, 0], [45, 0], [57.1, 2.9], [60, 30], [62.9, 67.1], [100, 70]], float)
    assert route_commands(cm, [0, 1, 2, 3, 4], xy) == ["left", "left", "left", "right", "right", "straight"]


def test_the_samples_table_carries_the_route_command_beside_vads(synth_root_noimg, tmp_path):
    from conftest import SYNTH_VERSION
    from data.tables import build_tables, load_table
    from vlp.model.data import driving_command_ids

    build_tables(synth_root_noimg, SYNTH_VERSION, tmp_path, progress=False, jobs=1)
    s = load_table(tmp_path, "samples")
    route, gt = driving_command_ids(s, "route"), driving_command_ids(s, "gt-future")
    assert set(route.tolist()) <= {0, 1, 2} and len(set(route.tolist())) > 1
    # the route announces a turn before the GT future shows it: turns appear earlier and last longer
    assert (route != 2).sum() > (gt != 2).sum()
    # where VAD's rule already sees a turn, the route agrees on its side almost always
    turning = gt != 2
    assert (route[turning] == gt[turning]).mean() > 0.8


def test_the_samples_table_carries_the_synthetic_egos_stop_point(synth_root_noimg, tmp_path):
    """vlp_stop_points.json (data.synth.STOP_POINT_RULE) -> samples.stop_gap_m: where the ego has a stop point
    within 60 m it brakes (its 3 s future falls short of constant speed by metres), elsewhere it does not;
    no file (real nuScenes) is null, and a broken file is an error naming it."""
    import json
    import shutil

    from conftest import SYNTH_VERSION
    from data.tables import build_tables, load_table
    from vlp.core.errors import VLPError

    build_tables(synth_root_noimg, SYNTH_VERSION, tmp_path / "w", progress=False, jobs=1)
    s = load_table(tmp_path / "w", "samples")
    assert s.column("stop_gap_m").null_count == 0
    gap = s.column("stop_gap_m").to_numpy()
    assert (gap >= 0).all()
    fut = np.asarray(s.column("ego_fut_traj").to_pylist())[:, 5]
    full = np.asarray(s.column("fut_valid").to_pylist())
    speed = np.asarray(s.column("ego_status").to_pylist())[:, 5]
    short = speed * 3.0 - np.linalg.norm(fut, axis=1)  # how far the 3 s future falls short of constant speed
    near, far = full & (gap < 60), full & (gap >= 60)
    assert near.sum() >= 10 and far.sum() >= 10
    assert short[near].mean() > 2.0 > 0.5 > short[far].mean()

    root = tmp_path / "d"
    shutil.copytree(synth_root_noimg, root)
    f = root / SYNTH_VERSION / "vlp_stop_points.json"
    f.unlink()
    build_tables(root, SYNTH_VERSION, tmp_path / "w2", progress=False, jobs=1)
    col = load_table(tmp_path / "w2", "samples").column("stop_gap_m")
    assert col.null_count == len(col) == len(s)
    tok = s.column("sample_token")[0].as_py()
    f.write_text(json.dumps({"rule": "", "gap_m": {tok: -1.0}}))
    with pytest.raises(VLPError, match=r"vlp_stop_points.json: not a stop-point file.*-1.0"):
        build_tables(root, SYNTH_VERSION, tmp_path / "w3", progress=False, jobs=1)
