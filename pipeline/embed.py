"""The encoder: texts -> pooled, normalised vectors with a frozen LM, fast.

What makes it fast (see `bench/bench_embed.py`):
- dedup: identical texts are tokenised and run once;
- length buckets with dynamic padding: texts are sorted by token count and batched
  under a padded-token budget, each batch padded only to its own longest text
  (CLIP prompts are ~20-50 tokens, not 77; with the causal mask and EOT pooling,
  padding past the EOT cannot change the result, and for GPT-2 / BERT it is masked);
- bf16 (`--dtype bf16`) where the device has fast bf16 matmuls (AMX / AVX512-BF16 CPUs,
  CUDA); pooling and normalisation are done in float32.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EncodeConfig:
    batch_tokens: int = 2048  # padded tokens per batch (rows x longest row); on CPU ~2k keeps activations in cache (2048: ~1.5-2x faster than 8192 for a CLIP-RN101 tower)
    max_batch: int = 256  # texts per batch at most


@dataclass
class Tokenized:
    ids: list  # list[list[int]] incl. start/end tokens, truncated to the LM's context
    n_tokens: np.ndarray  # (N,) int32, tokens before truncation (incl. start/end)
    truncated: np.ndarray  # (N,) bool


def tokenize(lm, texts: list[str]) -> Tokenized:
    ids, n, tr = lm.tokenizer.encode_batch(list(texts), max_length=lm.spec.max_length)
    return Tokenized(ids=ids, n_tokens=np.asarray(n, dtype=np.int32), truncated=np.asarray(tr, dtype=bool))


def make_batches(lengths: np.ndarray, cfg: EncodeConfig) -> list[np.ndarray]:
    """Index batches of similar length: sort by length (longest first), fill up to the token budget."""
    order = np.argsort(-lengths, kind="stable")
    batches, cur, cur_max = [], [], 0
    for i in order:
        L = int(lengths[i])
        new_max = max(cur_max, L)
        if cur and (new_max * (len(cur) + 1) > cfg.batch_tokens or len(cur) >= cfg.max_batch):
            batches.append(np.asarray(cur))
            cur, new_max = [], L
        cur.append(i)
        cur_max = new_max
    if cur:
        batches.append(np.asarray(cur))
    return batches


def forward_pooled(lm, input_ids, attention_mask, lengths):
    """One padded batch -> pooled vectors (B, D) float32, normalised if the spec says so.

    input_ids (B, T) int64, attention_mask (B, T) int64 (1 = real token), lengths (B,) int64.
    """
    import torch

    spec = lm.spec
    if spec.pooling == "eot":
        # CLIP: causal, pooled at the first <|endoftext|> then projected; padding after it is never seen.
        out = lm.model(input_ids=input_ids).text_embeds  # (B, P)
    elif spec.pooling == "last":
        h = lm.model(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state  # (B, T, C)
        out = h[torch.arange(h.shape[0], device=h.device), lengths - 1]  # (B, C) last non-pad token
    elif spec.pooling == "mean":
        h = lm.model(input_ids=input_ids, attention_mask=attention_mask).last_hidden_state  # (B, T, C)
        m = attention_mask.unsqueeze(-1).to(torch.float32)  # (B, T, 1)
        out = (h.float() * m).sum(1) / m.sum(1).clamp_min(1e-9)  # (B, C)
    else:
        raise ValueError(f"unknown pooling {spec.pooling!r}")
    out = out.float()  # (B, D)
    if spec.normalize:
        out = torch.nn.functional.normalize(out, dim=-1)  # (B, D) unit length
    return out


def encode_tokenized(lm, tok: Tokenized, cfg: EncodeConfig | None = None, progress=None) -> np.ndarray:
    """Embeddings (N, D) float32 of pre-tokenised texts, in input order."""
    import torch

    cfg = cfg or EncodeConfig()
    lengths = np.fromiter((len(x) for x in tok.ids), dtype=np.int64, count=len(tok.ids))
    out = np.empty((len(tok.ids), lm.spec.dim), dtype=np.float32)
    pad = lm.tokenizer.pad_id
    with torch.inference_mode():
        for idx in make_batches(lengths, cfg):
            T = int(lengths[idx].max())
            ids = np.full((len(idx), T), pad, dtype=np.int64)  # (B, T)
            mask = np.zeros((len(idx), T), dtype=np.int64)  # (B, T)
            for r, i in enumerate(idx):
                seq = tok.ids[i]
                ids[r, : len(seq)] = seq
                mask[r, : len(seq)] = 1
            emb = forward_pooled(
                lm,
                torch.from_numpy(ids).to(lm.device),
                torch.from_numpy(mask).to(lm.device),
                torch.from_numpy(lengths[idx]).to(lm.device),
            )  # (B, D)
            out[idx] = emb.cpu().numpy()
            if progress is not None:
                progress.update(len(idx))
    return out


def encode_texts(lm, texts: list[str], cfg: EncodeConfig | None = None, progress=None):
    """Texts -> (embeddings (N, D) float32, n_tokens (N,) int32, truncated (N,) bool); duplicates run once."""
    uniq, inverse = np.unique(np.asarray(texts, dtype=object), return_inverse=True)
    tok = tokenize(lm, list(uniq))
    emb = encode_tokenized(lm, tok, cfg, progress)
    return emb[inverse], tok.n_tokens[inverse], tok.truncated[inverse]


def flops_per_text(spec, n_tokens: int) -> float:
    """Forward FLOPs of one text of `n_tokens` tokens (2 per multiply-add): the transformer blocks
    (q/k/v/out + MLP projections and the T x T attention products) plus the output projection."""
    W, T = spec.width, n_tokens
    per_layer = 2 * T * (4 * W * W + 2 * spec.mlp_ratio * W * W) + 2 * 2 * T * T * W
    return spec.layers * per_layer + 2 * W * (spec.proj or 0)
