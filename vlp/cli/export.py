"""`python cli.py export-bank --work WORK --lm LM [--variant full] [--split SPEC] --out FILE.safetensors|FILE.npz`

Writes the text bank of one LM, prompt variant and split as ONE file that another codebase loads
with the core alone (`vlp.load_bank_file(path)` / `TextBank.from_file`; numpy + torch, no
pyarrow, no duckdb): the embedding matrix `(M, D)` (the cache's dtype), the prompt keys and their
rows, and provenance (format version, LM id, dim, dtype, variant, split, the sha256 of the cache's
manifest.json). Format: `vlp/core/bank_file.py`. The split selects the prompts of the samples in the
split's scenes (docs/contracts.md "Split specs"; default `all`). Every shard is checked against
the manifest while it is read; the file is written atomically (temp file + os.replace).
`--targets` adds the host's ground truth (vlp/cli/export_targets.py, vlp/core/targets.py).
"""
from __future__ import annotations

from pathlib import Path

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_file, read_parquet, read_parquet_schema
from vlp.core.log import get_logger
from vlp.core.manifest import EMBEDDINGS_FORMAT, read_manifest, verify_listed_file


def add_arguments(parser) -> None:
    parser.add_argument("--work", required=True, help="work folder (WORK/prompts, WORK/tables, WORK/embeddings)")
    parser.add_argument("--lm", required=True, help="the LM whose cache to export (WORK/embeddings/<lm>/)")
    parser.add_argument("--variant", default="full", help="prompt variant (default: full)")
    parser.add_argument("--split", default="all", help="split spec: train, val, city:boston, train&city:boston, ... (default: all)")
    parser.add_argument("--out", required=True, help="the bank file to write: FILE.safetensors or FILE.npz")
    parser.add_argument("--targets", action="store_true",
                        help="also write each sample's prompted agents (key, label, ego-frame box), lane polylines and "
                             "lidar2ego from WORK/tables, so a host looks its ALP targets up from the bank file alone "
                             "(vlp.VLPHead; bank file format 3)")


def split_keys(work: Path, variant: str, split: str):
    """The prompt keys of `variant` whose sample is in `split` (None for `all`: every key)."""
    if split == "all":
        return None
    import numpy as np
    import pyarrow.compute as pc

    from data.tables import load_table
    from vlp.model.data import resolve_samples

    samples_path = work / "tables" / "samples.parquet"
    prompts_path = work / "prompts" / "prompts.parquet"
    for p, make in ((samples_path, "build-prompts"), (prompts_path, "build-prompts")):
        if not p.exists():
            raise VLPError(f"no table {p}; make it with: python cli.py {make} --dataroot DATAROOT --work {work}")
    samples = load_table(work, "samples")  # sha256 against the tables manifest, page CRCs
    verify_listed_file(prompts_path, "prompts", f"rebuild it with: python cli.py build-prompts --dataroot DATAROOT "
                       f"--work {work}", "prompts table")
    tokens = samples.column("sample_token").combine_chunks().take(resolve_samples(samples, split))
    names = read_parquet_schema(prompts_path).names
    for col in ("key", "sample_token", "variant"):
        if col not in names:
            raise VLPError(f"{prompts_path}: prompts table has no column {col!r} (columns: {names})")
    prompts = read_parquet(prompts_path, columns=["key", "sample_token", "variant"])
    keep = pc.and_(pc.equal(prompts.column("variant"), variant), pc.is_in(prompts.column("sample_token"), value_set=tokens))
    keys = prompts.column("key").filter(keep).combine_chunks()
    if len(keys) == 0:
        raise VLPError(f"{prompts_path}: no prompts of variant {variant!r} for the {len(tokens)} samples of split {split!r}")
    return np.asarray(keys.to_pylist(), dtype=object)


def run(args) -> int:
    import time

    from vlp.core.bank import TextBank
    from vlp.core.bank_file import bank_file_kind, export_metadata, save_bank_file
    from vlp.cli.export_targets import bank_targets  # numpy, pyarrow: only when the command runs

    log = get_logger(__name__)
    out = check_output_file(args.out, "--out")  # a device, pipe, link or folder: refused before loading anything
    bank_file_kind(out)  # and a bad suffix
    work = Path(args.work)
    t0 = time.perf_counter()
    bank = TextBank.load(work, args.lm, variant=args.variant, keys=split_keys(work, args.variant, args.split),
                         dtype=None if _cache_dtype(work, args.lm) == "float32" else _float16())
    t1 = time.perf_counter()
    meta = export_metadata(bank.manifest, work / "embeddings" / args.lm / "manifest.json", split=args.split,
                           variant=args.variant)
    targets = bank_targets(work, bank.keys, args.variant) if args.targets else None
    save_bank_file(bank, out, meta, targets=targets)
    t2 = time.perf_counter()
    log.info("loaded the bank in %.2f s, wrote %s in %.2f s", t1 - t0, out, t2 - t1)
    print(f"wrote {out}: {len(bank.keys)} keys, {len(bank)} rows x {bank.dim} {str(bank.emb.dtype).replace('torch.', '')} "
          f"(lm {args.lm}, variant {args.variant}, split {args.split}), {out.stat().st_size / 1e6:.1f} MB"
          + ("" if targets is None else f"; targets of {len(targets)} samples: {len(targets.agent_keys)} agents, "
             f"{len(targets.lane_keys)} lane elements"))
    return 0


def _cache_dtype(work: Path, lm: str) -> str | None:
    try:
        m = read_manifest(work / "embeddings" / lm / "manifest.json", "embeddings", EMBEDDINGS_FORMAT, "", required=False)
    except VLPError:
        return None  # TextBank.load names the problem
    return None if m is None else m.get("dtype")


def _float16():
    import torch

    return torch.float16
