"""The one way a `manifest.json` is read and written (docs/contracts.md, "Manifests").

Every artifact folder of the toolkit commits with a manifest written last, atomically:
the derived tables (`WORK/tables/`, kind `tables`), the prompts (`WORK/prompts/`, kind
`prompts`), an embedding cache (`WORK/embeddings/<lm>/`, kind `embeddings`) and the image cache
(`WORK/cache/images/...`, kind `images`). A manifest is a JSON object with `format` (the
artifact's hand-bumped format version) and `kind`; a manifest written before `kind` existed
has none and is read as the kind asked for.

Reading and writing need only the standard library (the atomic writer is the core's own,
`vlp/core/fileio.py`), so the core (`vlp/core/bank.py`) reads manifests without `data`/`pipeline`.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable

from vlp.core.errors import VLPError
from vlp.core.fileio import verify_sha256_once, write_json_atomic

KINDS = ("tables", "prompts", "embeddings", "images", "results")  # results: vlp/experiments/results.py
EMBEDDINGS_FORMAT = 1  # WORK/embeddings/<lm>/: written by pipeline/cache.py, read by vlp/core/bank.py; bump when stored rows change meaning


def read_manifest(path: str | os.PathLike, kind: str, formats: int | Iterable[int] | None, rebuild: str,
                  required: bool = True, missing: str | None = None) -> dict | None:
    """Parse `path` -> dict, checked for its kind and format version.

    `formats=None` accepts any format (a reader that needs only the recorded checksums).
    `rebuild` is the command (or action) that makes a good one, named in every error. A missing
    file is a VLPError (`missing` says what that means; default "missing") or, with
    `required=False`, None. Unreadable, not JSON, not an object, another kind, or a format this
    version does not read: a one-line VLPError naming the file and `rebuild`.
    """
    path = Path(path)
    if kind not in KINDS:
        raise ValueError(f"unknown manifest kind {kind!r} (kinds: {KINDS})")
    fmts = None if formats is None else (formats,) if isinstance(formats, int) else tuple(formats)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        if not required:
            return None
        raise VLPError(f"{path}: {missing or 'missing'}; {rebuild}") from None
    except OSError as e:
        raise VLPError(f"{path}: unreadable ({e}); {rebuild}") from None
    try:
        m = json.loads(text)
    except ValueError as e:
        raise VLPError(f"{path}: not valid JSON ({e}); {rebuild}") from None
    if not isinstance(m, dict):
        raise VLPError(f"{path}: not a manifest (a JSON {type(m).__name__}, expected an object); {rebuild}")
    if m.get("kind", kind) != kind:
        raise VLPError(f"{path}: a {m['kind']!r} manifest where a {kind!r} manifest belongs; {rebuild}")
    if fmts is not None and m.get("format") not in fmts:
        reads = " or ".join(map(str, fmts))
        raise VLPError(f"{path}: manifest format {m.get('format')!r}, this version reads format {reads}; {rebuild}")
    check_shard_list(m, path, rebuild)
    return m


def check_shard_list(m: dict, path, rebuild: str) -> None:
    """A manifest's `shards` (when present) is a list of objects, each with a `file` name (a plain
    name inside the folder), a `rows` count (an integer >= 0) and, where recorded, a `sha256` string:
    anything else is a one-line VLPError naming the file and the entry, not a traceback later."""
    if "shards" not in m:
        return
    shards = m["shards"]
    if not isinstance(shards, list):
        raise VLPError(f"{path}: field 'shards' is a JSON {type(shards).__name__}, expected a list; {rebuild}")
    for i, s in enumerate(shards):
        where = f"{path}: shards[{i}]"
        if not isinstance(s, dict):
            raise VLPError(f"{where} is a JSON {type(s).__name__}, expected an object; {rebuild}")
        f = s.get("file")
        if not isinstance(f, str) or not f or "/" in f or "\\" in f or f in (".", ".."):
            raise VLPError(f"{where}: field 'file' is {f!r}, expected a file name in the folder; {rebuild}")
        r = s.get("rows")
        if not isinstance(r, int) or isinstance(r, bool) or r < 0:
            raise VLPError(f"{where}: field 'rows' is {r!r}, expected an integer >= 0; {rebuild}")
        if "sha256" in s and not isinstance(s["sha256"], str):
            raise VLPError(f"{where}: field 'sha256' is {s['sha256']!r}, expected a hex string; {rebuild}")


def write_manifest(path: str | os.PathLike, manifest: dict[str, Any], kind: str, indent: int | None = 2) -> dict:
    """Write `manifest` (with `kind` set) atomically: a temp file in the same folder, then `os.replace`.

    The commit marker: call it after every file it lists is in place. -> the dict written."""
    if kind not in KINDS:
        raise ValueError(f"unknown manifest kind {kind!r} (kinds: {KINDS})")
    if "format" not in manifest:
        raise ValueError("a manifest needs a 'format' version")
    out = {"format": manifest["format"], "kind": kind, **{k: v for k, v in manifest.items() if k != "kind"}}
    write_json_atomic(path, out, indent=indent)
    return out


def recorded_sha256(manifest: dict, manifest_path: str | os.PathLike, kind: str, file_name: str, rebuild: str) -> str:
    """The sha256 a parsed manifest records for one of its files: a `tables` manifest per table
    (`tables.<name>.sha256`, `<name>.parquet`), a `prompts` manifest for `prompts.parquet`
    (`sha256`). A manifest that lists no such file, or no sha256 for it, is a VLPError naming it."""
    mp = Path(manifest_path)
    try:
        if kind == "tables":
            entry = manifest["tables"][Path(file_name).stem]
            if entry.get("file", file_name) != file_name:
                raise KeyError(file_name)
            sha = entry["sha256"]
        elif kind == "prompts":
            sha = manifest["sha256"]
        else:
            raise ValueError(f"recorded_sha256: no per-file sha256 in a {kind!r} manifest")
    except (KeyError, TypeError, AttributeError):
        raise VLPError(f"{mp}: records no sha256 for {file_name} (a damaged or hand-made manifest); {rebuild}") from None
    if not isinstance(sha, str) or len(sha) != 64:
        raise VLPError(f"{mp}: the sha256 it records for {file_name} is not a sha256 ({sha!r}); {rebuild}")
    return sha


def verify_listed_file(path: str | os.PathLike, kind: str, rebuild: str, what: str | None = None,
                       remember: bool = True) -> bool:
    """Full sha256 check of `path` against the `manifest.json` beside it (once per process per file
    state, or every time with `remember=False`: `vlp.fileio.verify_sha256_once`). -> True when hashed now."""
    p = Path(path)
    mpath = p.parent / "manifest.json"
    m = read_manifest(mpath, kind, None, rebuild, missing=f"missing, so {p.name} is not committed")
    return verify_sha256_once(p, recorded_sha256(m, mpath, kind, p.name, rebuild), rebuild, what or f"{kind} file",
                              remember=remember)
