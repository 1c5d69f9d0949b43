"""Spec of `vlp/core/losses.py`: the shared contrastive loss, ALP (pooled BEV vs prompt) and SLP (ego query vs prompt)."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vlp.core.grid import BEVGrid
from vlp.core.losses import ALPLoss, SLPLoss, contrastive_loss, contrastive_stats, masked_mean_pool
from vlp.core.raster import box_masks


@pytest.fixture(autouse=True)
def one_torch_thread():
    """These tensors are tiny: one intra-op thread is fastest, and immune to a busy machine's OpenMP spin-waits."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_loss_is_lower_for_aligned_than_for_shuffled_pairs():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(16, 32, generator=g)
    b = a + 0.3 * torch.randn(16, 32, generator=g)
    perm = torch.roll(torch.arange(16), 1)
    aligned = contrastive_loss(a, b, 10.0)
    shuffled = contrastive_loss(a, b[perm], 10.0)
    assert aligned < 0.5 * shuffled
    assert aligned < math.log(16) < shuffled  # log N is the loss of uninformative features


def test_identical_texts_are_not_negatives_of_each_other():
    # agents 0 and 1 have the same text (id 7): their cross terms drop out of both softmaxes
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(3, 8, generator=g), torch.randn(3, 8, generator=g)
    ids = torch.tensor([7, 7, 3])
    s = 5.0
    L = s * F.normalize(a, dim=1) @ F.normalize(b, dim=1).T  # (3, 3)

    def ce(row, i, allowed):  # -log softmax over the allowed entries of one row
        return -(row[i] - torch.logsumexp(row[allowed], 0))

    rows = [ce(L[0], 0, [0, 2]), ce(L[1], 1, [1, 2]), ce(L[2], 2, [0, 1, 2])]
    cols = [ce(L[:, 0], 0, [0, 2]), ce(L[:, 1], 1, [1, 2]), ce(L[:, 2], 2, [0, 1, 2])]
    expected = (sum(rows) / 3 + sum(cols) / 3) / 2
    got = contrastive_loss(a, b, s, ids)
    assert torch.allclose(got, expected, atol=1e-6)
    assert not torch.allclose(got, contrastive_loss(a, b, s, None))  # the masking changed something
    assert torch.allclose(contrastive_loss(a, b, s, torch.tensor([0, 1, 2])), contrastive_loss(a, b, s, None))


def test_all_identical_texts_give_zero_loss_and_perfect_accuracy():
    a, b = torch.randn(4, 8), torch.randn(4, 8)
    loss, acc = contrastive_stats(a, b, 10.0, torch.zeros(4, dtype=torch.long))
    assert loss.item() == pytest.approx(0.0, abs=1e-6) and acc.item() == 1.0


def test_logit_scale_starts_at_clip_init_and_is_clamped_at_100():
    alp = ALPLoss(text_dim=8, bev_dim=4)
    assert alp.scale().item() == pytest.approx(1 / 0.07)
    with torch.no_grad():
        alp.log_scale.fill_(math.log(1000.0))
    bev = torch.randn(1, 4, 5, 5)
    masks = torch.zeros(2, 5, 5, dtype=torch.bool)
    masks[0, 0, 0] = masks[1, 4, 4] = True
    out = alp(bev, masks, torch.zeros(2, dtype=torch.long), torch.randn(2, 8), torch.tensor([0, 1]))
    assert out["alp_scale"].item() == pytest.approx(100.0)
    out["loss_alp"].backward()
    assert alp.log_scale.grad.item() == 0.0  # no push beyond the clamp
    with pytest.raises(ValueError):
        ALPLoss(8, 4, init_scale=200.0)


def test_masked_pooling_equals_a_hand_loop():
    g = torch.Generator().manual_seed(2)
    bev = torch.randn(3, 6, 7, 9, generator=g)
    masks = torch.rand(5, 7, 9, generator=g) > 0.6
    batch_idx = torch.tensor([2, 0, 0, 1, 2])
    pooled, counts = masked_mean_pool(bev, masks.numpy(), batch_idx.numpy())  # numpy inputs are fine
    for i in range(5):
        cells = bev[batch_idx[i]][:, masks[i]]  # (C, n_i)
        assert torch.allclose(pooled[i], cells.mean(1), atol=1e-6)
        assert counts[i] == masks[i].sum()


def test_gradient_reaches_the_bev_map_only_inside_the_masks_and_the_adapter():
    grid = BEVGrid(x_range=(-10, 10), y_range=(-5, 5), bev_h=20, bev_w=10)
    masks = box_masks([[0, 0, 4, 2, 0], [5, 2, 3, 2, 0.5], [-5, -2, 3, 2, 0.0]], grid)
    bev = torch.randn(2, 8, 20, 10, requires_grad=True)
    alp = ALPLoss(text_dim=12, bev_dim=8)
    out = alp(bev, masks, torch.tensor([0, 0, 1]), torch.randn(3, 12), torch.tensor([0, 1, 2]))
    out["loss_alp"].backward()
    grad_cells = bev.grad.abs().sum(1) > 0  # (B, H, W)
    assert (grad_cells[0] == torch.as_tensor(masks[0] | masks[1])).all()
    assert (grad_cells[1] == torch.as_tensor(masks[2])).all()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in alp.F_bev.parameters())
    assert alp.log_scale.grad is not None
    assert set(out) == {"loss_alp", "alp_scale", "alp_acc", "alp_n", "alp_empty"}
    assert not out["alp_acc"].requires_grad and not out["alp_scale"].requires_grad


def test_one_or_no_agents_give_zero_loss_with_the_graph_intact():
    alp = ALPLoss(text_dim=6, bev_dim=4)
    for n in (0, 1):
        bev = torch.randn(1, 4, 5, 5, requires_grad=True)
        masks = torch.zeros(n, 5, 5, dtype=torch.bool)
        masks[:, 2, 2] = True
        out = alp(bev, masks, torch.zeros(n, dtype=torch.long), torch.randn(n, 6), torch.arange(n))
        assert out["loss_alp"].item() == 0.0 and out["alp_n"].item() == n
        out["loss_alp"].backward()
        assert bev.grad is not None
    slp = SLPLoss(text_dim=6, query_dim=4)
    out = slp(torch.randn(0, 4, requires_grad=True), torch.randn(0, 6), None)
    out["loss_slp"].backward()
    assert out["loss_slp"].item() == 0.0 and math.isnan(out["slp_acc"].item())
    assert all(p.grad is not None for p in slp.parameters())


def test_agents_with_empty_masks_are_left_out_and_counted():
    alp = ALPLoss(text_dim=6, bev_dim=4)
    bev = torch.randn(1, 4, 5, 5)
    masks = torch.zeros(3, 5, 5, dtype=torch.bool)
    masks[0, 0, 0] = masks[2, 3, 3] = True
    emb, ids = torch.randn(3, 6), torch.tensor([0, 1, 2])
    out = alp(bev, masks, torch.zeros(3, dtype=torch.long), emb, ids)
    ref = alp(bev, masks[[0, 2]], torch.zeros(2, dtype=torch.long), emb[[0, 2]], ids[[0, 2]])
    assert out["alp_empty"].item() == 1 and out["alp_n"].item() == 2
    assert torch.allclose(out["loss_alp"], ref["loss_alp"])


def test_slp_aligns_ego_features_with_adapted_prompts_and_accepts_vad_shaped_queries():
    slp = SLPLoss(text_dim=10, query_dim=6)
    emb = torch.randn(8, 10)
    with torch.no_grad():
        target = slp.F_ego(emb)  # features that already match the adapter's output
    aligned = slp(target[:, None, :], emb, torch.arange(8))  # (B, 1, C) like VAD's ego query
    shuffled = slp(target.roll(1, 0), emb, torch.arange(8))
    assert aligned["loss_slp"] < shuffled["loss_slp"]
    assert aligned["slp_acc"].item() == 1.0
    assert set(aligned) == {"loss_slp", "slp_scale", "slp_acc", "slp_n"}


def test_a_short_optimisation_aligns_a_tiny_bev_encoder_with_the_texts():
    # K kinds of agents, each painted into the input map as a one-hot class code inside its box;
    # a 1x1-conv "BEV encoder" must learn features that match F_bev(text embedding of the kind).
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    grid = BEVGrid(x_range=(-8, 8), y_range=(-8, 8), bev_h=16, bev_w=16)
    K, D, C, B, per = 6, 16, 8, 4, 5
    text = torch.randn(K, D)
    encoder = torch.nn.Conv2d(K, C, 1)
    alp = ALPLoss(text_dim=D, bev_dim=C, hidden=32)
    opt = torch.optim.Adam(list(encoder.parameters()) + list(alp.parameters()), lr=1e-2)

    def batch():
        boxes = np.c_[rng.uniform(-6, 6, (B * per, 2)), np.full((B * per, 2), 2.5), rng.uniform(-3, 3, B * per)]
        kinds = torch.as_tensor(rng.integers(0, K, B * per))
        masks = torch.as_tensor(box_masks(boxes, grid))
        bidx = torch.arange(B).repeat_interleave(per)
        x = torch.zeros(B, K, 16, 16)
        for i in range(B * per):  # later boxes overwrite earlier ones where they overlap
            x[bidx[i], :, masks[i]] = F.one_hot(kinds[i], K).float()[:, None]
        return x, masks, bidx, kinds

    losses, accs = [], []
    for _ in range(200):
        x, masks, bidx, kinds = batch()
        out = alp(encoder(x), masks, bidx, text[kinds], kinds)
        opt.zero_grad()
        out["loss_alp"].backward()
        opt.step()
        losses.append(out["loss_alp"].item())
        accs.append(out["alp_acc"].item())
    first, last = np.mean(losses[:10]), np.mean(losses[-20:])
    assert last < 0.3 * first, (first, last)
    assert accs[0] < 0.5 and np.mean(accs[-20:]) > 0.9, (accs[:5], accs[-20:])
