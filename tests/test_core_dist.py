"""The VLP losses gather over data-parallel ranks themselves (open_clip's `gather_with_grad`).

Two gloo processes on CPU, unequal per-rank batches and agent counts, an empty mask, a text id
shared across ranks and extra negatives: every rank's loss equals one process's loss over the
concatenated batch, and so do the gradients once averaged over the ranks as DDP does.
"""
import os

import pytest
import torch
import torch.multiprocessing as mp

from vlp.core.losses import ALPLoss, SLPLoss

D, C, H, W = 8, 6, 5, 4
BATCH = (2, 3)  # samples on rank 0, rank 1
AGENTS = (4, 7)  # agents on rank 0, rank 1


def make_data():
    """Per-rank inputs, reproducible in every process."""
    g = torch.Generator().manual_seed(0)
    ranks = []
    for r, (b, n) in enumerate(zip(BATCH, AGENTS)):
        masks = torch.rand(n, H, W, generator=g) < 0.4
        masks[:, 0, 0] = True
        if r == 1:
            masks[2] = False  # an empty footprint: left out, counted in alp_empty
        ranks.append({
            "bev": torch.randn(b, C, H, W, generator=g), "masks": masks,
            "bidx": torch.randint(0, b, (n,), generator=g), "text_a": torch.randn(n, D, generator=g),
            "ids_a": torch.arange(n) + 10 * r, "ego": torch.randn(b, C, generator=g), "text_s": torch.randn(b, D, generator=g),
            "ids_s": torch.arange(b) + 10 * r, "neg": torch.randn(r + 2, D, generator=g), "neg_ids": torch.arange(r + 2) + 100 + 10 * r,
        })
    ranks[1]["ids_a"][0] = ranks[0]["ids_a"][1]  # the same text on both ranks: not a negative of itself
    ranks[1]["text_a"][0] = ranks[0]["text_a"][1]
    ranks[1]["neg_ids"][0] = ranks[0]["ids_s"][0]  # a negative equal to a positive of the other rank: masked
    return ranks


def modules():
    torch.manual_seed(1)
    return ALPLoss(D, C, gather=True), SLPLoss(D, C, gather=True)


def run_losses(alp, slp, d, offset=0):
    bev = d["bev"].clone().requires_grad_()
    ego = d["ego"].clone().requires_grad_()
    la = alp(bev, d["masks"], d["bidx"] + offset, d["text_a"], d["ids_a"], d["neg"], d["neg_ids"])
    ls = slp(ego, d["text_s"], d["ids_s"], d["neg"], d["neg_ids"])
    (la["loss_alp"] + ls["loss_slp"]).backward()
    return la, ls, bev.grad, ego.grad


def reference():
    """One process over the concatenated batch."""
    ranks = make_data()
    cat = {k: torch.cat([r[k] for r in ranks]) for k in ranks[0]}
    cat["bidx"] = torch.cat([ranks[0]["bidx"], ranks[1]["bidx"] + BATCH[0]])
    alp, slp = modules()
    la, ls, g_bev, g_ego = run_losses(alp, slp, cat)
    return la, ls, g_bev, g_ego, alp, slp


def worker(rank, world, init_file, out_dir):
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        alp, slp = modules()
        la, ls, g_bev, g_ego = run_losses(alp, slp, make_data()[rank])
        grads = {}
        for name, p in [*alp.named_parameters(prefix="alp"), *slp.named_parameters(prefix="slp")]:
            dist.all_reduce(p.grad)  # what DDP does ...
            grads[name] = p.grad / world  # ... averaged
        torch.save({"la": la, "ls": ls, "g_bev": g_bev, "g_ego": g_ego, "grads": grads}, os.path.join(out_dir, f"rank{rank}.pt"))
        dist.barrier()  # no rank tears gloo down while the other still talks to it (SIGABRT under load)
    finally:
        dist.destroy_process_group()
    # The results are on disk: skip the interpreter's teardown, where gloo's threads can still abort
    # the process under load ("terminate called without an active exception", SIGABRT)
    os._exit(0)


def test_two_gloo_ranks_give_the_single_process_loss_and_gradients(tmp_path):
    mp.spawn(worker, args=(2, str(tmp_path / "rdzv"), str(tmp_path)), nprocs=2, join=True)
    la, ls, g_bev, g_ego, alp, slp = reference()
    ref_grads = {n: p.grad for n, p in [*alp.named_parameters(prefix="alp"), *slp.named_parameters(prefix="slp")]}
    starts = (0, BATCH[0])
    for rank in range(2):
        got = torch.load(tmp_path / f"rank{rank}.pt")
        for key in ("loss_alp", "alp_acc", "alp_n", "alp_empty", "alp_negatives"):
            assert got["la"][key].item() == pytest.approx(la[key].item(), rel=1e-5, abs=1e-6), key
        for key in ("loss_slp", "slp_acc", "slp_n", "slp_negatives"):
            assert got["ls"][key].item() == pytest.approx(ls[key].item(), rel=1e-5, abs=1e-6), key
        assert got["la"]["alp_n"].item() == sum(AGENTS) - 1 and got["la"]["alp_empty"].item() == 1
        assert got["ls"]["slp_n"].item() == sum(BATCH) and got["ls"]["slp_negatives"].item() == 2 + 3
        sl = slice(starts[rank], starts[rank] + BATCH[rank])
        # every rank computes the global loss: its own inputs get world x the gradient, DDP's average undoes it
        torch.testing.assert_close(got["g_bev"] / 2, g_bev[sl], rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(got["g_ego"] / 2, g_ego[sl], rtol=1e-4, atol=1e-6)
        for name, g in ref_grads.items():
            torch.testing.assert_close(got["grads"][name], g, rtol=1e-4, atol=1e-6, msg=name)
    assert g_bev.abs().sum() > 0 and ref_grads["alp.log_scale"].abs() > 0


def test_without_a_process_group_gather_is_a_no_op():
    d = make_data()[1]
    alp, slp = modules()
    on = run_losses(alp, slp, d)
    alp.gather = slp.gather = False
    off = run_losses(alp, slp, d)
    assert on[0]["loss_alp"].item() == off[0]["loss_alp"].item() and on[1]["loss_slp"].item() == off[1]["loss_slp"].item()
    assert on[0]["alp_n"].item() == AGENTS[1] - 1


def test_gather_per_call_overrides_the_module_switch():
    alp = ALPLoss(D, C)
    assert alp.gather is False and alp.gathering(True) is False  # one process: nothing to gather
    assert ALPLoss(D, C, gather=True).gather is True
