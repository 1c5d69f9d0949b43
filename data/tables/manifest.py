"""Fingerprint, status and load (building and `ensure_tables`: data/tables/build.py): `WORK/tables/manifest.json` is the commit marker.

Staleness is a content fingerprint: sha256 of every input file (the 13 JSON tables,
vlp_splits.json, the map expansion files, the official split lists when used) plus the build
config, the GEOS version and `FORMAT_VERSION`. No file times go into the key. The manifest is read
and written through `vlp/core/manifest.py` (kind `tables`).
"""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

from vlp.core.contracts import AGENT_X_RANGE_M, AGENT_Y_RANGE_M
from vlp.core.errors import VLPError
from vlp.core.log import get_logger
from data.tables.config import FORMAT_VERSION, TABLE_NAMES, TablesConfig, build_command, tables_dir
from data.io import fingerprint, sha256_file
from data.nuscenes import input_files, resolve_version
from data.splits import OFFICIAL_SPLITS
from vlp.core.manifest import read_manifest as _read, recorded_sha256
from vlp.core.fileio import read_parquet, verify_sha256_once

logger = get_logger(__name__)


def input_fingerprint(dataroot: str | os.PathLike, version: str, cfg: TablesConfig | None = None,
                      known: dict[str, str] | None = None) -> tuple[str, dict[str, str]]:
    """-> (fingerprint hex, {input file (relative): sha256}). Content only, no file times.

    `known` holds hashes already computed from the bytes read (the reader's), reused as is."""
    root = Path(dataroot)
    cfg = cfg or TablesConfig()
    files: dict[str, str] = {}
    for p in input_files(root, version):
        if not p.is_file():
            continue  # a missing table is reported by the reader with its name
        rel = str(p.relative_to(root))
        files[rel] = known[rel] if known and rel in known else sha256_file(p)
    if not (root / version / "vlp_splits.json").is_file() and OFFICIAL_SPLITS.is_file():
        files["<toolkit>/data/nuscenes_splits.json"] = sha256_file(OFFICIAL_SPLITS)
    import shapely

    # GEOS decides the boundary rings (their order names `boundary-<n>`), so its version is an input
    fp = fingerprint({"format": FORMAT_VERSION, "version": version, "config": asdict(cfg), "files": files,
                      "geos": shapely.geos_version_string})
    return fp, files


def read_manifest(work: str | os.PathLike) -> dict | None:
    """WORK/tables/manifest.json (None when absent); VLPError naming it and the rebuild when it is
    unreadable, another kind, or of a format this version does not read."""
    return _read(tables_dir(work) / "manifest.json", "tables", FORMAT_VERSION,
                 f"rebuild with `{build_command(work)} --force`", required=False)


def built_range(manifest: dict | None) -> tuple[tuple[float, float], tuple[float, float]]:
    """-> (x_range, y_range) a tables manifest records (its `config`); the default range for an axis
    it records none of (no manifest, or one written before the range was an option)."""
    cfg = (manifest or {}).get("config") or {}
    out = []
    for axis, default in (("x_range", AGENT_X_RANGE_M), ("y_range", AGENT_Y_RANGE_M)):
        v = cfg.get(axis)
        lo, hi = v if isinstance(v, (list, tuple)) and len(v) == 2 else default
        out.append((float(lo), float(hi)))
    return out[0], out[1]


def tables_range(work: str | os.PathLike) -> tuple[tuple[float, float], tuple[float, float], Path]:
    """-> (x_range, y_range, manifest path): the range the tables were built with (agents'
    `in_range`, lanes clipped to it). A manifest that records none holds the default range."""
    path = tables_dir(work) / "manifest.json"
    man = read_manifest(work)
    if man is None:
        raise VLPError(f"{path}: missing, the tables in {path.parent} are incomplete; run `{build_command(work)}` first; "
                       f"rebuild with `{build_command(work)} --force`")
    return (*built_range(man), path)


def tables_status(dataroot: str | os.PathLike, version: str | None, work: str | os.PathLike,
                  cfg: TablesConfig | None = None) -> tuple[bool, str, str, str]:
    """-> (up to date?, reason, resolved version, current fingerprint)."""
    version = resolve_version(dataroot, version)
    fp, _ = input_fingerprint(dataroot, version, cfg)
    try:
        man = read_manifest(work)
    except VLPError as e:  # a damaged or foreign manifest: stale, rebuilt
        return False, str(e), version, fp
    if man is None:
        return False, "no manifest.json", version, fp
    if man.get("fingerprint") != fp:
        return False, "inputs changed (fingerprint differs)", version, fp
    missing = [n for n in TABLE_NAMES if not (tables_dir(work) / f"{n}.parquet").is_file()]
    if missing:
        return False, f"missing {', '.join(missing)}", version, fp
    return True, "up to date", version, fp


def _verified_path(work: str | os.PathLike, name: str) -> tuple[Path, str]:
    """-> (WORK/tables/<name>.parquet, the rebuild hint), its sha256 checked against the tables
    manifest on its first use in this process (`vlp.core.fileio.verify_sha256_once`)."""

    if name not in TABLE_NAMES:
        raise VLPError(f"unknown table {name!r} (tables: {', '.join(TABLE_NAMES)})")
    d = tables_dir(work)
    path = d / f"{name}.parquet"
    if not path.is_file():
        raise VLPError(f"{path}: table {name!r} not built; run `{build_command(work)}` first")
    man = read_manifest(work)
    if man is None:
        raise VLPError(f"{d / 'manifest.json'}: missing, the tables in {d} are incomplete; "
                       f"run `{build_command(work)}` first")
    fix = f"rebuild with `{build_command(work)} --force`"
    verify_sha256_once(path, recorded_sha256(man, d / "manifest.json", "tables", path.name, fix), fix, f"table {name!r}")
    return path, fix


def verify_tables(work: str | os.PathLike, names=TABLE_NAMES) -> None:
    """Check each table's sha256 against the manifest (once per process), before reading any of them."""
    for name in names:
        _verified_path(work, name)


def load_table(work: str | os.PathLike, name: str, columns: list[str] | None = None):
    """WORK/tables/<name>.parquet -> pyarrow.Table (VLPError naming the file and the command to run).

    Verified: the file's sha256 against the tables manifest on its first use in this process
    (`vlp.core.fileio.verify_sha256_once`), and every page's CRC at every read (`vlp.core.fileio.read_parquet`)."""
    path, fix = _verified_path(work, name)
    try:
        return read_parquet(path, columns=columns, fix=fix)
    except (KeyError, ValueError) as e:  # unknown column
        raise VLPError(f"{path}: table {name!r}: {e}") from None
    except OSError as e:
        why = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise VLPError(f"{path}: table {name!r} unreadable ({why}); rerun `{build_command(work)} --force`") from None
