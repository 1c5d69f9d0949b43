"""The embedding cache `WORK/embeddings/<lm>/`: Parquet shards + `manifest.json` (docs/contracts.md).

Layout and guarantees:
- `part-NNNNN.parquet`: columns `text_hash` (string), `embedding` (fixed_size_list<float16|float32>[D]),
  `n_tokens` (int32, tokens before truncation incl. start/end), `truncated` (bool). zstd, no dictionary
  on `embedding`, row groups of <= 65,536 rows, page checksums, plain encoding (no BYTE_STREAM_SPLIT:
  DuckDB cannot read it). The cache key is in each shard's schema metadata (`vlp.cache_key`).
- `manifest.json` is the commit marker: only shards it lists are committed. A run writes a shard
  (temp name, then `os.replace`) and then rewrites the manifest (also atomically), every
  `commit_every` rows, so `kill -9` loses at most one uncommitted shard and a rerun redoes only that.
  Files named `part-*` that the manifest does not list are leftovers of a killed run and are removed.
- The cache key is `fingerprint(format, lm, spec, weights sha256, stored dtype, compute dtype)`, plus
  the tokenizer's sha256 when an HF directory's own tokenizer replaces the built-in one.
  A run whose key differs from the manifest's is refused (never mixed); `--rebuild` discards the cache.
- Locking: a run holds `run-<I>of<N>.lock` (an `fcntl.flock`, with its pid written inside) for its
  whole life; shard runs `I/N` of the same `N` may run side by side, anything else is refused.
  A lock file left by a dead pid (kill -9) is taken over. The short `manifest.lock` flock serialises
  shard commits, so N shard runs merge into one manifest; their texts are disjoint by construction.
- Integrity: on every run each listed shard's sha256 (and cache key) is checked; a truncated or
  corrupt shard is reported by name, and `--repair` drops it so its texts are embedded again.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vlp.core.errors import VLPError
from vlp.core.log import get_logger
from vlp.core.manifest import EMBEDDINGS_FORMAT, read_manifest, write_manifest
from data.io import canonical_json, fingerprint, sha256_file, write_parquet_atomic
from vlp.core.fileio import read_parquet, read_parquet_schema

FORMAT = EMBEDDINGS_FORMAT  # vlp/core/manifest.py: bump it there when the meaning of stored rows changes
ROW_GROUP = 65536
MANIFEST = "manifest.json"
_PART = re.compile(r"^part-(\d{5,})\.parquet$")
_TMP = re.compile(r"\.tmp-(\d+)$")


def software_version() -> str:
    try:
        import importlib.metadata

        return importlib.metadata.version("vlp-toolkit")
    except Exception:  # noqa: BLE001
        return "unknown"


def pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def shard_of(text_hash: str, n: int) -> int:
    """Deterministic split of distinct texts: by their hash, independent of table order."""
    return int(text_hash[:15], 16) % n


def parse_shard(s: str | None) -> tuple[int, int]:
    if not s:
        return 0, 1
    m = re.fullmatch(r"(\d+)/(\d+)", s.strip())
    if not m or not (0 <= int(m.group(1)) < int(m.group(2))):
        raise VLPError(f"--shard {s!r}: expected I/N with 0 <= I < N, e.g. 0/4")
    return int(m.group(1)), int(m.group(2))


def launcher_shard(env=None) -> tuple[int, int, str] | None:
    """`(I, N, source)` from a launcher's environment, or None when not launched as one of many:
    torchrun (`RANK` / `WORLD_SIZE`), a SLURM job array (`SLURM_ARRAY_TASK_ID` - `SLURM_ARRAY_TASK_MIN`
    of `SLURM_ARRAY_TASK_COUNT`) or a multi-task SLURM step (`SLURM_PROCID` / `SLURM_NTASKS`, srun)."""
    env = os.environ if env is None else env

    def num(name):
        v = env.get(name)
        if v is None or v == "":
            return None
        try:
            return int(v)
        except ValueError:
            raise VLPError(f"launcher environment: {name}={v!r} is not an integer") from None

    for rank, world, source in (("RANK", "WORLD_SIZE", "torchrun"), ("SLURM_PROCID", "SLURM_NTASKS", "srun")):
        r, w = num(rank), num(world)
        if w is not None and w > 1:
            if r is None or not 0 <= r < w:
                raise VLPError(f"launcher environment: {rank}={env.get(rank)!r} is not in [0, {world}={w})")
            return r, w, f"{source} {rank}={r} {world}={w}"
    tid, count = num("SLURM_ARRAY_TASK_ID"), num("SLURM_ARRAY_TASK_COUNT")
    if tid is not None and count is not None and count > 1:
        lo = num("SLURM_ARRAY_TASK_MIN") or 0
        i = tid - lo
        if not 0 <= i < count:
            raise VLPError(f"launcher environment: SLURM_ARRAY_TASK_ID={tid} - SLURM_ARRAY_TASK_MIN={lo} "
                           f"is not in [0, SLURM_ARRAY_TASK_COUNT={count}) (use a contiguous array, e.g. --array=0-{count - 1})")
        return i, count, f"SLURM array task {i} of {count}"
    return None


@dataclass
class CacheKey:
    """The explicit inputs of the cache key (stored in the manifest, hashed into `key`)."""

    lm: str
    spec: dict
    weights: dict  # {"kind", "source", "sha256"}
    dtype: str  # stored: float16 | float32
    compute_dtype: str  # fp32 | bf16 | fp16
    tokenizer: dict | None = None  # lm_loading.tokenizer_info (None: controls); recorded in the manifest

    def inputs(self) -> dict:
        # The source path is not part of the key: the same bytes elsewhere are the same weights.
        out = {"format": FORMAT, "lm": self.lm, "spec": self.spec, "weights_sha256": self.weights["sha256"],
               "dtype": self.dtype, "compute_dtype": self.compute_dtype}
        if keyed_tokenizer_sha256(self.tokenizer) is not None:
            out["tokenizer_sha256"] = keyed_tokenizer_sha256(self.tokenizer)
        return out

    @property
    def key(self) -> str:
        return fingerprint(self.inputs())


def keyed_tokenizer_sha256(tokenizer: dict | None) -> str | None:
    """The tokenizer's part of the cache key: its sha256 when a weights directory's own tokenizer
    replaces our built-in one (`tokenizer_info`'s `replaces`), else None (not a key input, so every
    cache made before tokenizers were recorded keeps its key)."""
    return tokenizer["sha256"] if tokenizer and "replaces" in tokenizer else None


@dataclass
class Verified:
    rows: int = 0
    bad: list = field(default_factory=list)  # [(file, reason, rows)]


class EmbeddingCache:
    def __init__(self, root: str | os.PathLike, key: CacheKey):
        self.root = Path(root)
        self.key = key
        self._run_fd: int | None = None

    # ------------------------------------------------------------------ locking

    @contextlib.contextmanager
    def manifest_lock(self):
        """Short exclusive section around manifest reads-modify-writes (blocks until free)."""
        self.root.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.root / "manifest.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def _lock_path(self, i: int, n: int) -> Path:
        return self.root / f"run-{i}of{n}.lock"

    @staticmethod
    def _lock_pid(path: Path) -> int | None:
        try:
            txt = path.read_text().strip()
        except FileNotFoundError:
            return None
        return int(txt) if txt.isdigit() else None

    def acquire(self, shard: tuple[int, int] = (0, 1), exclusive: bool = False, log=None) -> None:
        """Take this run's lock; refuse (VLPError) when a conflicting run is alive.

        `exclusive` (rebuild / repair): no other run of any shard may be alive."""
        i, n = shard
        with self.manifest_lock():
            for other in sorted(self.root.glob("run-*.lock")):
                m = re.fullmatch(r"run-(\d+)of(\d+)\.lock", other.name)
                if not m or other == self._lock_path(i, n):
                    continue
                if not exclusive and int(m.group(2)) == n:
                    continue  # another shard of the same split: disjoint texts, allowed in parallel
                if self._held(other):
                    pid = self._lock_pid(other)
                    raise VLPError(
                        f"another embed (pid {pid}, shard {m.group(1)}/{m.group(2)}) is running on {self.root}; "
                        f"wait for it to finish" + (" before --repair/--rebuild" if exclusive else
                                                    f" or run the other shards of --shard ?/{m.group(2)}")
                    )
            path = self._lock_path(i, n)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                pid = self._lock_pid(path)
                raise VLPError(
                    f"another embed (pid {pid}) is already running on {self.root}"
                    + (f" for shard {i}/{n}" if n > 1 else "") + f" (lock {path.name}); wait for it or stop it"
                ) from None
            old = self._lock_pid(path)
            if old and old != os.getpid():
                (log or get_logger(__name__).info)(f"taking over stale lock {path.name} of pid {old} (not running)")
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            os.fsync(fd)
            self._run_fd = fd

    @staticmethod
    def _held(path: Path) -> bool:
        try:
            fd = os.open(path, os.O_RDWR)
        except FileNotFoundError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        else:
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        finally:
            os.close(fd)

    def release(self) -> None:
        if self._run_fd is not None:
            os.ftruncate(self._run_fd, 0)  # a clean exit leaves no pid behind
            fcntl.flock(self._run_fd, fcntl.LOCK_UN)
            os.close(self._run_fd)
            self._run_fd = None

    # ------------------------------------------------------------------ manifest

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def read_manifest(self) -> dict | None:
        return read_manifest(self.manifest_path, "embeddings", FORMAT, "run with --rebuild", required=False)

    def new_manifest(self) -> dict:
        k = self.key
        dim = k.spec["dim"]
        return {
            "format": FORMAT, "lm": k.lm, "cache_key": k.key, "spec": k.spec, "weights": k.weights,
            "dim": dim, "dtype": k.dtype, "compute_dtype": k.compute_dtype, "pooling": k.spec["pooling"],
            "normalize": k.spec["normalize"], "max_length": k.spec["max_length"], "software": software_version(),
            "rows": 0, "shards": [], **({"tokenizer": k.tokenizer} if k.tokenizer is not None else {}),
        }

    def check_key(self, manifest: dict | None) -> None:
        """Refuse a cache built from different inputs, naming what differs."""
        if manifest is None or manifest.get("cache_key") == self.key.key:
            return
        ours = self.key
        diffs = []
        if manifest.get("weights", {}).get("sha256") != ours.weights["sha256"]:
            diffs.append(f"weights sha256 {manifest.get('weights', {}).get('sha256', '?')[:12]} ("
                         f"{manifest.get('weights', {}).get('source')}) vs {ours.weights['sha256'][:12]} ({ours.weights['source']})")
        for f in sorted(set(manifest.get("spec", {})) | set(ours.spec)):
            if manifest.get("spec", {}).get(f) != ours.spec.get(f):
                diffs.append(f"spec.{f} {manifest.get('spec', {}).get(f)!r} vs {ours.spec.get(f)!r}")
        theirs_tok, ours_tok = manifest.get("tokenizer") or {}, ours.tokenizer or {}
        if keyed_tokenizer_sha256(theirs_tok) != keyed_tokenizer_sha256(ours_tok):
            said = lambda t: (f"{t['name']} of {t['source']}" if t.get("kind") == "hf-dir"  # noqa: E731
                              else f"built-in {t.get('name', '')}".strip())
            diffs.append(f"tokenizer {said(theirs_tok)} vs {said(ours_tok)}")
        for f in ("dtype", "compute_dtype"):
            if manifest.get(f) != getattr(ours, f):
                diffs.append(f"{f} {manifest.get(f)!r} vs {getattr(ours, f)!r}")
        raise VLPError(
            f"cache {self.root} was built with different inputs ({'; '.join(diffs) or 'cache key'}); "
            "refusing to mix them: rerun with the same options, or pass --rebuild to discard this cache"
        )

    # ------------------------------------------------------------------ integrity

    def verify(self, manifest: dict | None) -> Verified:
        """Check every listed shard: present, sha256 as recorded, same cache key."""

        v = Verified()
        for s in (manifest or {}).get("shards", []):
            p = self.root / s["file"]
            if not p.is_file():
                v.bad.append((s["file"], "missing", s["rows"]))
                continue
            if sha256_file(p) != s["sha256"]:
                v.bad.append((s["file"], f"sha256 mismatch (truncated or corrupt; {p.stat().st_size} bytes)", s["rows"]))
                continue
            meta = read_parquet_schema(p).metadata or {}
            if meta.get(b"vlp.cache_key", b"").decode() != self.key.key:
                v.bad.append((s["file"], "cache key in its metadata differs from the manifest's", s["rows"]))
                continue
            v.rows += s["rows"]
        return v

    def drop_shards(self, files: list[str]) -> dict:
        """Remove shards from the manifest (written first), then delete their files."""
        with self.manifest_lock():
            m = self.read_manifest()
            m["shards"] = [s for s in m["shards"] if s["file"] not in set(files)]
            m["rows"] = sum(s["rows"] for s in m["shards"])
            write_manifest(self.manifest_path, m, "embeddings")
            for f in files:
                with contextlib.suppress(FileNotFoundError):
                    (self.root / f).unlink()
        return m

    def rebuild(self) -> None:
        """Discard the whole cache: the manifest first (uncommits everything), then the shards."""
        with self.manifest_lock():
            with contextlib.suppress(FileNotFoundError):
                self.manifest_path.unlink()
            for p in self.root.glob("part-*"):
                p.unlink()

    def clean_leftovers(self) -> list[str]:
        """Delete uncommitted `part-*` files (not in the manifest) and temp files of dead pids."""
        removed = []
        with self.manifest_lock():
            m = self.read_manifest() or {"shards": []}
            listed = {s["file"] for s in m["shards"]}
            for p in self.root.iterdir():
                t = _TMP.search(p.name)
                if t and not pid_alive(int(t.group(1))):
                    p.unlink()
                    removed.append(p.name)
                elif _PART.match(p.name) and p.name not in listed:
                    p.unlink()
                    removed.append(p.name)
        return removed

    def committed_hashes(self, manifest: dict | None) -> set[str]:

        seen: set[str] = set()
        total = 0
        for s in (manifest or {}).get("shards", []):
            col = read_parquet(self.root / s["file"], columns=["text_hash"]).column(0).to_pylist()
            total += len(col)
            seen.update(col)
        if len(seen) != total:
            raise VLPError(f"cache {self.root}: {total - len(seen)} text_hash values appear in more than one row; "
                           "run with --rebuild")
        return seen

    # ------------------------------------------------------------------ writing

    def _table(self, hashes, emb: np.ndarray, n_tokens, truncated):
        import pyarrow as pa

        np_dtype = np.float16 if self.key.dtype == "float16" else np.float32
        flat = pa.array(np.ascontiguousarray(emb, dtype=np_dtype).reshape(-1))
        table = pa.table(
            {
                "text_hash": pa.array(list(hashes), pa.string()),
                "embedding": pa.FixedSizeListArray.from_arrays(flat, emb.shape[1]),
                "n_tokens": pa.array(np.asarray(n_tokens, dtype=np.int32)),
                "truncated": pa.array(np.asarray(truncated, dtype=bool)),
            }
        )
        meta = {"vlp.cache_key": self.key.key, "vlp.lm": self.key.lm, "vlp.format": str(FORMAT),
                "vlp.key_inputs": fingerprint_inputs_json(self.key.inputs())}
        return table.replace_schema_metadata(meta)

    def commit(self, hashes, emb: np.ndarray, n_tokens, truncated) -> dict:
        """Write one shard and commit it in the manifest. Returns the shard entry."""
        if len(hashes) == 0:
            return {}
        table = self._table(hashes, emb, n_tokens, truncated)
        with self.manifest_lock():
            m = self.read_manifest() or self.new_manifest()
            self.check_key(m)
            used = [int(_PART.match(s["file"]).group(1)) for s in m["shards"] if _PART.match(s["file"])]
            used += [int(g.group(1)) for p in self.root.iterdir() if (g := _PART.match(p.name))]
            name = f"part-{max(used, default=-1) + 1:05d}.parquet"
            path = self.root / name
            try:
                write_parquet_atomic(
                    path, table, compression="zstd", row_group_size=ROW_GROUP,
                    use_dictionary=["n_tokens", "truncated"], write_page_checksum=True,
                    use_byte_stream_split=False, write_statistics=["text_hash", "n_tokens", "truncated"],
                )
                entry = {"file": name, "rows": table.num_rows, "sha256": sha256_file(path)}
                m["shards"].append(entry)
                m["rows"] = sum(s["rows"] for s in m["shards"])
                m["software"] = software_version()
                write_manifest(self.manifest_path, m, "embeddings")
            except OSError as e:
                with contextlib.suppress(FileNotFoundError):
                    if name not in {s["file"] for s in (self.read_manifest() or {"shards": []})["shards"]}:
                        path.unlink()
                what = "disk full" if e.errno == errno.ENOSPC else e.strerror or str(e)
                raise VLPError(f"writing {path}: {what}; nothing of this shard was committed, rerun to resume") from None
        return entry


def fingerprint_inputs_json(inputs: dict) -> str:
    return canonical_json(inputs)
