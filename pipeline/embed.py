"""Embedding: the Python API of `cli.py embed` (`embed_prompts`) and the encoder under it.

    from pipeline.embed import embed_prompts
    s = embed_prompts("WORK", "minilm")                    # bundled weights, offline
    s = embed_prompts("WORK", "clip-rn101", weights="RN101.pt", device="cuda", dtype="bf16")
    s = embed_prompts("WORK", "random", dim=384)           # a control (pipeline/controls.py)
    print(s.embedded, s.seconds, s.manifest)

`embed_prompts` is what the command runs (the command only parses options and prints the
summary): the same files, the same refusals, resume, `repair` / `rebuild`, and the shard of a
torchrun / SLURM launch taken from the environment (`pipeline/cache.py: launcher_shard`).

The encoder (texts -> pooled, normalised vectors with a frozen LM), fast:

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

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.log import get_logger, progress as progress_bar
from vlp.core.resources import check_device, check_fits
from pipeline import cache as C
from pipeline.lm_loading import DTYPES, load_lm, resolve_weights, tokenizer_info
from pipeline.lm_registry import DEFAULT_LM, get_spec, is_control
from pipeline.controls import embed_control, resolve
from vlp.core.fileio import read_parquet
from vlp.core.manifest import verify_listed_file

log = get_logger(__name__)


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


# ----------------------------------------------------------------------------- the embedding run


@dataclass(frozen=True)
class EmbedSummary:
    """What one `embed_prompts` run did (counts are distinct prompt texts, i.e. cache rows)."""

    lm: str  # the LM (or control) id
    cache: Path  # WORK/embeddings/<lm>/
    manifest: Path  # its manifest.json (the commit marker)
    weights: str  # where the weights came from (a path, package:<...>, or what a control's vectors are)
    shard: tuple[int, int]  # (I, N): this run embedded the texts of shard I of N
    texts: int  # distinct texts in WORK/prompts/prompts.parquet
    pending: int  # of them, not yet committed and in this shard (after `limit`) when the run began
    embedded: int  # rows this run committed
    truncated: int  # of them, texts longer than the LM's context (column `truncated`)
    committed: int  # distinct prompt texts committed in the cache after the run (every shard's)
    shard_texts: int  # distinct texts of this shard (= texts when N = 1)
    shard_committed: int  # of them, committed after the run
    seconds: float  # wall time of the run

    @property
    def up_to_date(self) -> bool:
        """Nothing was left to embed (for this shard)."""
        return self.pending == 0

    def counts(self) -> str:
        """What is committed, the shard's own share apart from the whole cache's."""
        whole = f"{self.committed} of {self.texts} distinct prompt texts committed"
        i, n = self.shard
        if n == 1:
            return whole
        return f"shard {i}/{n}: {self.shard_committed} of its {self.shard_texts} texts committed; whole cache: {whole}"


def read_prompt_texts(work: Path) -> dict[str, str]:
    """Distinct texts of WORK/prompts/prompts.parquet: {text_hash: text}, hashes checked (and the
    file's sha256 against WORK/prompts/manifest.json, page CRCs at the read)."""
    path = Path(work) / "prompts" / "prompts.parquet"
    make = f"python cli.py build-prompts --dataroot DATAROOT --work {work}"
    if not path.is_file():
        raise VLPError(f"no prompts table {path}; run `{make}` first")
    verify_listed_file(path, "prompts", f"rebuild it with `{make}`", "prompts table")
    try:
        t = read_parquet(path, columns=["key", "text", "text_hash"], fix=f"rebuild it with `{make}`")
    except VLPError:
        raise
    except Exception as e:  # noqa: BLE001
        raise VLPError(f"{path}: cannot read columns key, text, text_hash ({type(e).__name__}: {e})") from None
    if t.num_rows == 0:
        raise VLPError(f"prompts table {path} is empty: nothing to embed (check the build-prompts split/options)")
    keys, texts, hashes = (t.column(c).to_pylist() for c in ("key", "text", "text_hash"))
    out: dict[str, str] = {}
    for k, x, h in zip(keys, texts, hashes):
        if x is None or h is None:
            raise VLPError(f"{path}: prompt {k!r} has a null text or text_hash")
        if h not in out:
            if hashlib.sha256(x.encode("utf-8")).hexdigest() != h:
                raise VLPError(f"{path}: prompt {k!r}: text_hash is not sha256 of its text")
            out[h] = x
    return out


def resolve_shard(shard: str | tuple[int, int] | None, env=None) -> tuple[int, int]:
    """This run's `(I, N)`: `shard` ("I/N" or a tuple), else the launcher's (torchrun RANK/WORLD_SIZE,
    SLURM array or srun task ids), else (0, 1). Both at once is refused."""
    given = None if shard is None or shard == "" else shard if isinstance(shard, tuple) else C.parse_shard(shard)
    if isinstance(given, tuple) and not (len(given) == 2 and 0 <= given[0] < given[1]):
        raise VLPError(f"shard {given!r}: expected (I, N) with 0 <= I < N, e.g. (0, 4)")
    launched = C.launcher_shard(env)
    if launched is not None:
        if given:
            shown = shard if isinstance(shard, str) else f"{given[0]}/{given[1]}"
            raise VLPError(f"--shard {shown} given, but this process was launched as one of many "
                           f"({launched[2]}); drop --shard and the launcher assigns the shards, or run it alone")
        return launched[:2]
    return given or (0, 1)


def embed_prompts(work: str | os.PathLike, lm: str | None = None, *, weights: str | os.PathLike | None = None,
                  device: str = "cpu", dtype: str = "fp32", store: str = "float16", batch_tokens: int | None = None,
                  commit_every: int = 16384, limit: int | None = None, shard: str | tuple[int, int] | None = None,
                  compile: bool = False, repair: bool = False, rebuild: bool = False, dim: int | None = None,
                  seed: int = 0, progress: bool = True) -> EmbedSummary:
    """Embed the distinct prompt texts of WORK not yet in `WORK/embeddings/<lm>/` (`cli.py embed`).

    lm: an LM id of `pipeline/lm_registry.py` (default minilm) or a control (`random`, `shuffled:<lm>`,
    `fields`; `dim` / `seed` apply to them). weights: an HF directory or a CLIP checkpoint file
    (default: $VLP_MODELS_DIR/<lm>/ or the bundled package). dtype: compute dtype fp32 | bf16 | fp16;
    store: stored dtype float16 | float32 (both part of the cache key). batch_tokens: padded tokens per
    forward batch (default 2048 on CPU, 32768 on a GPU). commit_every: rows per committed shard (a kill
    loses at most this much). limit: embed at most this many new texts. shard: "I/N" (default: from a
    torchrun / SLURM launch, else the whole set). repair: drop corrupt shards and redo their texts;
    rebuild: discard the cache first. progress: a bar on a terminal, throttled log lines otherwise
    (`vlp.core.log.progress`). Raises VLPError for bad input or a cache built from other inputs.
    """
    t0 = time.perf_counter()
    spec = get_spec(lm or DEFAULT_LM)
    work = Path(work)
    shard = resolve_shard(shard)
    if commit_every < 1 or (limit is not None and limit < 0):
        raise VLPError("--commit-every must be >= 1 and --limit >= 0")
    texts = read_prompt_texts(work)
    control = None
    if is_control(spec):  # no LM, no weights: pipeline/controls.py

        if weights:
            raise VLPError(f"--weights: --lm {spec.id} is a control and reads no weights")
        control = resolve(spec.id, work, dim=dim, seed=seed)
        spec, winfo, tok = control.spec, control.weights, None
    elif dim is not None:
        raise VLPError(f"--dim applies to --lm random only; {spec.id} has {spec.dim} dims")
    else:
        winfo = resolve_weights(spec, weights)
        tok = tokenizer_info(spec, winfo)
    key = C.CacheKey(lm=spec.id, spec=spec.to_dict(), weights=winfo.to_dict(), dtype=store, compute_dtype=dtype,
                     tokenizer=tok)
    # every check that can fail before anything is deleted (--rebuild, --repair) or allocated
    check_run_options(spec, device, dtype, store, commit_every, len(texts), control=control is not None)
    cache = C.EmbeddingCache(work / "embeddings" / spec.id, key)
    cache.acquire(shard, exclusive=repair or rebuild, log=log.info)
    n_new = n_trunc = 0
    try:
        if rebuild:
            cache.rebuild()
            log.info(f"discarded cache {cache.root}")
        cache.clean_leftovers()
        manifest = cache.read_manifest()
        cache.check_key(manifest)
        v = cache.verify(manifest)
        if v.bad:
            listing = "; ".join(f"{f}: {why} ({n} rows)" for f, why, n in v.bad)
            if not repair:
                raise VLPError(f"cache {cache.root}: {len(v.bad)} bad shard(s): {listing}; run with --repair to re-embed them")
            manifest = cache.drop_shards([f for f, _, _ in v.bad])
            log.info(f"repair: dropped {len(v.bad)} shard(s) ({sum(n for *_, n in v.bad)} rows): {listing}")
        done = cache.committed_hashes(manifest)
        i, n = shard
        pending = sorted(h for h in texts if h not in done and (n == 1 or C.shard_of(h, n) == i))
        if limit is not None:
            pending = pending[:limit]
        if pending:
            scope = f" (shard {i}/{n})" if n > 1 else ""
            log.info(f"{spec.id}: {len(pending)} new of {len(texts)} distinct texts{scope}; weights {winfo.source}")
            if control is not None:
                n_new = embed_control(cache, control, pending, commit_every, progress)
            else:
                n_new, n_trunc = embed_pending(cache, spec, winfo, pending, texts, device=device, dtype=dtype,
                                               batch_tokens=batch_tokens, commit_every=commit_every,
                                               compile=compile, progress=progress)
    finally:
        cache.release()
    if n_trunc:
        log.warning(f"{n_trunc} of {n_new} texts exceed {spec.id}'s context of {spec.max_length} tokens and were "
               "truncated (column `truncated`)")
    if pending:
        done = cache.committed_hashes(cache.read_manifest())
    mine = list(texts) if shard[1] == 1 else [h for h in texts if C.shard_of(h, shard[1]) == shard[0]]
    return EmbedSummary(
        lm=spec.id, cache=cache.root, manifest=cache.manifest_path, weights=winfo.source, shard=shard,
        texts=len(texts), pending=len(pending), embedded=n_new, truncated=n_trunc,
        committed=sum(h in done for h in texts), shard_texts=len(mine), shard_committed=sum(h in done for h in mine),
        seconds=time.perf_counter() - t0,
    )


def check_run_options(spec, device: str, dtype: str, store: str, commit_every: int, n_texts: int,
                      control: bool = False) -> None:
    """What embed_prompts checks before it touches the cache (a `--rebuild` deletes it, a `--repair`
    drops shards): the device exists, the compute dtype runs on it, the store dtype is known, and one
    commit's vectors fit in memory. VLPError naming the option otherwise."""
    check_device(device)
    if dtype not in DTYPES:
        raise VLPError(f"--dtype {dtype!r}: one of {', '.join(DTYPES)}")
    if store not in ("float16", "float32"):
        raise VLPError(f"--store {store!r}: one of float16, float32")
    if dtype == "fp16" and not str(device).startswith("cuda"):
        raise VLPError("--dtype fp16 needs --device cuda; on CPU use bf16 or fp32")
    rows = max(1, min(int(commit_every), int(n_texts)))
    # one commit: the float32 vectors, their stored copy and the Arrow column; controls also hold a
    # 4096-row block of 64-bit random bits and float32 temporaries while they draw
    per_row = 4 + (2 if store == "float16" else 4) + 4
    nbytes = rows * spec.dim * per_row + (min(rows, 4096) * spec.dim * 20 if control else 0)
    check_fits(nbytes, f"--lm {spec.id}: {rows:,} rows x {spec.dim:,} dims per commit",
               "lower --dim" + (" or --commit-every" if rows > 1 else "") if control else "lower --commit-every")


def embed_pending(cache, spec, weights, pending: list[str], texts: dict[str, str], *, device: str = "cpu",
                  dtype: str = "fp32", batch_tokens: int | None = None, commit_every: int = 16384,
                  compile: bool = False, progress: bool = True) -> tuple[int, int]:
    """Embed `pending` hashes with the LM in length-sorted chunks of `commit_every` rows, committing
    each. Returns (rows committed, of them truncated)."""
    lm = load_lm(spec, weights, device=device, dtype=dtype)
    if compile:
        import torch

        lm.model = torch.compile(lm.model, dynamic=True)
    # CPU: small batches keep the activations in cache (fastest); a GPU wants big ones.
    cfg = EncodeConfig(batch_tokens=batch_tokens or (2048 if str(device).startswith("cpu") else 32768))
    # Character length is a cheap proxy of token count: chunks of similar lengths pad little.
    pending = sorted(pending, key=lambda h: (len(texts[h]), h))
    n_new = n_trunc = 0
    with progress_bar(total=len(pending), unit="rows", desc=f"embed {spec.id}", disable=not progress,
                      smoothing=0.1) as bar:
        for start in range(0, len(pending), commit_every):
            chunk = pending[start:start + commit_every]
            tok = tokenize(lm, [texts[h] for h in chunk])
            emb = encode_tokenized(lm, tok, cfg, progress=bar)  # (n, D) float32
            if not np.isfinite(emb).all():
                bad = chunk[int(np.where(~np.isfinite(emb).all(1))[0][0])]
                raise VLPError(f"{spec.id}: non-finite embedding for text_hash {bad} ({texts[bad][:60]!r}); nothing committed")
            cache.commit(chunk, emb, tok.n_tokens, tok.truncated)
            n_new += len(chunk)
            n_trunc += int(tok.truncated.sum())
            if n_trunc:
                bar.set_postfix(truncated=n_trunc)
    return n_new, n_trunc


def embed_controls(work, lms=("random", "shuffled:minilm", "fields"), *, dim: int | None = None, seed: int = 0,
                   progress: bool = True, **kw) -> list:
    """Write the caches of several controls (Python API; `cli.py embed --lm <id>` each):
    -> one `pipeline.embed.EmbedSummary` per control, in order. `dim` goes to `random` only;
    `kw` (commit_every, limit, shard, repair, rebuild, store) to every one."""
    out = []
    for lm in lms:
        if not is_control(get_spec(lm)):
            raise VLPError(f"embed_controls: {lm!r} is an LM, not a control; use pipeline.embed.embed_prompts")
        out.append(embed_prompts(work, lm, dim=dim if lm == "random" else None, seed=seed, progress=progress, **kw))
    return out
