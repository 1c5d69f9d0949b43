"""`cli.py embed`: embed the distinct prompt texts once with a frozen LM into `WORK/embeddings/<lm>/`.

    python cli.py embed --work WORK --lm clip-rn101 --weights RN101.pt
    python cli.py embed --work WORK                      # minilm: bundled weights, offline
    python cli.py embed --work WORK --lm minilm --shard 0/4   # one of 4 runs; together = one run
    torchrun --nproc_per_node=4 cli.py embed --work WORK --lm minilm   # the same 4 runs, shards from RANK/WORLD_SIZE
    sbatch --array=0-3 --wrap "python cli.py embed --work WORK"        # ... or from SLURM_ARRAY_TASK_ID/_COUNT
    python cli.py embed --work WORK --lm random --dim 384      # controls (no LM): random, shuffled:minilm, fields

Incremental (only texts whose hash is not yet committed are embedded), resumable after a
kill (a shard + manifest commit every `--commit-every` rows), refused when another run holds
the cache or when the LM spec / weights / tokenizer / dtypes differ from what the cache was built
with. The same run from Python: `pipeline.embed.embed_prompts(work, lm, ...)`.
"""
from __future__ import annotations

import argparse

from pipeline.lm_loading import DTYPES
from pipeline.lm_registry import DEFAULT_LM, known_lms


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--work", required=True, help="work folder holding prompts/prompts.parquet")
    p.add_argument("--lm", default=DEFAULT_LM, help=f"LM id (default {DEFAULT_LM}); one of: {known_lms()} "
                   "(the last three are controls without an LM: pipeline/controls.py)")
    p.add_argument("--dim", type=int, default=None, help="--lm random: vector dimension (default minilm's, 384)")
    p.add_argument("--seed", type=int, default=0, help="--lm random / shuffled:<lm>: the seed (default 0). Part of the cache key")
    p.add_argument("--weights", default=None,
                   help="HF-format model directory, or an OpenAI/open_clip checkpoint (.pt TorchScript or state dict); "
                        "default: $VLP_MODELS_DIR/<lm>/ or the LM's bundled package")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--dtype", default="fp32", choices=DTYPES,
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


def run(args) -> int:
    """The command: `pipeline.embed.embed_prompts` with the options, its summary on stdout."""
    from pipeline.embed import embed_prompts

    s = embed_prompts(
        args.work, args.lm, weights=args.weights, device=args.device, dtype=args.dtype, store=args.store,
        batch_tokens=args.batch_tokens, commit_every=args.commit_every, limit=args.limit, shard=args.shard,
        compile=args.compile, repair=args.repair, rebuild=args.rebuild, dim=args.dim, seed=args.seed,
        progress=not args.no_progress,
    )
    if s.up_to_date:
        print(f"{s.lm}: cache {s.cache} is up to date: {s.counts()}")
    else:
        scope = f" (shard {s.shard[0]}/{s.shard[1]})" if s.shard[1] > 1 else ""
        print(f"{s.lm}: embedded {s.embedded} texts{scope} in {s.seconds:.1f} s ({s.embedded / s.seconds:.0f} texts/s); "
              f"cache {s.cache}: {s.counts()}")
    return 0
