"""Reference planners: constant velocity (straight / with yaw rate) and the ego-status MLP."""
from __future__ import annotations

import numpy as np
import pytest

from vlp.core.errors import VLPError
from vlp.eval.baselines import EgoMLPConfig, baseline_predict, const_velocity, ego_mlp_features, train_ego_mlp


def status(speed, yaw_rate=0.0, ax=0.0):
    return np.array([[speed, 0.0, ax, 0.0, yaw_rate, speed]], dtype=np.float32)


def test_constant_velocity_extrapolates_the_speed_along_the_heading():
    traj = const_velocity(status(4.0))
    assert traj.shape == (1, 6, 2)
    np.testing.assert_allclose(traj[0], [[2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [12, 0]], atol=1e-6)
    # the straight variant ignores the yaw rate
    np.testing.assert_allclose(const_velocity(status(4.0, yaw_rate=0.5)), traj)


def test_constant_turn_rate_makes_a_quarter_circle_in_three_seconds():
    w = np.pi / 6  # 90 degrees over 3 s; radius v / w
    v = 5.0
    traj = const_velocity(status(v, yaw_rate=w), use_yaw_rate=True)
    r = v / w
    np.testing.assert_allclose(traj[0, -1], [r, r], atol=1e-5)  # turning left: +y
    np.testing.assert_allclose(np.hypot(traj[0, :, 0], traj[0, :, 1] - r), r, atol=1e-5)  # on the circle
    right = const_velocity(status(v, yaw_rate=-w), use_yaw_rate=True)
    np.testing.assert_allclose(right[0, :, 1], -traj[0, :, 1], atol=1e-5)
    # a zero yaw rate is the straight extrapolation (no division by zero)
    np.testing.assert_allclose(const_velocity(status(v), use_yaw_rate=True), const_velocity(status(v)), atol=1e-6)


def synthetic_samples(n, seed=0):
    """Samples whose future is a function of speed, acceleration and command (which the MLP can learn)."""
    rng = np.random.default_rng(seed)
    speed = rng.uniform(0, 12, n)
    acc = rng.uniform(-2, 2, n)
    cmd = rng.integers(0, 3, n)
    t = 0.5 * np.arange(1, 7)
    x = np.clip(speed[:, None] * t + 0.5 * acc[:, None] * t**2, 0, None)
    lateral = np.array([-1.0, 1.0, 0.0])[cmd][:, None] * 0.4 * t**2  # right, left, straight
    st = np.stack([speed, np.zeros(n), acc, np.zeros(n), np.zeros(n), speed], 1).astype(np.float32)
    return {
        "sample_token": np.array([f"tok{i:04d}" for i in range(n)], dtype=object),
        "ego_status": st,
        "command_id": cmd,
        "ego_fut_traj": np.stack([x, lateral], -1).astype(np.float32),
        "ego_fut_mask": np.ones((n, 6), dtype=bool),
    }


FAST = EgoMLPConfig(hidden=64, layers=2, epochs=30, batch_size=100, lr=3e-3)


def test_ego_mlp_learns_what_constant_velocity_cannot():
    s = synthetic_samples(600)
    train, val = np.arange(0, 500), np.arange(500, 600)
    mlp, model = baseline_predict("ego-mlp", s, train, val, FAST)
    cv, _ = baseline_predict("const-vel", s, None, val)
    gt = s["ego_fut_traj"][val]
    err = lambda p: np.hypot(*(p["traj"] - gt).transpose(2, 0, 1)).mean()
    assert err(mlp) < 0.5 * err(cv)  # acceleration and command are in the inputs
    assert mlp["sample_token"] == [f"tok{i:04d}" for i in range(500, 600)]
    assert mlp["traj"].shape == (100, 6, 2) and mlp["traj"].dtype == np.float32
    # 9 -> 64 -> 64 -> 12
    assert mlp["n_params"] == (9 * 64 + 64) + (64 * 64 + 64) + (64 * 12 + 12) == model.n_params
    assert mlp["latency_ms"] > 0 and cv["n_params"] == 0


def test_ego_mlp_is_deterministic_for_a_seed():
    s = synthetic_samples(200)
    feats = ego_mlp_features(s["ego_status"], s["command_id"])
    cfg = EgoMLPConfig(hidden=32, layers=2, epochs=5, batch_size=32, seed=3)
    a = train_ego_mlp(feats, s["ego_fut_traj"], s["ego_fut_mask"], cfg).predict(feats)
    b = train_ego_mlp(feats, s["ego_fut_traj"], s["ego_fut_mask"], cfg).predict(feats)
    c = train_ego_mlp(feats, s["ego_fut_traj"], s["ego_fut_mask"], EgoMLPConfig(hidden=32, layers=2, epochs=5,
                                                                                batch_size=32, seed=4)).predict(feats)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_masked_future_steps_do_not_train_the_mlp():
    s = synthetic_samples(300)
    feats = ego_mlp_features(s["ego_status"], s["command_id"])
    poisoned = s["ego_fut_traj"].copy()
    mask = s["ego_fut_mask"].copy()
    poisoned[:, 4:] = np.nan  # unknown future: masked and NaN
    mask[:, 4:] = False
    cfg = EgoMLPConfig(hidden=32, layers=2, epochs=5, batch_size=32)
    out = train_ego_mlp(feats, poisoned, mask, cfg).predict(feats)
    assert np.isfinite(out).all()


def test_bad_inputs_name_the_field():
    s = synthetic_samples(10)
    s["ego_status"][3, 0] = np.nan
    with pytest.raises(VLPError, match="ego_status.*tok0003"):
        baseline_predict("const-vel", s, None, np.arange(10))
    with pytest.raises(VLPError, match="unknown baseline"):
        baseline_predict("oracle", s, None, np.arange(10))
    with pytest.raises(VLPError, match="command_id"):
        ego_mlp_features(np.zeros((2, 6)), np.array([0, 7]))
