"""All-gather for the VLP losses across data-parallel ranks (torch only).

`gather_cat(x)` concatenates every rank's `x (n_r, ...)` in rank order; the first dims may differ
between ranks (agents per sample vary). Floating tensors that require grad go through
`torch.distributed.nn.functional.all_gather`, whose backward sums each slice's gradient over the
ranks and hands it to its owner (open_clip's `gather_with_grad`). Without an initialised process
group, or with one rank, it returns `x` itself.

Gradient bookkeeping (as open_clip's `ClipLoss(gather_with_grad=True)`): every rank computes the
loss over the global batch, so the gradient that reaches a rank's own inputs is `world_size` x the
global loss's, and DDP's average over the ranks brings the parameter gradients back to exactly
those of one process over the concatenated batch (tests/test_core_dist.py checks both).
"""
from __future__ import annotations

import torch


def world_size() -> int:
    """Ranks in the default process group (1 when torch.distributed is not initialised)."""
    import torch.distributed as dist

    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def gather_sizes(*counts: int, device=None) -> list[list[int]]:
    """Every rank's `counts`, in rank order: `[[c0, c1, ...] of rank 0, ...]` (one collective that
    every rank must call; no communication with one rank)."""
    import torch.distributed as dist

    if world_size() == 1:
        return [[int(c) for c in counts]]
    t = torch.tensor([[int(c) for c in counts]], device=device)  # (1, k)
    parts = [torch.zeros_like(t) for _ in range(world_size())]
    dist.all_gather(parts, t)
    return torch.cat(parts).tolist()  # (world, k)


def gather_cat(x: torch.Tensor, sizes: list[int] | None = None) -> torch.Tensor:
    """Concatenate `x (n_r, ...)` over ranks, with gradients flowing back to each rank's slice.

    `sizes`: every rank's `n_r` when already known (saves one collective); else gathered here.
    A collective: every rank must call it, in the same order, with the same trailing shape/dtype.
    """
    import torch.distributed as dist

    world = world_size()
    if world == 1:
        return x
    sizes = [r[0] for r in gather_sizes(x.shape[0], device=x.device)] if sizes is None else sizes
    pad = max(sizes) - x.shape[0]
    xp = torch.cat([x, x.new_zeros((pad, *x.shape[1:]))]) if pad else x  # all_gather needs equal shapes
    if x.requires_grad:
        from torch.distributed.nn.functional import all_gather

        parts = all_gather(xp)
    else:
        parts = [torch.zeros_like(xp) for _ in range(world)]
        dist.all_gather(parts, xp.contiguous())
    return torch.cat([p[:s] for p, s in zip(parts, sizes)])
