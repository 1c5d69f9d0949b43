"""Right of way in the synthetic world's intersections and the spawn check (data/synth_sim.py): hand-built
cases on the fixed city maps, the spawn rule over many seeds, and the GT trajectory's collisions."""
from __future__ import annotations

import numpy as np
import pytest

from data.geometry import obb_overlap
from data.synth_map import build_city
from data.synth_sim import SimConfig, TrafficSim, city_index


@pytest.fixture(scope="module")
def boston():
    return build_city("boston-seaport")


def _green_from(cm, node: int, approach: int, need: float) -> float:
    """The first time t0 >= 0 from which the approach's light is green for `need` seconds."""
    for t0 in np.arange(0.0, 60.0, 0.25):
        ts = np.arange(t0, t0 + need, 0.25)
        if (cm.light_state(np.full(len(ts), node), np.full(len(ts), approach), 0.0 + ts) == cm.GREEN_STATE).all():
            return float(t0)
    raise AssertionError("no green window")


def _left_and_oncoming(cm):
    """A 4-way intersection's left-turn connector and the oncoming straight connector it crosses (same phase)."""
    ix = city_index(cm)
    conns = [ln for ln in cm.lanes if ln.kind == "connector"]
    for ni, nd in enumerate(cm.nodes):
        if len(nd["approaches"]) != 4:
            continue
        for cl in (c for c in conns if c.turn == "left" and cm.lanes[c.incoming[0]].node_end == ni):
            a = ix.conn_id[cl.idx]
            for cs in conns:
                if (cs.turn == "straight" and ix.pair_kind[0][a, ix.conn_id[cs.idx]] == 1
                        and ix.conn_appr[cs.idx] % 2 == ix.conn_appr[cl.idx] % 2):
                    return ni, cl, cs
    raise AssertionError("no left turn across an oncoming straight")


def _run(sim):
    for _ in range(sim.n_steps):
        sim.step()
    return sim.S_rec, sim.V_rec


def _overlaps(sim, S) -> list:
    """(step, i, j) of every pair of present vehicles whose boxes overlap."""
    out = []
    half = np.stack([sim.length / 2, sim.size[:, 0] / 2], 1)
    for k in range(len(S)):
        X, Y, H = sim.vehicle_poses(S[k])
        on = np.flatnonzero(S[k] < sim.r_total - 1.0)
        for a in on:
            b = on[on > a]
            hit = obb_overlap(np.array([X[a], Y[a]]), half[a], H[a], np.stack([X[b], Y[b]], 1), half[b], H[b])
            out += [(k, int(a), int(j)) for j in b[hit]]
    return out


def test_the_conflict_table_has_crossings_merges_and_forks(boston):
    ix = city_index(boston)
    _, cl, cs = _left_and_oncoming(boston)
    a, b = ix.conn_id[cl.idx], ix.conn_id[cs.idx]
    for t in (0, 1):  # the car table and the long vehicles' one
        assert ix.pair_kind[t][a, b] == ix.pair_kind[t][b, a] == 1
        assert 0 <= ix.zone0[t][a, b] < ix.zone1[t][a, b] <= cl.length
        # a left turn and the opposite kerb-side turn join the same lane: merging; two connectors of one lane: a fork
        assert {int(k) for k in np.unique(ix.pair_kind[t])} == {0, 1, 2, 3}
    # a long vehicle's zone holds a car's, and it conflicts with more connectors
    assert ix.zone0[1][a, b] <= ix.zone0[0][a, b] and ix.zone1[1][a, b] >= ix.zone1[0][a, b]
    assert (ix.pair_kind[1] > 0).sum() > (ix.pair_kind[0] > 0).sum()
    assert ((ix.pair_kind[0] > 0) <= (ix.pair_kind[1] > 0)).all()
    # two straight connectors of neighbouring lanes (3.5 m apart, parallel) never conflict
    conns = [ln for ln in boston.lanes if ln.kind == "connector"]
    pairs = [(c, d) for c in conns for d in conns if c.turn == d.turn == "straight" and c.idx != d.idx
             and boston.lanes[c.incoming[0]].road == boston.lanes[d.incoming[0]].road
             and boston.lanes[c.incoming[0]].direction == boston.lanes[d.incoming[0]].direction]
    assert pairs and all(ix.pair_kind[0][ix.conn_id[c.idx], ix.conn_id[d.idx]] == 0 for c, d in pairs)
    assert ix.conn_rank[cs.idx] == 0 and ix.conn_rank[cl.idx] == 2


def test_a_left_turner_waits_for_the_oncoming_car_and_goes_after_it(boston):
    ni, cl, cs = _left_and_oncoming(boston)
    ix = city_index(boston)
    a, b = ix.conn_id[cl.idx], ix.conn_id[cs.idx]
    in_l, in_s = boston.lanes[cl.incoming[0]], boston.lanes[cs.incoming[0]]
    routes = [[in_l.idx, cl.idx, cl.outgoing[0]], [in_s.idx, cs.idx, cs.outgoing[0]]]
    cfg = SimConfig(duration=11.5, warmup=0.0)
    t0 = _green_from(boston, ni, in_l.approach, cfg.duration)
    # both arrive at the conflict zone at about the same time: the left turner from 25 m, the other from 40 m
    s0 = [in_l.length - 25.0, in_s.length - 40.0]
    sim = TrafficSim.hand_built(boston, routes, s0, [8.0, 10.0], cfg, t0=t0)
    S, V = _run(sim)
    on_l = S[:, 0] - in_l.length  # the left turner's body centre along its connector
    on_s = S[:, 1] - in_s.length
    enter = int(np.argmax(on_l > ix.zone0[0][a, b]))
    clear = int(np.argmax(on_s > ix.zone1[0][b, a]))
    assert on_l[-1] > cl.length and on_s[-1] > cs.length  # both went through
    assert clear < enter  # the oncoming car left the zone before the left turner entered it
    assert V[:enter, 0].min() < 3.0  # it slowed down (to a stop) for it
    assert not _overlaps(sim, S)
    # alone, the left turner does not stop
    alone = TrafficSim.hand_built(boston, routes[:1], s0[:1], [8.0], cfg, t0=t0)
    _, V1 = _run(alone)
    assert V1[:, 0].min() > 3.0
    # and the straight car never waited for the one turning across its path
    assert V[:, 1].min() > 0.9 * min(10.0, V[0, 1])


def test_no_deadlock_at_a_four_way_intersection_with_every_connector_busy(boston):
    """Two vehicles on every lane into a 4-way intersection, one per connector of the lane, queued, the lights
    cycling: every vehicle passes its connector, and no two boxes ever overlap."""
    ix = city_index(boston)
    ni = next(i for i, nd in enumerate(boston.nodes) if len(nd["approaches"]) == 4
              and sum(1 for ln in boston.lanes if ln.kind == "road" and ln.node_end == i) >= 6)
    routes, s0 = [], []
    for ln in boston.lanes:
        if ln.kind != "road" or ln.node_end != ni:
            continue
        for q, c in enumerate(ln.outgoing):
            for r in range(2):
                routes.append([ln.idx, c, boston.lanes[c].outgoing[0]])
                s0.append(ln.length - 6.0 - 9.0 * (q + len(ln.outgoing) * r))
    assert len(routes) >= 16
    cfg = SimConfig(duration=75.0, warmup=0.0)
    sim = TrafficSim.hand_built(boston, routes, s0, np.zeros(len(routes)), cfg)
    assert not len(sim.dropped)
    S, _ = _run(sim)
    past = np.array([S[-1, m] > sim.r_start[m, 2] + 2.3 for m in range(len(routes))])
    assert past.all(), f"{(~past).sum()} of {len(routes)} vehicles never passed the intersection"
    assert not _overlaps(sim, S[::2])
    assert ix.pair_kind[0][np.ix_(ix.conn_id[[r[1] for r in routes]], ix.conn_id[[r[1] for r in routes]])].max() >= 1


def test_the_spawn_check_drops_the_later_drawn_of_two_overlapping_vehicles(boston):
    ln = next(l for l in boston.lanes if l.kind == "road" and l.length > 60)
    c = ln.outgoing[0]
    route = [ln.idx, c, boston.lanes[c].outgoing[0]]
    sim = TrafficSim.hand_built(boston, [route] * 3, [30.0, 33.0, 45.0], [5.0] * 3, SimConfig(duration=2.0))
    assert sim.dropped.tolist() == [1]
    S, _ = _run(sim)
    sc = sim.scene()
    assert not sc.present[:, 0].any() and sc.present[:, 1].all()  # object columns: vehicles 1, 2


@pytest.mark.parametrize("loc", ["boston-seaport", "singapore-onenorth"])
def test_no_two_vehicles_or_a_vehicle_and_a_static_object_overlap_at_the_first_step(loc):
    cm = build_city(loc)
    dropped = 0
    for seed in range(12):
        sim = TrafficSim(cm, np.random.default_rng([seed, 5, 0]), SimConfig(duration=1.0))
        dropped += len(sim.dropped)
        assert not _overlaps(sim, sim.s[None])
        X, Y, H = sim.vehicle_poses(sim.s)
        on = np.flatnonzero(sim.s < sim.r_total - 1.0)
        half = np.stack([sim.length / 2, sim.size[:, 0] / 2], 1)
        xy, yaw, _, _ = sim.objects_at(float(sim.t[0]), sim.s, sim.v)  # every object column at the first step
        still = np.isin(sim.obj_role, (1, 3))  # parked vehicles and static objects
        for m in on:
            assert not obb_overlap(np.array([X[m], Y[m]]), half[m], H[m], xy[still], sim.obj_size[still][:, [1, 0]] / 2,
                                   yaw[still]).any()
    assert dropped > 0  # the draws do overlap sometimes: the check is exercised


def test_the_ego_never_overlaps_another_vehicle_in_a_small_world():
    """The batch world's ego (vehicle 0, an IDM driver that gives way) over 8 scenes of both cities: its body
    never overlaps another vehicle's at any simulation step."""
    for i in range(8):
        cm = build_city(("boston-seaport", "singapore-onenorth")[i % 2])
        sim = TrafficSim(cm, np.random.default_rng([0, i, 0]), SimConfig())
        S, _ = _run(sim)
        half = np.stack([sim.length / 2, sim.size[:, 0] / 2], 1)
        for k in range(sim.n_steps):
            X, Y, H = sim.vehicle_poses(S[k])
            on = np.flatnonzero(S[k, 1:] < sim.r_total[1:] - 1.0) + 1
            hit = obb_overlap(np.array([X[0], Y[0]]), half[0], H[0], np.stack([X[on], Y[on]], 1), half[on], H[on])
            assert not hit.any(), (i, k, on[hit])


@pytest.mark.slow
def test_the_gt_trajectory_never_collides_on_the_benchmark_val_split(tmp_path):
    """The default benchmark dataset (`synth --scenes 44 --val-scenes 16 --seed 0`; a scene's content does not
    depend on its images, so without them): the GT trajectory collides 0 times on val with the default rule."""
    from data.synth import generate
    from data.tables import build_tables
    from vlp.eval import evaluate as ev
    from vlp.eval.metrics import CollisionConfig, collisions, obstacles_from_agents, table_column

    generate(tmp_path / "data", scenes=44, seed=0, images=False, val_scenes=16, progress=False)
    build_tables(tmp_path / "data", None, tmp_path / "work", progress=False, jobs=1)
    S, A = ev.load_table(tmp_path / "work", "samples"), ev.load_table(tmp_path / "work", "agents")
    va = ev.split_rows(S, "val")
    tok = table_column(S, "sample_token").astype(str)[va].tolist()
    fut = table_column(S, "ego_fut_traj", (6, 2)).astype(np.float64)[va]
    mask = table_column(S, "ego_fut_mask", (6,)).astype(bool)[va] & np.isfinite(fut).all(-1)
    assert len(tok) == 640
    obs = obstacles_from_agents(A, tok)
    assert len(obs) > 10000
    assert not collisions(np.where(mask[..., None], fut, 0.0), obs, CollisionConfig(), step_mask=mask).any()
