"""`build_prompts`: WORK/prompts/prompts.parquet (written by a thread while rendering goes on) and
its manifest (written last, `vlp/core/manifest.py` kind `prompts`); a rerun with unchanged inputs is a no-op."""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.fileio import writer_lock
from vlp.core.log import get_logger, progress as progress_bar
from pipeline.prompts.config import PromptConfig, parse_variants
from pipeline.prompts.render import prompt_schema, render_prompts, select_rows
from pipeline.prompts.templates import KINDS, TEMPLATE_VERSION
from data.io import atomic_path, fingerprint, sha256_file
from vlp.core.manifest import read_manifest, write_manifest
from data.tables import ensure_tables, load_table
from data.tables.manifest import verify_tables
from vlp.core.fileio import parquet_writer

logger = get_logger(__name__)


FORMAT_VERSION = 2  # prompts.parquet layout; bump with the columns (2: n_tokens -> clip_tokens)


def _tables_fingerprint_input(tables_dir: Path) -> str:
    m = tables_dir / "manifest.json"
    if not m.is_file():
        raise VLPError(f"{m} not found: the derived tables are missing (run `cli.py build-tables` first)")

    return sha256_file(m)


def prompts_fingerprint(work: Path, cfg: PromptConfig) -> dict:
    """The explicit inputs of a build (stored in WORK/prompts/manifest.json)."""
    return {
        "format": FORMAT_VERSION,
        "template_version": TEMPLATE_VERSION,
        "tables_manifest_sha256": _tables_fingerprint_input(Path(work) / "tables"),
        "variants": list(parse_variants(cfg.variants)),
        "split": cfg.split,
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()
                   if k not in ("variants", "split")},
    }


def prompts_up_to_date(work: Path, cfg: PromptConfig) -> dict | None:
    """The stored manifest when prompts.parquet matches the inputs, else None."""
    out = Path(work) / "prompts"
    mpath, ppath = out / "manifest.json", out / "prompts.parquet"
    if not (mpath.is_file() and ppath.is_file()):
        return None
    try:
        man = read_manifest(mpath, "prompts", FORMAT_VERSION, "rebuilt")
    except VLPError:  # damaged, foreign or an older format: rebuilt
        return None
    if man.get("fingerprint") != fingerprint(prompts_fingerprint(work, cfg)):
        return None
    if man.get("bytes") != ppath.stat().st_size:
        return None
    return man


def format_stats(stats: list[dict]) -> str:
    """Aligned summary table: rows, distinct share, token max / p99 per kind and variant."""
    head = ("kind", "variant", "rows", "distinct", "share", "tok max", "tok p99", "1s-steps", "over")
    rows = [(d["kind"], d["variant"], f"{d['rows']:,}", f"{d['distinct']:,}",
             f"{d['distinct'] / d['rows']:.3f}" if d["rows"] else "-", str(d["max_tokens"]),
             str(d["p99_tokens"]), f"{d['coarse']:,}", f"{d['over_budget']:,}") for d in stats]
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([line(head), line(tuple("-" * w for w in widths))] + [line(r) for r in rows])


def write_prompts(path: Path, samples, agents, lanes, cfg: PromptConfig, progress: bool = False) -> list[dict]:
    """Render and write prompts.parquet atomically; -> per kind/variant stats."""
    import pyarrow.compute as pc

    variants = parse_variants(cfg.variants)
    stats = []
    bar = progress_bar(total=len(KINDS) * len(variants), desc="prompts", unit="part", disable=not progress)
    # Rendering (Python + Arrow kernels) overlaps with Parquet encoding, which releases the GIL:
    # a writer thread takes finished parts from a small queue.
    import queue
    import threading

    parts: queue.Queue = queue.Queue(maxsize=2)
    errors: list = []
    low_card = ["paradigm", "kind", "city", "split", "variant", "label", "template_version", "clip_tokens",
                "sample_token"]
    with atomic_path(path) as tmp:
        with parquet_writer(tmp, prompt_schema(), compression="zstd", use_dictionary=low_card) as w:

            def writer():
                while (t := parts.get()) is not None:
                    if not errors:
                        try:
                            w.write_table(t, row_group_size=1 << 20)
                        except BaseException as e:  # re-raised in the main thread
                            errors.append(e)

            th = threading.Thread(target=writer, name="prompts-writer", daemon=True)
            th.start()
            try:
                for paradigm, kind, v, t, p in render_prompts(samples, agents, lanes, cfg):
                    if errors:
                        break
                    parts.put(t)
                    n_tok = t.column("clip_tokens").to_numpy()
                    stats.append({
                        "kind": f"{paradigm}/{kind}", "variant": v, "rows": t.num_rows,
                        "distinct": p.extra[f"distinct/{v}"],
                        "max_tokens": int(n_tok.max()) if len(n_tok) else 0,
                        "p99_tokens": int(np.percentile(n_tok, 99, method="higher")) if len(n_tok) else 0,
                        "coarse": p.extra.get("coarse", 0), "over_budget": int((n_tok > cfg.token_budget).sum()),
                    })
                    bar.update(1)
            finally:
                parts.put(None)
                th.join()
            if errors:
                raise errors[0]
    bar.close()
    return stats


def build_prompts(work, cfg: PromptConfig | None = None, dataroot=None, version=None, progress: bool = True,
                  log=None, tables_cfg=None) -> dict:
    """Build WORK/prompts/prompts.parquet (+ manifest.json, written last). A rerun with unchanged
    inputs (tables manifest, template version, variants, split, config) is a no-op.

    `log` (default: this module's logger at INFO) gets the summary lines; `tables_cfg` (a
    `data.tables.TablesConfig`, e.g. a wider range) is used when the tables are (re)built from
    `dataroot`. -> the manifest dict, with "noop": True when nothing was rebuilt. Holds the WORK's
    writer lock (`vlp.core.fileio.writer_lock`; the tables build inside takes the same one): a second build
    of the same WORK is refused."""
    if dataroot is None and not (Path(work) / "tables" / "manifest.json").is_file():
        raise VLPError(f"{Path(work) / 'tables'}: no derived tables; pass --dataroot/--version "
                       "(or run `cli.py build-tables` first)")
    with writer_lock(work, "WORK", "or use another --work"):
        return _build_prompts(work, cfg, dataroot, version, progress, log, tables_cfg)


def _build_prompts(work, cfg, dataroot, version, progress, log, tables_cfg) -> dict:
    log = log or logger.info

    from dataclasses import replace

    cfg = cfg or PromptConfig()
    cfg = replace(cfg, variants=parse_variants(cfg.variants))
    work = Path(work)
    t0 = time.perf_counter()
    if dataroot is not None:
        ensure_tables(dataroot, version, work, progress=progress, cfg=tables_cfg)
    elif not (work / "tables" / "manifest.json").is_file():
        raise VLPError(f"{work / 'tables'}: no derived tables; pass --dataroot/--version "
                       "(or run `cli.py build-tables` first)")
    man = prompts_up_to_date(work, cfg)
    if man is not None:
        log(f"prompts up to date: {work / 'prompts' / 'prompts.parquet'} ({man['rows']:,} rows, "
            f"fingerprint {man['fingerprint'][:12]}); nothing to do")
        return dict(man, noop=True)

    inputs = prompts_fingerprint(work, cfg)
    verify_tables(work, ("samples", "agents", "lanes"))  # every input's sha256 before any is used
    samples = load_table(work, "samples")
    agents = load_table(work, "agents", columns=["token", "sample_token", "label", "x", "y", "l", "w", "h", "yaw",
                                                 "fut_traj", "fut_mask", "in_range"])
    lanes = load_table(work, "lanes", columns=["token", "sample_token", "kind", "points"])
    samples, agents, lanes, scenes = select_rows(samples, agents, lanes, cfg.split)
    out = work / "prompts" / "prompts.parquet"
    stats = write_prompts(out, samples, agents, lanes, cfg, progress=progress)
    man = {
        "format": FORMAT_VERSION, "template_version": TEMPLATE_VERSION,
        "fingerprint": fingerprint(inputs), "inputs": inputs,
        "rows": int(sum(d["rows"] for d in stats)), "bytes": out.stat().st_size,
        "sha256": sha256_file(out), "scenes": len(scenes), "samples": samples.num_rows, "stats": stats,
    }
    man = write_manifest(work / "prompts" / "manifest.json", man, "prompts")
    log(f"wrote {out} ({man['rows']:,} rows, {len(scenes)} scenes, {samples.num_rows:,} samples) "
        f"in {time.perf_counter() - t0:.1f} s")
    log(format_stats(stats))
    return dict(man, noop=False)
