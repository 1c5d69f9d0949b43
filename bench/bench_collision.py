"""Collision-metric throughput: fast path vs the rasterised reference (samples/s)."""
import sys, time
import numpy as np
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent.parent))
from vlp.eval.metrics import CollisionConfig, obstacles_from_agents, collisions, occupancy_grid, footprint_grid, planning_metrics

def make(N, A, seed=0):
    rng = np.random.default_rng(seed)
    M = N * A
    start = rng.uniform([-40, -40], [40, 40], size=(M, 2))
    vel = rng.uniform(-5, 5, size=(M, 2))
    fut = start[:, None] + vel[:, None] * 0.5 * np.arange(1, 7)[None, :, None]
    agents = {"sample_token": np.repeat(np.array([f"s{i}" for i in range(N)], dtype=object), A),
              "category": rng.choice(["vehicle.car", "human.pedestrian.adult", "movable_object.barrier"], M).astype(object),
              "l": rng.uniform(0.5, 5, M), "w": rng.uniform(0.5, 2.5, M), "fut_traj": fut,
              "fut_yaw": rng.uniform(-3, 3, (M, 6)), "fut_mask": rng.random((M, 6)) > 0.1}
    traj = np.cumsum(rng.uniform([0, -1], [5, 1], size=(N, 6, 2)), axis=1)
    return agents, [f"s{i}" for i in range(N)], traj

def med(f, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter(); f(); ts.append(time.perf_counter() - t0)
    return float(np.median(ts))

N, A = 1000, 40
agents, toks, traj = make(N, A)
rows = []
t_obs = med(lambda: obstacles_from_agents(agents, toks), 5)
obs = obstacles_from_agents(agents, toks)
for rot in (False, True):
    cfg = CollisionConfig(rotate_footprint=rot)
    t = med(lambda: collisions(traj, obs, cfg), 5)
    rows.append((f"fast, rotate={rot}", N, t, N / t))
gt = traj + 0.3
mask = np.ones((N, 6), bool)
t = med(lambda: planning_metrics(traj, gt, mask, obs), 5)
rows.append(("planning_metrics (GT + pred)", N, t, N / t))
n_ref = 20
a2, tk2, tr2 = make(n_ref, A)
o2 = obstacles_from_agents(a2, tk2)
t = med(lambda: (occupancy_grid(o2, n_ref) & footprint_grid(tr2)).any((-1, -2)), 3)
rows.append(("raster reference (200x200 grids)", n_ref, t, n_ref / t))
print(f"obstacles: {len(obs)} (box, step) entries for {N} samples x {A} agents; obstacles_from_agents median {t_obs*1e3:.1f} ms")
print(f"{'method':<34} {'samples':>8} {'median s':>9} {'samples/s':>11} {'vs ref':>8}")
ref = rows[-1][3]
for name, n, t, sps in rows:
    print(f"{name:<34} {n:>8} {t:>9.4f} {sps:>11.0f} {sps/ref:>7.0f}x")
