"""Commit hand-made test artifacts the way their builders do: a manifest.json (written last) that
records each file's sha256, which every reader checks (vlp.manifest.verify_listed_file)."""
from __future__ import annotations

import json
from pathlib import Path

from vlp.core.fileio import sha256_file


def commit_tables(work, **extra) -> Path:
    """WORK/tables/manifest.json listing every `<name>.parquet` there (kind tables, the current format)."""
    from data.tables.config import FORMAT_VERSION

    d = Path(work) / "tables"
    entries = {p.stem: {"file": p.name, "sha256": sha256_file(p)} for p in sorted(d.glob("*.parquet"))}
    m = d / "manifest.json"
    m.write_text(json.dumps({"format": FORMAT_VERSION, "kind": "tables", **extra, "tables": entries}))
    return m


def commit_prompts(work, **extra) -> Path:
    """WORK/prompts/manifest.json for WORK/prompts/prompts.parquet (kind prompts, the current format)."""
    from pipeline.prompts.build import FORMAT_VERSION

    p = Path(work) / "prompts" / "prompts.parquet"
    m = p.with_name("manifest.json")
    m.write_text(json.dumps({"format": FORMAT_VERSION, "kind": "prompts", **extra, "bytes": p.stat().st_size,
                             "sha256": sha256_file(p)}))
    return m
