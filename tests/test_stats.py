"""The scene-clustered paired bootstrap behind the experiment tables' intervals (vlp/eval/stats.py)."""
from __future__ import annotations

import numpy as np
import pytest

from vlp.eval.stats import cluster_bootstrap, paired_interval, per_sample_values


def synthetic(effect: float, n_scenes: int = 16, frames: int = 30, scene_sd: float = 0.3, noise_sd: float = 0.1,
              seed: int = 1):
    """Paired differences with a per-scene offset shared by the scene's frames (frames are not independent)."""
    rng = np.random.default_rng(seed)
    scene_eff = rng.normal(0.0, scene_sd, n_scenes)  # what a scene adds to the difference
    d = effect + np.repeat(scene_eff, frames) + rng.normal(0.0, noise_sd, n_scenes * frames)
    return d, np.repeat(np.arange(n_scenes), frames)


def test_a_known_effect_is_inside_the_interval_and_zero_is_not():
    d, scenes = synthetic(effect=-0.5)
    r = cluster_bootstrap(d, scenes)
    assert r["lo"] < -0.5 < r["hi"] and r["hi"] < 0
    assert r["p"] < 0.01 and r["n_clusters"] == 16 and r["n"] == 16 * 30
    assert r["mean"] == pytest.approx(d.mean())


def test_no_effect_gives_an_interval_around_zero_and_a_large_p():
    d, scenes = synthetic(effect=0.0, seed=2)
    d -= d.mean()  # exactly no effect in the sample
    r = cluster_bootstrap(d, scenes)
    assert r["lo"] < 0 < r["hi"] and r["p"] > 0.5


def test_no_effect_is_rejected_at_about_the_nominal_rate():
    rejections = [cluster_bootstrap(*synthetic(effect=0.0, seed=s), n_boot=500)["p"] < 0.05 for s in range(60)]
    assert np.mean(rejections) < 0.15  # nominal 5 % (60 draws; a percentile bootstrap of 16 clusters is a little liberal)


def test_scene_clusters_widen_the_interval_over_a_frame_level_bootstrap():
    d, scenes = synthetic(effect=-0.1)
    by_scene = cluster_bootstrap(d, scenes)
    by_frame = cluster_bootstrap(d, np.arange(len(d)))  # every frame its own cluster
    assert (by_scene["hi"] - by_scene["lo"]) > 3 * (by_frame["hi"] - by_frame["lo"])


def test_the_interval_is_reproducible_and_empty_input_is_nan():
    d, scenes = synthetic(effect=-0.2)
    assert cluster_bootstrap(d, scenes) == cluster_bootstrap(d, scenes)
    assert np.isnan(cluster_bootstrap(np.zeros(0), np.zeros(0))["lo"])


def rows(tokens, scenes, l2, col, evaluated=True):
    """Per-sample results rows (6 steps a sample) as the evaluation writes them."""
    n = len(tokens)
    return {"sample_token": np.repeat(tokens, 6).tolist(), "scene_token": np.repeat(scenes, 6).tolist(),
            "scene_name": [""] * 6 * n, "step": np.tile(np.arange(6), n).tolist(),
            "evaluated": [evaluated] * 6 * n, "gt_valid": [True] * 6 * n,
            "l2": np.ravel(l2).tolist(), "col": np.ravel(col).tolist(), "curb": [None] * 6 * n}


def test_per_sample_values_are_the_horizon_means_averaged_and_pair_by_token():
    l2 = np.array([[1, 1, 2, 2, 3, 3], [0, 0, 0, 0, 0, 6]], float)
    col = np.zeros((2, 6), bool)
    col[1, 5] = True
    vals = per_sample_values(rows(["a", "b"], ["s0", "s1"], l2, col), "stp3")
    # a: 1s mean(1, 1) = 1, 2s mean(1, 1, 2, 2) = 1.5, 3s mean(all) = 2 -> 1.5
    assert vals["a"] == ("s0", {"L2 avg": pytest.approx(1.5), "Col% avg": 0.0, "Curb% avg": pytest.approx(np.nan, nan_ok=True)})
    assert vals["b"][1]["L2 avg"] == pytest.approx(1.0 / 3) and vals["b"][1]["Col% avg"] == pytest.approx(100 / 18)
    base = per_sample_values(rows(["b", "a"], ["s1", "s0"], np.zeros((2, 6)), np.zeros((2, 6), bool)), "stp3")
    r = paired_interval([vals], [base], "L2 avg", n_boot=200)
    assert r["mean"] == pytest.approx((1.5 + 1.0 / 3) / 2) and r["n"] == 2 and r["n_clusters"] == 2
    assert paired_interval([vals], [None], "L2 avg") is None  # a seed without per-sample results: no interval
    assert r["n_seeds"] == 1 and r["n_seeds_asked"] == 1
    # two seeds asked, the baseline has only the first: paired on that one seed, and it says so
    two = paired_interval([vals, vals], [base, None], "L2 avg", n_boot=200)
    assert two["mean"] == pytest.approx(r["mean"]) and two["n"] == 2 and (two["n_seeds"], two["n_seeds_asked"]) == (1, 2)
