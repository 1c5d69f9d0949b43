"""The VLP losses (training only): ALP (agent-centric) and SLP (ego-car-centric).

Both are small modules, tensors in and a dict out, usable in any codebase (see
docs/integration.md). Each holds its trainable adapter MLP (frozen-LM embedding -> the driving
model's feature width) and a learnable logit scale; the driving model itself is untouched, so
at inference nothing of this exists: drop the modules (and their `alp.` / `slp.` checkpoint
keys) and parameters and FLOPs equal the baseline's.

Shared loss (`contrastive_loss`): L2-normalise both sides, `logits = scale * a @ b.T`,
symmetric cross-entropy against the identity. Pairs `j != i` whose texts are identical
(`ids[j] == ids[i]`, e.g. the text bank's row, which is per distinct text) are removed from the
negatives (logit -inf): two parked cars with the same prompt are not pushed apart.

Extra negatives (memory-bank style): `neg_b (K, C)` with their ids `neg_ids (K,)`, e.g. K texts of
the text bank not in the batch, adapted like the positives. They add K columns to the
feature -> text direction only (`(N, N + K)` logits; the text -> feature direction has no extra
features to rank), so with a batch of 4 SLP is no longer capped at log 4. A negative whose id
equals row i's positive is masked for that row (logit -inf): a positive is never a negative.

Small batches: with N = 1 and no extra negatives the loss is exactly 0 (one class); with N = 0 (no agents) the loss is
a 0 that still depends on the inputs and the module's parameters, so `loss.backward()` works
and DDP sees every parameter used. Accuracy is NaN for N = 0.

Returned dicts (every tensor but the loss is detached, for logging):
- ALPLoss:  {"loss_alp", "alp_scale", "alp_acc", "alp_n", "alp_empty"} (+ "alp_negatives": K when given)
- SLPLoss:  {"loss_slp", "slp_scale", "slp_acc", "slp_n"} (+ "slp_negatives": K when given)
Keys starting with "loss" are the ones to sum (mmdet's `_parse_losses` does exactly that).

Data parallel (`gather=True`, open_clip's `ClipLoss` with `gather_with_grad`): when
`torch.distributed` is initialised with more than one rank, each forward all-gathers the pairs of
every rank (`vlp.core.dist.gather_cat`, per-rank counts may differ) and every rank computes the loss
over the global batch: ALP pools each agent on its own rank, then gathers the pooled features,
the adapted texts and the text ids (a batch index never crosses ranks, so the BEV maps and masks
stay where they are); SLP gathers the ego features, the adapted texts and the ids; the extra
negatives are gathered too. Gradients flow back to each rank's own inputs; with DDP's averaging
the result equals one process over the concatenated batch. Without a process group (or with one
rank) `gather` is a no-op. The stats (`alp_n`, `alp_empty`, ...) are then global counts.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from vlp.core.dist import gather_cat, gather_sizes, world_size


def _similarity_logits(a: torch.Tensor, b: torch.Tensor, logit_scale, ids) -> torch.Tensor:
    a = F.normalize(a.float(), dim=-1)  # (N, C)
    b = F.normalize(b.float(), dim=-1)  # (N, C)
    logits = logit_scale * a @ b.T  # (N, N)
    if ids is not None:
        ids = torch.as_tensor(ids, device=logits.device)
        if ids.shape != (len(a),):
            raise ValueError(f"ids must have shape ({len(a)},), got {tuple(ids.shape)}")
        same = ids[:, None] == ids[None, :]  # (N, N)
        same.fill_diagonal_(False)
        logits = logits.masked_fill(same, float("-inf"))
    return logits


def _zero_with_graph(*tensors) -> torch.Tensor:
    """A scalar 0 that depends on every tensor given (so backward reaches their graphs)."""
    out = None
    for t in tensors:
        if isinstance(t, torch.Tensor) and t.is_floating_point():
            term = t.sum() * 0.0
            out = term if out is None else out + term
    return out if out is not None else torch.zeros(())


def negative_logits(a: torch.Tensor, neg_b: torch.Tensor, logit_scale, ids, neg_ids) -> torch.Tensor:
    """`(N, K)` logits of features `a (N, C)` against extra negatives `neg_b (K, C)`; entries whose
    `neg_ids[k] == ids[i]` (the row's own positive text) are -inf."""
    a = F.normalize(a.float(), dim=-1)  # (N, C)
    nb = F.normalize(neg_b.float(), dim=-1)  # (K, C)
    logits = logit_scale * a @ nb.T  # (N, K)
    if neg_ids is not None:
        if ids is None:
            raise ValueError("neg_ids need the positives' ids")
        ids = torch.as_tensor(ids, device=logits.device)
        neg_ids = torch.as_tensor(neg_ids, device=logits.device)
        if neg_ids.shape != (len(neg_b),):
            raise ValueError(f"neg_ids must have shape ({len(neg_b)},), got {tuple(neg_ids.shape)}")
        logits = logits.masked_fill(ids[:, None] == neg_ids[None, :], float("-inf"))  # (N, K)
    return logits


def contrastive_logits(a, b, logit_scale, ids=None, neg_b=None, neg_ids=None) -> torch.Tensor:
    """The feature -> text logits `(N, N + K)`: in-batch texts first (column i is row i's positive),
    then the K extra negatives (K = 0 without `neg_b`)."""
    logits = _similarity_logits(a, b, logit_scale, ids)  # (N, N)
    if neg_b is None:
        return logits
    if neg_b.dim() != 2 or neg_b.shape[1] != a.shape[1]:
        raise ValueError(f"neg_b must be (K, {a.shape[1]}), got {tuple(neg_b.shape)}")
    return torch.cat([logits, negative_logits(a, neg_b, logit_scale, ids, neg_ids)], dim=1)  # (N, N + K)


def contrastive_stats(a: torch.Tensor, b: torch.Tensor, logit_scale, ids=None, neg_b=None,
                      neg_ids=None) -> tuple[torch.Tensor, torch.Tensor]:
    """`(loss, acc)`: the symmetric loss and the detached top-1 matching accuracy (both directions)."""
    if a.shape != b.shape or a.dim() != 2:
        raise ValueError(f"a and b must both be (N, C), got {tuple(a.shape)} and {tuple(b.shape)}")
    n = len(a)
    if n == 0:
        extra = () if neg_b is None else (neg_b,)
        return _zero_with_graph(a, b, logit_scale, *extra), torch.tensor(float("nan"), device=a.device)
    logits = contrastive_logits(a, b, logit_scale, ids, neg_b, neg_ids)  # (N, N + K)
    target = torch.arange(n, device=logits.device)
    loss = (F.cross_entropy(logits, target) + F.cross_entropy(logits[:, :n].T, target)) / 2
    with torch.no_grad():
        acc = ((logits.argmax(1) == target).float().mean() + (logits[:, :n].argmax(0) == target).float().mean()) / 2
    return loss, acc


def contrastive_loss(a: torch.Tensor, b: torch.Tensor, logit_scale, ids=None) -> torch.Tensor:
    """Symmetric InfoNCE over `N` pairs `(a_i, b_i)`; `a, b (N, C)`, `ids (N,)` or None -> scalar.

    `logit_scale` is the multiplier itself (not its log). Entries `j != i` with
    `ids[j] == ids[i]` are masked out of the negatives (set to -inf).
    """
    return contrastive_stats(a, b, logit_scale, ids)[0]


def masked_mean_pool(bev: torch.Tensor, masks, batch_idx) -> tuple[torch.Tensor, torch.Tensor]:
    """Average the BEV features over each agent's mask.

    bev `(B, C, H, W)`, masks `(N, H, W)` bool (numpy or torch), batch_idx `(N,)` int: agent `i`
    pools `bev[batch_idx[i]]` over `masks[i]`. Returns `(pooled (N, C), counts (N,))`; an agent
    with an empty mask pools to 0 (count 0). Sparse: gathers only the masked cells, so the cost is
    O(cells in masks x C), not O(N x H x W x C).
    """
    B, C, H, W = bev.shape
    masks = torch.as_tensor(masks, device=bev.device)
    batch_idx = torch.as_tensor(batch_idx, device=bev.device, dtype=torch.long)
    if masks.dim() != 3 or masks.shape[1:] != (H, W):
        raise ValueError(f"masks must be (N, {H}, {W}) to match bev {tuple(bev.shape)}, got {tuple(masks.shape)}")
    if batch_idx.shape != (len(masks),):
        raise ValueError(f"batch_idx must be ({len(masks)},), got {tuple(batch_idx.shape)}")
    if len(batch_idx) and (batch_idx.min() < 0 or batch_idx.max() >= B):
        raise ValueError(f"batch_idx out of range for a batch of {B}")
    n, h, w = masks.bool().nonzero(as_tuple=True)  # (nnz,) each
    feats = bev[batch_idx[n], :, h, w].float()  # (nnz, C) summed in float32 (bev may be bf16 under autocast)
    pooled = torch.zeros(len(masks), C, dtype=torch.float32, device=bev.device).index_add(0, n, feats)  # (N, C)
    counts = torch.bincount(n, minlength=len(masks))  # (N,)
    return pooled / counts.clamp(min=1).float()[:, None], counts


class Adapter(nn.Module):
    """The MLP adapter (`F_bev` / `F_ego`): frozen-LM embedding `(N, D)` -> feature width `(N, C)`."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or max(in_dim, out_dim)
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.to(self.net[0].weight.dtype))


class _ScaledContrast(nn.Module):
    def __init__(self, init_scale: float, max_scale: float, gather: bool = False):
        super().__init__()
        if not 0 < init_scale <= max_scale:
            raise ValueError(f"need 0 < init_scale <= max_scale, got {init_scale}, {max_scale}")
        self.max_scale = float(max_scale)
        self.gather = bool(gather)
        self.log_scale = nn.Parameter(torch.tensor(math.log(init_scale)))  # CLIP: log(1/0.07)

    def scale(self) -> torch.Tensor:
        """The logit multiplier, `exp(log_scale)` clamped at `max_scale` (no gradient past the clamp)."""
        return self.log_scale.clamp(max=math.log(self.max_scale)).exp()

    def gathering(self, gather: bool | None) -> bool:
        """Whether this forward all-gathers: the call's `gather` (else the module's) and > 1 rank."""
        return (self.gather if gather is None else bool(gather)) and world_size() > 1


def _gather_pairs(device, feat, text, ids, neg, neg_ids, *extra_counts):
    """All ranks' `(feat (n_r, C), text (n_r, C), ids (n_r,) | None, neg (k_r, C) | None, neg_ids | None)`
    concatenated in rank order, and the global sums of `extra_counts`."""
    counts = gather_sizes(len(feat), 0 if neg is None else len(neg), *extra_counts, device=device)  # (world, 2 + e)
    n_sizes, k_sizes = [c[0] for c in counts], [c[1] for c in counts]
    feat, text = gather_cat(feat, n_sizes), gather_cat(text, n_sizes)
    ids = None if ids is None else gather_cat(torch.as_tensor(ids, device=device), n_sizes)
    if neg is not None:
        neg = gather_cat(neg, k_sizes)
        neg_ids = None if neg_ids is None else gather_cat(torch.as_tensor(neg_ids, device=device), k_sizes)
    totals = [sum(c[2 + i] for c in counts) for i in range(len(extra_counts))]
    return feat, text, ids, neg, neg_ids, totals


class ALPLoss(_ScaledContrast):
    """Agent-centric alignment: pooled BEV features of GT footprints vs adapted prompt embeddings.

    Args:
        text_dim: the LM's embedding width D (the bank's `.dim`).
        bev_dim: the BEV map's channels C.
        hidden: the adapter's hidden width (default max(D, C)).
        init_scale: initial logit scale (CLIP's 1/0.07).
        max_scale: the logit scale is clamped at this (CLIP's 100).
        gather: all-gather the pairs over data-parallel ranks (see the module doc; a no-op
            without torch.distributed).
    """

    def __init__(self, text_dim: int, bev_dim: int, hidden: int | None = None, init_scale: float = 1 / 0.07,
                 max_scale: float = 100.0, gather: bool = False):
        super().__init__(init_scale, max_scale, gather)
        self.F_bev = Adapter(text_dim, bev_dim, hidden)

    def forward(self, bev, masks, batch_idx, text_emb, text_ids=None, neg_emb=None, neg_ids=None,
                gather: bool | None = None) -> dict:
        """bev `(B, C, H, W)`, masks `(N, H, W)` bool, batch_idx `(N,)` (into this rank's bev),
        text_emb `(N, D)`, text_ids `(N,)`; optional extra negatives: neg_emb `(K, D)` text
        embeddings, neg_ids `(K,)` their ids; `gather` overrides the module's switch for this call.

        Agents with an empty mask are left out of the loss and counted in `alp_empty`.
        """
        a_bev, counts = masked_mean_pool(bev, masks, batch_idx)  # (N, C), (N,)
        if len(text_emb) != len(a_bev):
            raise ValueError(f"text_emb has {len(text_emb)} rows for {len(a_bev)} agents")
        text_emb = torch.as_tensor(text_emb, device=bev.device)
        keep = counts > 0  # (N,)
        n_empty = int((~keep).sum())
        if n_empty:
            a_bev, text_emb = a_bev[keep], text_emb[keep]
            text_ids = None if text_ids is None else torch.as_tensor(text_ids, device=bev.device)[keep]
        a_exp = self.F_bev(text_emb)  # (N', C)
        neg_exp = None if neg_emb is None else self.F_bev(torch.as_tensor(neg_emb, device=bev.device))  # (K, C)
        if self.gathering(gather):  # -> the global batch: (sum N', C) etc.
            a_bev, a_exp, text_ids, neg_exp, neg_ids, (n_empty,) = _gather_pairs(
                bev.device, a_bev, a_exp, text_ids, neg_exp, neg_ids, n_empty)
        scale = self.scale()
        loss, acc = contrastive_stats(a_bev, a_exp, scale, text_ids, neg_exp, neg_ids)
        if len(a_bev) == 0:
            loss = loss + _zero_with_graph(bev, a_exp, scale)
        out = {"loss_alp": loss, "alp_scale": scale.detach(), "alp_acc": acc, "alp_n": torch.tensor(len(a_bev), device=bev.device), "alp_empty": torch.tensor(n_empty, device=bev.device)}
        if neg_exp is not None:
            out["alp_negatives"] = torch.tensor(len(neg_exp), device=bev.device)
        return out


class SLPLoss(_ScaledContrast):
    """Ego-car-centric alignment: the planner's ego query feature vs the adapted SLP prompt embedding.

    Args:
        text_dim: the LM's embedding width D.
        query_dim: the ego feature's width C.
        hidden, init_scale, max_scale, gather: as `ALPLoss`.
    """

    def __init__(self, text_dim: int, query_dim: int, hidden: int | None = None, init_scale: float = 1 / 0.07,
                 max_scale: float = 100.0, gather: bool = False):
        super().__init__(init_scale, max_scale, gather)
        self.F_ego = Adapter(text_dim, query_dim, hidden)

    def forward(self, ego_feat, text_emb, text_ids=None, neg_emb=None, neg_ids=None, gather: bool | None = None) -> dict:
        """ego_feat `(B, C)` (or VAD's `(B, 1, C)`), text_emb `(B, D)`, text_ids `(B,)`; optional
        neg_emb `(K, D)`, neg_ids `(K,)`; `gather` overrides the module's switch -> dict."""
        if ego_feat.dim() == 3 and ego_feat.shape[1] == 1:  # VAD-style (B, 1, C)
            ego_feat = ego_feat[:, 0]
        text_emb = torch.as_tensor(text_emb, device=ego_feat.device)
        if len(text_emb) != len(ego_feat):
            raise ValueError(f"text_emb has {len(text_emb)} rows for a batch of {len(ego_feat)}")
        e_exp = self.F_ego(text_emb)  # (B, C)
        neg_exp = None if neg_emb is None else self.F_ego(torch.as_tensor(neg_emb, device=ego_feat.device))  # (K, C)
        if self.gathering(gather):  # -> the global batch: (sum B, C) etc.
            ego_feat, e_exp, text_ids, neg_exp, neg_ids, _ = _gather_pairs(ego_feat.device, ego_feat, e_exp, text_ids, neg_exp, neg_ids)
        scale = self.scale()
        loss, acc = contrastive_stats(ego_feat, e_exp, scale, text_ids, neg_exp, neg_ids)
        if len(ego_feat) == 0:
            loss = loss + _zero_with_graph(e_exp, scale)
        out = {"loss_slp": loss, "slp_scale": scale.detach(), "slp_acc": acc, "slp_n": torch.tensor(len(ego_feat), device=ego_feat.device)}
        if neg_exp is not None:
            out["slp_negatives"] = torch.tensor(len(neg_exp), device=ego_feat.device)
        return out
