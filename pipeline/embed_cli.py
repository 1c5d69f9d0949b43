"""`cli.py embed`: embed the distinct prompt texts once with a frozen LM into `WORK/embeddings/<lm>/`.

    python cli.py embed --work WORK --lm clip-rn101 --weights RN101.pt
    python cli.py embed --work WORK                      # minilm: bundled weights, offline
    python cli.py embed --work WORK --lm minilm --shard 0/4   # one of 4 runs; together = one run
    torchrun --nproc_per_node=4 cli.py embed --work WORK --lm minilm   # the same 4 runs, shards from RANK/WORLD_SIZE
    sbatch --array=0-3 --wrap "python cli.py embed --work WORK"        # ... or from SLURM_ARRAY_TASK_ID/_COUNT
    python cli.py embed --work WORK --lm random --dim 384      # controls (no LM): random, shuffled:minilm, fields

Incremental (only texts whose hash is not yet committed are embedded), resumable after a
kill (a shard + manifest commit every `--commit-every` rows), refused when another run holds
the cache or when the LM spec / weights / dtypes differ from what the cache was built with.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path

from vlp.errors import VLPError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from pipeline.lm_registry import DEFAULT_LM, known_lms

    p.add_argument("--work", required=True, help="work folder holding prompts/prompts.parquet")
    p.add_argument("--lm", default=DEFAULT_LM, help=f"LM id (default {DEFAULT_LM}); one of: {known_lms()} "
                   "(the last three are controls without an LM: pipeline/controls.py)")
    p.add_argument("--dim", type=int, default=None, help="--lm random: vector dimension (default minilm's, 384)")
    p.add_argument("--seed", type=int, default=0, help="--lm random / shuffled:<lm>: the seed (default 0). Part of the cache key")
    p.add_argument("--weights", default=None,
                   help="HF-format model directory, or an OpenAI/open_clip checkpoint (.pt TorchScript or state dict); "
                        "default: $VLP_MODELS_DIR/<lm>/ or the LM's bundled package")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"],
                   help="compute dtype (bf16: AMX/AVX512-BF16 CPUs and GPUs; fp16: GPU only). Part of the cache key")
    p.add_argument("--store", default="float16", choices=["float16", "float32"],
                   help="stored embedding dtype (default float16). Part of the cache key")
    p.add_argument("--limit", type=int, default=None, help="embed at most N new texts (to try it out)")
    p.add_argument("--shard", default=None, metavar="I/N",
                   help="embed only shard I of N of the distinct texts (by hash); N runs = one run. Default: "
                        "from the launcher (torchrun RANK/WORLD_SIZE, SLURM array or srun task ids), else 0/1")
    p.add_argument("--commit-every", type=int, default=16384,
                   help="rows per committed shard: a kill loses at most this much work (default 16384)")
    p.add_argument("--batch-tokens", type=int, default=None,
                   help="padded tokens per forward batch (default 2048 on CPU, where it is fastest; 32768 on a GPU)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the LM (dynamic shapes): ~1.6x faster on CPU bf16, ~1-2 min to compile; "
                        "worth it for tens of thousands of texts")
    p.add_argument("--repair", action="store_true", help="drop corrupt/missing shards and re-embed their texts")
    p.add_argument("--rebuild", action="store_true", help="discard this LM's cache and embed everything again")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def read_prompt_texts(work: Path) -> dict[str, str]:
    """Distinct texts of WORK/prompts/prompts.parquet: {text_hash: text}, hashes checked."""
    import pyarrow.parquet as pq

    path = work / "prompts" / "prompts.parquet"
    if not path.is_file():
        raise VLPError(
            f"no prompts table {path}; run `python cli.py build-prompts --dataroot DATAROOT --work {work}` first"
        )
    try:
        t = pq.read_table(path, columns=["key", "text", "text_hash"])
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


def run(args) -> int:
    from pipeline import cache as C
    from pipeline.lm_loading import resolve_weights
    from pipeline.lm_registry import get_spec, is_control

    t0 = time.perf_counter()
    spec = get_spec(args.lm)
    work = Path(args.work)
    shard = C.parse_shard(args.shard)
    launched = C.launcher_shard()
    if launched is not None:
        if args.shard:
            raise VLPError(f"--shard {args.shard} given, but this process was launched as one of many "
                           f"({launched[2]}); drop --shard and the launcher assigns the shards, or run it alone")
        shard = launched[:2]
    if args.commit_every < 1 or (args.limit is not None and args.limit < 0):
        raise VLPError("--commit-every must be >= 1 and --limit >= 0")
    texts = read_prompt_texts(work)
    control = None
    if is_control(spec):  # no LM, no weights: pipeline/controls.py
        from pipeline.controls import resolve

        if args.weights:
            raise VLPError(f"--weights: --lm {args.lm} is a control and reads no weights")
        control = resolve(args.lm, work, dim=getattr(args, "dim", None), seed=getattr(args, "seed", 0))
        spec, weights = control.spec, control.weights
    elif getattr(args, "dim", None) is not None:
        raise VLPError(f"--dim applies to --lm random only; {spec.id} has {spec.dim} dims")
    else:
        weights = resolve_weights(spec, args.weights)
    key = C.CacheKey(lm=spec.id, spec=spec.to_dict(), weights=weights.to_dict(), dtype=args.store, compute_dtype=args.dtype)
    cache = C.EmbeddingCache(work / "embeddings" / spec.id, key)
    log = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    cache.acquire(shard, exclusive=args.repair or args.rebuild, log=log)
    try:
        if args.rebuild:
            cache.rebuild()
            log(f"discarded cache {cache.root}")
        cache.clean_leftovers()
        manifest = cache.read_manifest()
        cache.check_key(manifest)
        v = cache.verify(manifest)
        if v.bad:
            listing = "; ".join(f"{f}: {why} ({n} rows)" for f, why, n in v.bad)
            if not args.repair:
                raise VLPError(f"cache {cache.root}: {len(v.bad)} bad shard(s): {listing}; run with --repair to re-embed them")
            manifest = cache.drop_shards([f for f, _, _ in v.bad])
            log(f"repair: dropped {len(v.bad)} shard(s) ({sum(n for *_, n in v.bad)} rows): {listing}")
        done = cache.committed_hashes(manifest)
        i, n = shard
        pending = sorted(h for h in texts if h not in done and (n == 1 or C.shard_of(h, n) == i))
        if args.limit is not None:
            pending = pending[: args.limit]
        scope = f" (shard {i}/{n})" if n > 1 else ""
        if not pending:
            print(f"{spec.id}: cache {cache.root} is up to date: {_cache_counts(done, texts, shard)}")
            return 0
        log(f"{spec.id}: {len(pending)} new of {len(texts)} distinct texts{scope}; weights {weights.source}")
        if control is not None:
            from pipeline.controls import embed_control

            n_new, n_trunc = embed_control(cache, control, pending, args.commit_every, not args.no_progress), 0
        else:
            n_new, n_trunc = embed_pending(cache, spec, args, weights, pending, texts)
    finally:
        cache.release()
    dt = time.perf_counter() - t0
    if n_trunc:
        C.warn(f"{n_trunc} of {n_new} texts exceed {spec.id}'s context of {spec.max_length} tokens and were "
               "truncated (column `truncated`)")
    done = cache.committed_hashes(cache.read_manifest())
    print(f"{spec.id}: embedded {n_new} texts{scope} in {dt:.1f} s ({n_new / dt:.0f} texts/s); "
          f"cache {cache.root}: {_cache_counts(done, texts, shard)}")
    return 0


def _cache_counts(done: set, texts: dict, shard: tuple[int, int]) -> str:
    """What is committed, the shard's own share apart from the whole cache's (other shard runs' rows)."""
    from pipeline.cache import shard_of

    whole = f"{sum(h in done for h in texts)} of {len(texts)} distinct prompt texts committed"
    i, n = shard
    if n == 1:
        return whole
    mine = [h for h in texts if shard_of(h, n) == i]
    return f"shard {i}/{n}: {sum(h in done for h in mine)} of its {len(mine)} texts committed; whole cache: {whole}"


def embed_pending(cache, spec, args, weights, pending: list[str], texts: dict[str, str]) -> tuple[int, int]:
    """Embed `pending` hashes in length-sorted chunks of --commit-every rows, committing each."""
    import numpy as np
    from tqdm import tqdm

    from pipeline.embed import EncodeConfig, encode_tokenized, tokenize
    from pipeline.lm_loading import load_lm

    lm = load_lm(spec, weights, device=args.device, dtype=args.dtype)
    if getattr(args, "compile", False):
        import torch

        lm.model = torch.compile(lm.model, dynamic=True)
    # CPU: small batches keep the activations in cache (fastest); a GPU wants big ones.
    batch_tokens = args.batch_tokens or (2048 if str(args.device).startswith("cpu") else 32768)
    cfg = EncodeConfig(batch_tokens=batch_tokens)
    # Character length is a cheap proxy of token count: chunks of similar lengths pad little.
    pending = sorted(pending, key=lambda h: (len(texts[h]), h))
    n_new = n_trunc = 0
    bar = tqdm(total=len(pending), unit="rows", desc=f"embed {spec.id}", file=sys.stderr,
               disable=args.no_progress, dynamic_ncols=True, smoothing=0.1)
    try:
        for start in range(0, len(pending), args.commit_every):
            chunk = pending[start:start + args.commit_every]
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
    finally:
        bar.close()
    return n_new, n_trunc
