"""Atomic writes: write `x.tmp-<pid>` in the same folder, then `os.replace`.

A crash leaves at most a stray temp file, never a half-written artifact under
the final name. Readers never look at `*.tmp-*` files.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

# the one home of these two is the core (vlp/fileio.py: importable without data/); re-exported here
from vlp.fileio import atomic_path, sha256_file  # noqa: F401


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode())


def write_parquet_atomic(path: str | os.PathLike, table, **kwargs) -> None:
    """Write a pyarrow Table to Parquet atomically (zstd by default)."""
    import pyarrow.parquet as pq

    kwargs.setdefault("compression", "zstd")
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, **kwargs)


def canonical_json(obj: Any) -> str:
    """Canonical JSON for cache keys: sorted keys, no whitespace, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def fingerprint(obj: Any) -> str:
    """sha256 hex of canonical JSON of explicit inputs."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


