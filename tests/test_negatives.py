"""Extra negatives from the text bank (`vlp.negatives`, memory-bank style) for ALP and SLP: the logits
grow by K columns, a positive is never also a negative, and training draws them from the bank."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
import torch

from vlp.core.bank import NegativePool, TextBank, negative_seed, sample_negatives
from vlp.core.losses import ALPLoss, SLPLoss, contrastive_logits, contrastive_stats

pytestmark = pytest.mark.usefixtures("one_thread")
CHOSEN_K = 64  # vlp.negatives: the default chosen in docs/benchmarks.md "SLP negatives (issue 23)"


def test_logits_are_n_by_n_plus_k_with_in_batch_columns_first():
    g = torch.Generator().manual_seed(0)
    a, b, nb = torch.randn(5, 8, generator=g), torch.randn(5, 8, generator=g), torch.randn(7, 8, generator=g)
    ids, neg_ids = torch.arange(5), torch.arange(100, 107)
    logits = contrastive_logits(a, b, 3.0, ids, nb, neg_ids)
    assert logits.shape == (5, 12)
    assert torch.allclose(logits[:, :5], contrastive_logits(a, b, 3.0, ids))
    an, nn_ = torch.nn.functional.normalize(a, dim=1), torch.nn.functional.normalize(nb, dim=1)
    assert torch.allclose(logits[:, 5:], 3.0 * an @ nn_.T, atol=1e-6)


def test_a_negative_with_the_positives_text_is_masked_for_that_row_only():
    g = torch.Generator().manual_seed(1)
    a, b, nb = torch.randn(3, 8, generator=g), torch.randn(3, 8, generator=g), torch.randn(4, 8, generator=g)
    ids = torch.tensor([10, 11, 12])
    neg_ids = torch.tensor([11, 50, 10, 51])  # negatives 0 and 2 carry the texts of rows 1 and 0
    logits = contrastive_logits(a, b, 5.0, ids, nb, neg_ids)[:, 3:]  # (3, 4)
    masked = torch.isinf(logits)
    assert masked.tolist() == [[False, False, True, False], [True, False, False, False], [False] * 4]
    assert (logits[masked] < 0).all()


def test_uninformative_features_cost_log_of_all_candidates():
    # every feature and text the same: all logits equal, so feature -> text costs log(N + K) and
    # text -> feature log N: a batch of 4 alone is capped at log 4, K negatives lift the cap
    n, k = 4, 60
    a, b, nb = torch.ones(n, 8), torch.ones(n, 8), torch.ones(k, 8)
    loss, _ = contrastive_stats(a, b, 1.0, torch.arange(n))
    assert math.isclose(loss.item(), math.log(n), rel_tol=1e-5)
    loss_k, _ = contrastive_stats(a, b, 1.0, torch.arange(n), nb, torch.arange(100, 100 + k))
    assert math.isclose(loss_k.item(), (math.log(n + k) + math.log(n)) / 2, rel_tol=1e-5)


def test_alp_and_slp_adapt_the_negatives_and_report_k():
    torch.manual_seed(0)
    slp = SLPLoss(text_dim=16, query_dim=8)
    ego, text = torch.randn(4, 8, requires_grad=True), torch.randn(4, 16)
    out = slp(ego, text, torch.arange(4), torch.randn(9, 16), torch.arange(10, 19))
    assert out["slp_negatives"].item() == 9 and torch.isfinite(out["loss_slp"])
    out["loss_slp"].backward()
    assert ego.grad is not None and slp.F_ego.net[0].weight.grad is not None
    alp = ALPLoss(text_dim=16, bev_dim=8)
    bev = torch.randn(2, 8, 10, 10)
    masks = torch.zeros(3, 10, 10, dtype=torch.bool)
    masks[0, :3, :3] = masks[1, 5:, 5:] = masks[2, 2:6, 2:6] = True
    out = alp(bev, masks, torch.tensor([0, 0, 1]), torch.randn(3, 16), torch.tensor([0, 1, 2]),
              torch.randn(5, 16), torch.tensor([7, 8, 9, 10, 11]))
    assert out["alp_negatives"].item() == 5 and torch.isfinite(out["loss_alp"])
    assert "alp_negatives" not in alp(bev, masks, torch.tensor([0, 0, 1]), torch.randn(3, 16), torch.arange(3))
    # no agents, negatives given: still a differentiable 0
    empty = alp(bev, torch.zeros(0, 10, 10, dtype=torch.bool), torch.zeros(0, dtype=torch.long), torch.zeros(0, 16),
                torch.zeros(0, dtype=torch.long), torch.randn(5, 16), torch.arange(5))
    assert empty["loss_alp"].item() == 0.0 and empty["loss_alp"].requires_grad


def test_sampled_negatives_come_from_the_pool_and_never_are_a_positive():
    pool = torch.arange(0, 200, 2)  # 100 rows of one paradigm
    g = torch.Generator().manual_seed(3)
    for _ in range(50):
        pos = pool[torch.randint(0, 100, (6,), generator=g)]
        neg = sample_negatives(pool, pos, 32, generator=g)
        assert neg.shape == (32,) and len(set(neg.tolist())) == 32
        assert set(neg.tolist()) <= set(pool.tolist()) and not set(neg.tolist()) & set(pos.tolist())
    few = sample_negatives(pool[:5], pool[:2], 32)
    assert sorted(few.tolist()) == pool[2:5].tolist()  # fewer candidates than K: all of them
    assert len(sample_negatives(pool, pool, 8)) == 0


def test_bank_pools_are_the_rows_of_each_paradigm():
    keys = pa.array(["alp/fg/full/a", "alp/fg/full/b", "alp/ego/full/s", "slp/ego/full/s", "slp/ego/full/t"])
    key_rows = np.array([0, 1, 1, 2, 3])  # a and b... b shares its text with the ego prompt
    bank = TextBank(torch.zeros(4, 3), keys, key_rows, pa.array(["h0", "h1", "h2", "h3"]), "x", "full", ".", {})
    assert bank.paradigm_rows("alp").tolist() == [0, 1] and bank.paradigm_rows("slp").tolist() == [2, 3]


def _capture_negatives(monkeypatch):
    """Record every draw of TrainModule.negatives: (paradigm, step, batch rows, batch scenes, drawn rows)."""
    from vlp.train.train import TrainModule

    seen = []
    orig = TrainModule.negatives

    def spy(self, paradigm, rows, scenes, bank_emb):
        out = orig(self, paradigm, rows, scenes, bank_emb)
        seen.append((paradigm, self.neg_step, rows.clone(), list(scenes), None if out is None else out.clone()))
        return out

    monkeypatch.setattr(TrainModule, "negatives", spy)
    return seen


def test_training_draws_k_negatives_of_the_training_texts_seeded_by_the_step(tmp_path, monkeypatch):
    from test_data import build_work

    from vlp.model import config as C
    from vlp.model.data import DrivingDataset
    from vlp.train.train import train

    dataroot, work = build_work(tmp_path / "world")
    cfg = C.build("tiny", {"data": {"dataroot": str(dataroot), "work": str(work), "lm": "fake"},
                           "vlp": {"negatives": 3, "negatives_for": "alp,slp"}, "train": {"max_steps": 3}})
    seen = _capture_negatives(monkeypatch)
    out = train(cfg, tmp_path / "run", progress=False)
    assert out["step"] == 3 and math.isfinite(out["losses"]["loss_alp"]) and math.isfinite(out["losses"]["loss_slp"])
    bank = TextBank.load(work, "fake", progress=False)
    items = DrivingDataset(cfg, "train", bank=bank, verbose=False).items
    val_items = DrivingDataset(cfg, "val", bank=bank, verbose=False).items
    assert [(p, st) for p, st, *_ in seen] == [(p, st) for st in range(3) for p in ("alp", "slp")]
    for paradigm, step, rows, scenes, neg in seen:
        def texts(its):
            return {r for it in its for r in ([it.slp_row] if paradigm == "slp" else
                                               [it.ego_row, *it.fg_rows.tolist(), *it.lane_rows.tolist()])}
        train_texts = texts(items)
        same_scene = texts([it for it in items if it.scene in scenes])
        assert len(scenes) == 2 and all(s.startswith("scene-") for s in scenes)  # the batch's scenes (batch 2)
        allowed = train_texts - same_scene - set(rows.tolist())
        assert len(neg) == min(3, len(allowed)) and set(neg.tolist()) <= allowed
        # only training texts: a val sample's prompt is never a negative
        assert not set(neg.tolist()) & (texts(val_items) - train_texts)
        # the draw is a function of (train.seed, step, rank, paradigm) only
        g = torch.Generator().manual_seed(negative_seed(cfg.train.seed, step, 0, paradigm))
        again = NegativePool.from_items(items, paradigm).draw(rows, scenes, 3, generator=g)
        assert torch.equal(neg, again)


def test_the_default_gives_slp_alone_bank_negatives_and_zero_turns_them_off(tmp_path, monkeypatch):
    from test_data import build_work

    from vlp.model import config as C
    from vlp.train.train import train

    dataroot, work = build_work(tmp_path / "world")
    data = {"dataroot": str(dataroot), "work": str(work), "lm": "fake"}
    seen = _capture_negatives(monkeypatch)
    train(C.build("tiny", {"data": data, "train": {"max_steps": 1}}), tmp_path / "on", progress=False)
    drawn = {p: n for p, _, _, _, n in seen}
    assert drawn["alp"] is None and drawn["slp"] is not None and len(drawn["slp"]) > 0
    seen.clear()
    train(C.build("tiny", {"data": data, "train": {"max_steps": 1}}, ["vlp.negatives=0"]), tmp_path / "off", progress=False)
    assert {p: n for p, _, _, _, n in seen} == {"alp": None, "slp": None}


def test_ddp_gathers_the_negatives_with_the_batch(tmp_path):  # ~30 s on a loaded 2-core machine
    import json
    import os
    import subprocess
    import sys

    from test_data import build_work
    from test_train import REPO, train_cli

    world = build_work(tmp_path / "world")
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "cli.py",
           *train_cli(world, out, "--lm", "fake", "--max-steps", "2", "--set", "vlp.gather=true",
                      "--set", "vlp.negatives=5")]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert res.returncode == 0, res.stderr[-3000:]
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert all(math.isfinite(r["loss_alp"]) and math.isfinite(r["loss_slp"]) for r in rows)
    assert json.loads((out / "config.json").read_text())["vlp"]["negatives"] == 5


def test_the_pool_excludes_the_positives_identical_texts_and_the_batchs_scenes():
    # texts 0..7; text 5 is the prompt of two samples of different scenes (identical texts share a row)
    rows = [0, 1, 2, 3, 4, 5, 5, 6, 7]
    scenes = ["s0", "s0", "s0", "s1", "s1", "s1", "s2", "s2", "s3"]
    pool = NegativePool(rows, scenes)
    assert pool.rows.tolist() == list(range(8)) and len(pool) == 8
    assert pool.scene_rows["s2"].tolist() == [5, 6]
    for seed in range(20):
        g = torch.Generator().manual_seed(seed)
        neg = pool.draw(torch.tensor([5, 0]), ["s2", "s0"], 8, generator=g)
        # not the positives (5 also stands for its identical twin in s1), nor any text of s0 / s2
        assert sorted(neg.tolist()) == [3, 4, 7]
    # a scene outside the pool (a val batch) excludes only the batch's own texts
    assert sorted(pool.draw(torch.tensor([1]), ["val-scene"], 10).tolist()) == [0, 2, 3, 4, 5, 6, 7]
    # K smaller than the candidates: K distinct allowed rows
    neg = pool.draw(torch.tensor([3]), ["s1"], 2, generator=torch.Generator().manual_seed(0))
    assert len(set(neg.tolist())) == 2 and set(neg.tolist()) <= {0, 1, 2, 6, 7}
    with pytest.raises(ValueError, match="pair up"):
        NegativePool([1, 2], ["s0"])


def test_the_same_seed_and_step_draw_the_same_negatives_and_other_steps_ranks_others():
    pool = NegativePool(np.arange(500), [f"s{i // 10}" for i in range(500)])
    pos, scenes = torch.tensor([12, 250]), ["s1", "s25"]

    def draw(seed, step, rank=0, paradigm="slp"):
        return pool.draw(pos, scenes, 16, generator=torch.Generator().manual_seed(negative_seed(seed, step, rank, paradigm)))

    assert torch.equal(draw(0, 7), draw(0, 7))
    others = [draw(0, 8), draw(1, 7), draw(0, 7, rank=1), draw(0, 7, paradigm="alp")]
    assert all(not torch.equal(draw(0, 7), o) for o in others)
    assert len({negative_seed(s, t, r, p) for s in range(3) for t in range(50) for r in range(4) for p in ("alp", "slp")}) == 1200


def test_the_loss_with_k_negatives_is_the_hand_computed_infonce():
    # two pairs, three extra negatives (the third carries row 0's text: masked for row 0 only), scale 2
    a = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    b = torch.tensor([[3.0, 4.0], [0.0, 1.0]])
    nb = torch.tensor([[1.0, 1.0], [-1.0, 0.0], [5.0, 0.0]])
    ids, neg_ids = torch.tensor([10, 11]), torch.tensor([20, 21, 10])
    s = 2.0
    an = [[1.0, 0.0], [0.0, 1.0]]
    bn = [[0.6, 0.8], [0.0, 1.0]]
    r2 = 1 / math.sqrt(2)
    nn_ = [[r2, r2], [-1.0, 0.0], [1.0, 0.0]]

    def dot(u, v):
        return s * (u[0] * v[0] + u[1] * v[1])

    def nll(logits, target):
        return -logits[target] + math.log(sum(math.exp(x) for x in logits))

    row0 = [dot(an[0], bn[0]), dot(an[0], bn[1]), dot(an[0], nn_[0]), dot(an[0], nn_[1])]  # nn_[2] masked
    row1 = [dot(an[1], bn[0]), dot(an[1], bn[1])] + [dot(an[1], n) for n in nn_]
    feat_to_text = (nll(row0, 0) + nll(row1, 1)) / 2
    col0 = [dot(an[0], bn[0]), dot(an[1], bn[0])]
    col1 = [dot(an[0], bn[1]), dot(an[1], bn[1])]
    text_to_feat = (nll(col0, 0) + nll(col1, 1)) / 2
    want = (feat_to_text + text_to_feat) / 2
    loss, acc = contrastive_stats(a, b, s, ids, nb, neg_ids)
    assert loss.item() == pytest.approx(want, rel=1e-6)
    # the same through SLPLoss: its adapter maps the texts, the scale is the module's
    torch.manual_seed(0)
    slp = SLPLoss(text_dim=3, query_dim=2, init_scale=s)
    t, tn = torch.randn(2, 3), torch.randn(3, 3)
    with torch.no_grad():
        bb, nbb = slp.F_ego(t), slp.F_ego(tn)
    got = slp(a, t, ids, tn, neg_ids)["loss_slp"].item()
    assert got == pytest.approx(contrastive_stats(a, bb, s, ids, nbb, neg_ids)[0].item(), rel=1e-5)
    assert got != pytest.approx(contrastive_stats(a, bb, s, ids)[0].item(), rel=1e-3)  # the negatives count


def test_the_chosen_default_reaches_the_demo_and_every_vlp_row_of_the_experiments():
    from pathlib import Path

    from vlp.experiments.experiment import EXPERIMENTS, Setup, plan_rows, train_args
    from vlp.model import config as C

    for preset in (None, "tiny", "small", "base"):
        cfg = C.build(preset)
        assert (cfg.vlp.negatives, cfg.vlp.negatives_for) == (CHOSEN_K, "slp")
        assert cfg.negatives_of("slp") == CHOSEN_K and cfg.negatives_of("alp") == 0
    assert C.build("tiny", set_items=["vlp.negatives=0"]).negatives_of("slp") == 0
    with pytest.raises(C.VLPError, match="negatives_for"):
        C.build("tiny", set_items=["vlp.negatives_for=lanes"])
    setup = Setup(Path("d"), Path("w"), Path("o"))
    n_slp = 0
    for name in EXPERIMENTS:
        if name == "lm":
            continue  # its rows come from the caches on disk; the same Row defaults as the others
        for row in plan_rows(name, setup):
            args = train_args(row, setup)
            sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
            if "slp" not in row.vlp.split(","):  # the baseline, +ALP: the setting does not touch them, nor their keys
                assert not any(s.startswith("vlp.negatives") for s in sets)
            else:  # named in the run's key, so a run trained before the default changed is not reused
                assert f"vlp.negatives={CHOSEN_K}" in sets and "vlp.negatives_for=slp" in sets
                n_slp += 1
    assert n_slp >= 8  # +SLP, ALP+SLP, the new-city and prompt-field VLP rows
    off = Setup(Path("d"), Path("w"), Path("o"), set_items=["vlp.negatives=0"])
    args = train_args(plan_rows("planning", off)[-2], off)
    sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    assert sets[-1] == "vlp.negatives=0"  # the user's --set comes last and wins
