"""Atomic writes: write `x.tmp-<pid>` in the same folder, then `os.replace`.

A crash leaves at most a stray temp file, never a half-written artifact under
the final name. Readers never look at `*.tmp-*` files.
"""
from __future__ import annotations

import hashlib
import json
from typing import Any

# the one home of the atomic writers and sha256 is the core (vlp/core/fileio.py: importable without data/);
# re-exported here for data/ and pipeline/
from vlp.core.fileio import atomic_path, sha256_file, write_bytes_atomic, write_json_atomic, write_parquet_atomic  # noqa: F401


def canonical_json(obj: Any) -> str:
    """Canonical JSON for cache keys: sorted keys, no whitespace, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def fingerprint(obj: Any) -> str:
    """sha256 hex of canonical JSON of explicit inputs."""
    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


