"""Extra negatives from the text bank (`vlp.negatives`, memory-bank style) for ALP and SLP: the logits
grow by K columns, a positive is never also a negative, and training draws them from the bank."""
from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
import torch

from vlp.core.bank import TextBank, sample_negatives
from vlp.core.losses import ALPLoss, SLPLoss, contrastive_logits, contrastive_stats

pytestmark = pytest.mark.usefixtures("one_thread")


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


def test_training_draws_k_bank_negatives_of_the_right_paradigm(tmp_path, monkeypatch):
    from test_data import build_work

    from vlp.model import config as C
    from vlp.core import losses
    from vlp.train.train import train

    dataroot, work = build_work(tmp_path / "world")
    cfg = C.build("tiny", {"data": {"dataroot": str(dataroot), "work": str(work), "lm": "fake"},
                           "vlp": {"negatives": 6}, "train": {"max_steps": 2}})
    seen = []
    for cls, name in ((losses.ALPLoss, "alp"), (losses.SLPLoss, "slp")):
        orig = cls.forward

        def spy(self, *args, _orig=orig, _name=name, **kw):
            pos, neg_emb, neg_ids = args[-3], args[-2], args[-1]
            seen.append((_name, tuple(neg_emb.shape), set(pos.tolist()), set(neg_ids.tolist())))
            return _orig(self, *args, **kw)

        monkeypatch.setattr(cls, "forward", spy)
    out = train(cfg, tmp_path / "run", progress=False)
    assert out["step"] == 2 and math.isfinite(out["losses"]["loss_alp"]) and math.isfinite(out["losses"]["loss_slp"])
    bank = TextBank.load(work, "fake", progress=False)
    pools = {p: set(bank.paradigm_rows(p).tolist()) for p in ("alp", "slp")}
    assert sorted({s[0] for s in seen}) == ["alp", "slp"] and len(seen) == 4
    for name, shape, pos, neg in seen:
        assert shape == (min(6, len(pools[name] - pos)), bank.dim)
        assert neg <= pools[name] and not neg & pos  # from its own paradigm, never a positive of the batch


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
