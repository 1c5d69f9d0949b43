"""The text bank: the cached LM embeddings of one prompt variant, loaded once into one tensor.

Stage two never runs the LM. At start-up `TextBank.load` joins
`WORK/prompts/prompts.parquet` (key -> text_hash) with the shards that
`WORK/embeddings/<lm>/manifest.json` commits (text_hash -> embedding) and builds

- `emb (M, D)`: one contiguous tensor, one row per *distinct* text needed, so equal rows mean
  identical texts (the contrastive losses use the row as the text id);
- a key -> row index, so `rows(keys)` turns prompt keys into int64 rows when the dataset
  index is built and a training step is integer indexing only (`bank.emb[rows]`).

Everything is checked before training starts: the manifest (format, LM id, dim, dtype, shard
files and row counts), every shard's sha256 against the manifest's (hashed in the same worker
thread that decodes the shard, so the bytes come from the page cache; `verify_sha256=False`
skips it, never the default; cost in `bench/bench_bank.py`), and that *every* needed text has an
embedding; otherwise a `VLPError` naming the file, with counts, example keys and the command that
repairs or makes the missing files. Never a zero vector, never a failure mid-epoch, never a bank
built from a shard whose bytes differ from the ones `embed` committed.

Only numpy and torch are imported at module level, and pyarrow (plus duckdb when it is
installed) inside `TextBank.load`: nothing from `data` or `pipeline`, never `transformers`. The
join is vectorised in Arrow (dictionary encoding + `index_in` hash lookups), so ~1M prompt keys
resolve in about a second; the shards are decoded by DuckDB when it is importable (much faster
than pyarrow on fixed-size float16 lists), else by pyarrow, two at a time (`bench/bench_bank.py`).

A bank exported to one file (`cli.py export-bank`, `vlp/core/bank_file.py`) loads with
`TextBank.from_file(path)`: numpy and torch only, its keys a numpy string array.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from vlp.core.bank_file import count_nonfinite_rows, read_bank_file
from vlp.core.contracts import prompt_key  # noqa: F401  (re-exported: `from vlp.core.bank import prompt_key`)
from vlp.core.errors import VLPError
from vlp.core.manifest import EMBEDDINGS_FORMAT as MANIFEST_FORMAT, read_manifest, verify_listed_file
from vlp.core.fileio import sha256_file
from vlp.core.log import progress as progress_bar
from vlp.core.fileio import read_parquet, read_parquet_metadata, read_parquet_schema

_DTYPES = {"float16": np.float16, "float32": np.float32}
_N_EXAMPLES = 5  # example keys shown in an error message


def _examples(values: Sequence[str]) -> str:
    shown = ", ".join(repr(v) for v in list(values)[:_N_EXAMPLES])
    return shown + (", ..." if len(values) > _N_EXAMPLES else "")


def _to_string_array(keys):
    import pyarrow as pa

    if isinstance(keys, pa.ChunkedArray):
        keys = keys.combine_chunks()
    if isinstance(keys, pa.Array):
        return keys.cast(pa.string()) if keys.type != pa.string() else keys
    if isinstance(keys, np.ndarray):
        keys = keys.tolist()
    return pa.array(list(keys), type=pa.string())


def default_reader() -> str:
    """The shard decoder `TextBank.load` uses by default: "duckdb" when it is importable, else "pyarrow"."""
    try:
        import duckdb  # noqa: F401
    except ImportError:
        return "pyarrow"
    return "duckdb"


def _read_shard(path: Path, dim: int, reader: str):
    """One shard -> (text_hash pyarrow string array (n,), embeddings numpy (n, D) float16 or float32)."""
    import pyarrow as pa

    if reader == "duckdb":
        import duckdb

        con = duckdb.connect()
        try:
            con.execute("SET threads = 1")  # one shard per thread; row order is the file's
            src = str(path).replace("'", "''")
            # float16 is exact in float32; DuckDB decodes the fixed-size list much faster than pyarrow
            t = con.sql(f"SELECT text_hash, CAST(embedding AS FLOAT[{dim}]) AS e FROM read_parquet('{src}')").to_arrow_table()
        finally:
            con.close()
        col = t.column("e").combine_chunks()
    else:

        t = read_parquet(path, columns=["text_hash", "embedding"])
        col = t.column("embedding").combine_chunks()
    if col.null_count:
        raise VLPError(f"{path}: column 'embedding' has {col.null_count} null rows")
    vals = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), dim)  # (n, D)
    return t.column("text_hash").combine_chunks().cast(pa.string()), vals


def corrupt_shard(path: Path, why: str, repair: str) -> VLPError:
    """The one message of a shard that does not verify: the file, what is wrong, the repair command."""
    return VLPError(f"{path}: {why} (corrupt, truncated or replaced shard); repair the cache with: {repair}")


def verify_shard(path: Path, entry: dict, repair: str) -> None:
    """Raise `corrupt_shard` unless `path`'s sha256 is the manifest entry's."""
    if "sha256" not in entry:
        raise corrupt_shard(path, "the manifest records no sha256 for it", repair)
    if sha256_file(path) != entry["sha256"]:
        raise corrupt_shard(path, "sha256 does not match the manifest's", repair)


def _copy_shard(path: Path, dim: int, reader: str, expect_hash, sel: np.ndarray, out: np.ndarray, at: int,
                entry: dict | None = None, repair: str = "") -> None:
    """Verify one shard (when `entry`, the manifest's record, is given), read it and copy its rows `sel`
    into `out[at : at + len(sel)]` (runs in a worker thread)."""
    import pyarrow.compute as pc

    if entry is not None:
        verify_shard(path, entry, repair)
    if not len(sel):
        return
    try:
        shard_hash, vals = _read_shard(path, dim, reader)
    except VLPError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged file seen only when verification is off
        raise corrupt_shard(path, f"cannot be decoded ({type(e).__name__}: {str(e).splitlines()[0]})", repair) from None
    if len(shard_hash) != len(expect_hash) or not pc.all(pc.equal(shard_hash, expect_hash)).as_py():
        raise VLPError(f"{path}: shard changed while the text bank was loading; rerun")
    block = out[at : at + len(sel)]  # (k, D)
    block[:] = vals if len(sel) == len(vals) else vals[sel]
    n_bad = count_nonfinite_rows(block)
    if n_bad:  # embed never commits one: only damaged bytes (read without verification) give this
        raise corrupt_shard(path, f"{n_bad} embedding row(s) hold NaN or inf", repair)


def _run_parallel(jobs: list, workers: int, bar=None) -> None:
    """Run `(fn, *args)` jobs on `workers` threads (the decoders and numpy copies release the GIL)."""
    if workers <= 1 or len(jobs) <= 1:
        for fn, *args in jobs:
            fn(*args)
            if bar is not None:
                bar.update(1)
        return
    from concurrent.futures import ThreadPoolExecutor, as_completed

    with ThreadPoolExecutor(max_workers=workers) as ex:
        futures = [ex.submit(fn, *args) for fn, *args in jobs]
        try:
            for f in as_completed(futures):
                f.result()
                if bar is not None:
                    bar.update(1)
        except BaseException:
            for f in futures:
                f.cancel()
            raise


def sample_negatives(pool, exclude, k: int, generator=None):
    """`k` rows drawn uniformly without replacement from `pool (R,)` minus `exclude` (torch int64
    tensors, e.g. a paradigm's bank rows and the batch's positive rows): extra negatives for the VLP
    losses. Rows are per distinct text, so no drawn row is a text identical to a positive. Fewer
    than `k` candidates: all of them. Returns `(K,) int64` on the pool's device."""
    import torch

    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if len(exclude):  # pool minus exclude by a sorted search (torch.isin is torch >= 1.10; hosts pin 1.9)
        ex = torch.unique(exclude.to(pool.device))  # (E,) sorted
        hit = ex[torch.searchsorted(ex, pool).clamp(max=len(ex) - 1)] == pool  # (R,)
        cand = pool[~hit]  # (R',)
    else:
        cand = pool
    if len(cand) <= k:
        return cand
    pick = torch.randperm(len(cand), generator=generator, device="cpu")[:k].to(pool.device)
    return cand[pick]  # (k,)


def negative_seed(seed: int, step: int, rank: int, paradigm: str) -> int:
    """The seed of the generator that draws step `step`'s extra negatives of `paradigm` on `rank`: a
    function of (train.seed, step, rank, loss) only, so the negatives do not depend on the global RNG
    (dropout, the val pass), a rerun or `--resume` draws the same ones, and every rank draws its own."""
    return ((int(seed) * 1_000_003 + int(step)) * 4096 + int(rank)) * 2 + (paradigm == "slp")


class NegativePool:
    """The texts one VLP loss draws its extra negatives (`vlp.negatives`) from: the distinct bank rows
    of the *training* samples' prompts of that loss (never a val / test text), each with the scenes it
    occurs in.

    `draw(rows, scenes, k, generator)`: `k` rows uniformly without replacement from the pool minus
    - the batch's own texts `rows` (a bank row is one distinct text, so no negative is a text identical
      to a positive), and
    - every text of the batch's `scenes`: neighbouring keyframes of one scene have near-identical
      prompts (the same command, a trajectory a few decimetres apart), false negatives that no feature
      can tell apart. A scene not in the pool (e.g. a val scene) excludes nothing.

    Built from `(row, scene)` pairs: `rows (P,) int64`, `scenes` (P,) scene names (str).
    """

    def __init__(self, rows, scenes):
        import torch

        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        scenes = np.asarray(scenes, dtype=str).reshape(-1)
        if len(rows) != len(scenes):
            raise ValueError(f"rows ({len(rows)}) and scenes ({len(scenes)}) must pair up")
        if len(rows) and rows.min() < 0:
            raise ValueError("rows must be bank rows (>= 0)")
        self.rows = torch.from_numpy(np.unique(rows))  # (R,) sorted distinct texts
        order = np.argsort(scenes, kind="stable")
        names, start = np.unique(scenes[order], return_index=True)
        bounds = np.append(start, len(order))
        self.scene_rows = {str(n): torch.from_numpy(np.unique(rows[order[bounds[i]:bounds[i + 1]]]))
                           for i, n in enumerate(names)}  # {scene: (r,) its distinct texts}

    @classmethod
    def from_items(cls, items, paradigm: str) -> "NegativePool":
        """The pool of `paradigm` (`alp` | `slp`) over dataset items (`vlp.model.data.SampleIndex`:
        `scene`, `slp_row` / `ego_row`, `fg_rows`, `lane_rows`)."""
        rows, scenes = [], []
        for it in items:
            r = ([it.slp_row] if paradigm == "slp" else [it.ego_row, *it.fg_rows.tolist(), *it.lane_rows.tolist()])
            r = [x for x in r if x >= 0]
            rows += r
            scenes += [it.scene] * len(r)
        return cls(rows, scenes)

    def __len__(self) -> int:
        return len(self.rows)

    def to(self, device) -> "NegativePool":
        self.rows = self.rows.to(device)
        self.scene_rows = {k: v.to(device) for k, v in self.scene_rows.items()}
        return self

    def excluded(self, rows, scenes=()):
        """`(E,)` the rows a batch with texts `rows` from `scenes` may not draw."""
        import torch

        rows = torch.as_tensor(rows, dtype=torch.long, device=self.rows.device).reshape(-1)
        more = [self.scene_rows[s] for s in dict.fromkeys(scenes) if s in self.scene_rows]
        return torch.cat([rows, *more]) if more else rows

    def draw(self, rows, scenes, k: int, generator=None):
        """`(K,) int64` extra negatives for a batch of texts `rows` from `scenes` (see the class doc)."""
        return sample_negatives(self.rows, self.excluded(rows, scenes), k, generator=generator)


class TextBank:
    """Embeddings of one LM and prompt variant: `emb (M, D)`, `dim`, `rows(keys)`.

    Build it with `TextBank.load(work, lm, ...)` (the embedding cache) or `TextBank.from_file(path)`
    (an exported bank file). Attributes: `emb` (torch tensor `(M, D)`), `dim`, `lm`, `variant`,
    `work` (None for a file), `source` (the bank file, None for a cache), `manifest` (the cache's
    parsed manifest.json; a file's provenance metadata), `keys` (the prompt keys it holds: a
    pyarrow string array from a cache, a numpy str array from a file), `key_rows (K,) int64`
    (their rows), `hashes` (`(M,)` the text_hash of each row, pyarrow or numpy like `keys`).
    """

    def __init__(self, emb, keys, key_rows: np.ndarray, hashes, lm: str, variant: str, work, manifest: dict,
                 source=None):
        self.emb = emb  # (M, D)
        self.keys = keys  # (K,) pyarrow string or numpy str
        self.key_rows = key_rows  # (K,) int64 into emb
        self.hashes = hashes  # (M,) pyarrow string or numpy str
        self.lm, self.variant, self.manifest = lm, variant, manifest
        self.work = None if work is None else Path(work)
        self.source = None if source is None else Path(source)
        self._dict: dict[str, int] | None = None  # built on the first small lookup
        self.targets = None  # a bank file's host ground truth (vlp.core.targets.BankTargets), when exported with it

    @classmethod
    def from_file(cls, path, dtype=None, expect_dim: int | None = None) -> "TextBank":
        """A bank exported by `cli.py export-bank` (`.safetensors` or `.npz`): `load_bank_file`."""
        return load_bank_file(path, dtype=dtype, expect_dim=expect_dim)

    # ------------------------------------------------------------------ properties
    @property
    def dim(self) -> int:
        return int(self.emb.shape[1])

    def __len__(self) -> int:
        return int(self.emb.shape[0])

    def __repr__(self) -> str:
        return f"TextBank(lm={self.lm!r}, variant={self.variant!r}, keys={len(self.keys)}, rows={len(self)}, dim={self.dim}, dtype={self.emb.dtype})"

    def to(self, device) -> "TextBank":
        """Move `emb` to a device (in place; returns self)."""
        self.emb = self.emb.to(device)
        return self

    def paradigm_rows(self, paradigm: str) -> np.ndarray:
        """`(R,) int64` distinct rows of `emb` holding texts of `paradigm` (`alp` | `slp`): the pool
        extra negatives of that loss are drawn from (`sample_negatives`)."""
        if isinstance(self.keys, np.ndarray):
            mask = np.char.startswith(self.keys, f"{paradigm}/")
        else:
            import pyarrow.compute as pc

            mask = pc.starts_with(self.keys, f"{paradigm}/").to_numpy(zero_copy_only=False)
        return np.unique(self.key_rows[mask])

    def key(self, paradigm: str, kind: str, token: str) -> str:
        """The key of a prompt of this bank's variant, e.g. `bank.key("alp", "fg", ann_token)`."""
        return prompt_key(paradigm, kind, self.variant, token)

    # ------------------------------------------------------------------ lookup
    def rows(self, keys: Iterable[str]) -> np.ndarray:
        """Prompt keys -> `(Q,) int64` rows of `emb`. Raises `VLPError` (counts, examples) if any is unknown.

        Resolve all of a dataset's keys in one call: large queries are one vectorised Arrow hash
        join (O(K + Q)); small ones use a key -> row dict built once on first use.
        """
        if isinstance(self.keys, np.ndarray):  # a bank file: numpy only, a key -> row dict
            ql = keys.to_pylist() if hasattr(keys, "to_pylist") else [str(k) for k in keys]
            return self._rows_by_dict(ql)
        import pyarrow.compute as pc

        q = _to_string_array(keys)
        n = len(q)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        if n * 8 >= len(self.keys):
            pos = pc.index_in(q, value_set=self.keys)  # (Q,) int32, null where unknown
            missing_mask = pos.is_null()
            n_missing = pc.sum(missing_mask).as_py() or 0
            if n_missing:
                self._raise_unknown(q.filter(missing_mask).to_pylist(), n)
            return self.key_rows[pos.to_numpy(zero_copy_only=False).astype(np.int64)]
        return self._rows_by_dict(q.to_pylist())

    def _rows_by_dict(self, ql: list) -> np.ndarray:
        if self._dict is None:
            self._dict = dict(zip(self.keys.tolist() if isinstance(self.keys, np.ndarray) else self.keys.to_pylist(),
                                  self.key_rows.tolist()))
        d = self._dict
        out = np.fromiter((d.get(k, -1) for k in ql), dtype=np.int64, count=len(ql))
        if (out < 0).any():
            self._raise_unknown([k for k, r in zip(ql, out) if r < 0], len(ql))
        return out

    def _raise_unknown(self, missing: list, n: int) -> None:
        other = sorted({str(k).split("/")[2] for k in missing if isinstance(k, str) and k.count("/") >= 3} - {self.variant})
        hint = f"; some are keys of variant(s) {other}, this bank holds variant {self.variant!r}" if other else ""
        if self.source is not None:
            split = self.manifest.get("split", "?") if isinstance(self.manifest, dict) else "?"
            raise VLPError(
                f"{len(missing)} of {n} prompt keys are not in the bank file {self.source} ({len(self.keys)} keys of "
                f"variant {self.variant!r}, split {split!r}, lm {self.lm!r}){hint}: e.g. {_examples(missing)}; "
                f"export the split and variant you train on (python cli.py export-bank --work WORK --lm {self.lm} "
                f"--variant {self.variant} --split SPEC --out FILE)"
            )
        raise VLPError(
            f"{len(missing)} of {n} prompt keys are not in the text bank ({len(self.keys)} keys of variant "
            f"{self.variant!r} from {self.work / 'prompts' / 'prompts.parquet'}, lm {self.lm!r}){hint}: "
            f"e.g. {_examples(missing)}; rebuild the prompts (python cli.py build-prompts ... --work {self.work} "
            f"--variants {self.variant}) and embed them (python cli.py embed --work {self.work} --lm {self.lm})"
        )

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(
        cls,
        work,
        lm: str,
        variant: str = "full",
        keys: Iterable[str] | None = None,
        dtype=None,
        verify_sha256: bool = True,
        expect_dim: int | None = None,
        progress: bool = True,
        reader: str | None = None,
    ) -> "TextBank":
        """Load the embeddings that `variant`'s prompts (or just `keys`) need from `lm`'s cache.

        work: the WORK folder; lm: the LM id (`WORK/embeddings/<lm>/`); variant: the prompt
        variant (`full`, `no-traj`, ...); keys: only these prompt keys (default: every prompt of
        the variant); dtype: torch dtype of `emb` (default float32; float16 halves the memory);
        verify_sha256: check each shard's sha256 against the manifest while it is read (default;
        False skips it, e.g. for a cache verified moments ago: see `bench/bench_bank.py` for the cost);
        expect_dim: fail unless the LM's dim is this (e.g. the checkpoint's text_dim);
        reader: "duckdb" (the default when duckdb is importable: decodes float16 list columns ~4x
        faster than pyarrow) or "pyarrow" (the default without duckdb); both give identical banks,
        two shards at a time.
        """
        reader = default_reader() if reader is None else reader
        if reader not in ("duckdb", "pyarrow"):
            raise ValueError(f"reader must be 'duckdb' or 'pyarrow', got {reader!r}")
        import pyarrow as pa
        import pyarrow.compute as pc
        import torch

        dtype = torch.float32 if dtype is None else dtype
        work = Path(work)
        prompts_path = work / "prompts" / "prompts.parquet"
        make_prompts = f"python cli.py build-prompts --dataroot DATAROOT --work {work} --variants {variant}"
        make_emb = f"python cli.py embed --work {work} --lm {lm}"
        repair = f"{make_emb} --repair"

        # ---- prompts of the variant: key -> text_hash
        if not prompts_path.exists():
            raise VLPError(f"no prompts table {prompts_path}; make it with: {make_prompts}")
        verify_listed_file(prompts_path, "prompts", f"rebuild it with: {make_prompts}", "prompts table")
        names = read_parquet_schema(prompts_path).names
        for col in ("key", "text_hash"):
            if col not in names:
                raise VLPError(f"{prompts_path}: prompts table has no column {col!r} (columns: {names})")
        cols = ["key", "text_hash"] + (["variant"] if "variant" in names else [])
        table = read_parquet(prompts_path, columns=cols, fix=f"rebuild it with: {make_prompts}")
        if "variant" in names:
            var_col = table.column("variant")
        else:  # the key's third field is the variant
            var_col = pc.list_element(pc.split_pattern(table.column("key"), "/"), 2)
        table = table.filter(pc.equal(var_col, variant))
        if table.num_rows == 0:
            have = sorted(v for v in pc.unique(var_col).to_pylist() if v is not None)
            raise VLPError(f"{prompts_path}: no prompts of variant {variant!r} (variants present: {have}); make them with: {make_prompts}")
        all_keys = table.column("key").combine_chunks().cast(pa.string())  # (K,)
        all_hash = table.column("text_hash").combine_chunks().cast(pa.string())  # (K,)
        if keys is not None:
            q = _to_string_array(keys)
            pos = pc.index_in(q, value_set=all_keys)
            if pos.null_count:
                missing = q.filter(pos.is_null()).to_pylist()
                raise VLPError(
                    f"{len(missing)} of {len(q)} requested prompt keys are not prompts of variant {variant!r} in "
                    f"{prompts_path}: e.g. {_examples(missing)}; make them with: {make_prompts}"
                )
            q = pc.unique(q)
            pos = pc.index_in(q, value_set=all_keys)
            all_keys, all_hash = q, pc.take(all_hash, pos)
        enc = pc.dictionary_encode(all_hash)  # distinct texts, in order of first use
        hashes = enc.dictionary  # (M,) distinct text_hash
        key_rows = enc.indices.to_numpy(zero_copy_only=False).astype(np.int64)  # (K,)
        M = len(hashes)

        # ---- the embedding cache of the LM
        cache = work / "embeddings" / lm
        manifest_path = cache / "manifest.json"
        what = "an unfinished embedding run (no manifest yet)" if cache.exists() else "no embedding cache"
        manifest = read_manifest(manifest_path, "embeddings", MANIFEST_FORMAT, f"make it with: {make_emb}",
                                 missing=f"{what} for lm {lm!r}")
        for field in ("format", "lm", "dim", "dtype", "shards"):
            if field not in manifest:
                raise VLPError(f"{manifest_path}: manifest has no field {field!r}")
        if manifest["lm"] != lm:
            raise VLPError(f"{manifest_path}: field 'lm' is {manifest['lm']!r}, expected {lm!r}")
        dim, cache_dtype = manifest["dim"], manifest["dtype"]
        if not isinstance(dim, int) or dim <= 0:
            raise VLPError(f"{manifest_path}: field 'dim' must be a positive int, got {dim!r}")
        if cache_dtype not in _DTYPES:
            raise VLPError(f"{manifest_path}: field 'dtype' is {cache_dtype!r}, expected one of {list(_DTYPES)}")
        if expect_dim is not None and dim != expect_dim:
            raise VLPError(f"lm {lm!r} has embedding dim {dim} ({manifest_path}) but {expect_dim} is expected (the checkpoint's text_dim); use the LM the run was trained with")
        value_type = pa.float16() if cache_dtype == "float16" else pa.float32()

        np_out = np.float16 if dtype == torch.float16 else np.float32
        shards = manifest["shards"]
        # cheap checks of every shard first (existence, footer, row count, column type); the sha256
        # is checked while the shard is read below, and first wherever a damaged file could mislead
        paths = []

        def verify_all() -> None:  # before blaming a missing text or an undecodable file on anything else
            if verify_sha256:
                for sh, path in zip(shards, paths):
                    verify_shard(path, sh, repair)

        for sh in shards:
            path = cache / sh["file"]
            if not path.exists():
                raise VLPError(f"{manifest_path}: shard {sh['file']} listed in the manifest is missing at {path}; repair: {repair}")
            try:
                meta = read_parquet_metadata(path)
            except (pa.ArrowException, OSError) as e:
                if isinstance(e, PermissionError):
                    raise
                if verify_sha256:
                    verify_shard(path, sh, repair)
                raise corrupt_shard(path, f"unreadable Parquet footer ({str(e).splitlines()[0]})", repair) from None
            if "rows" in sh and meta.num_rows != sh["rows"]:
                raise corrupt_shard(path, f"{meta.num_rows} rows, the manifest says {sh['rows']}", repair)
            schema = meta.schema.to_arrow_schema()
            for col in ("text_hash", "embedding"):
                if col not in schema.names:
                    raise VLPError(f"{path}: shard has no column {col!r}")
            typ = schema.field("embedding").type
            if not pa.types.is_fixed_size_list(typ) or typ.list_size != dim or typ.value_type != value_type:
                raise VLPError(f"{path}: column 'embedding' is {typ}, the manifest says fixed_size_list<{cache_dtype}>[{dim}]")
            paths.append(path)

        # the join, on the hashes alone (cheap to read): which shard row gives each needed text.
        # Rows of emb are numbered in shard order, so each shard fills one contiguous block.
        shard_hashes = []
        for sh, p in zip(shards, paths):
            try:
                shard_hashes.append(read_parquet(p, columns=["text_hash"]).column("text_hash").combine_chunks().cast(pa.string()))
            except (pa.ArrowException, OSError, VLPError) as e:  # VLPError: a page CRC that does not match
                if isinstance(e, PermissionError):
                    raise
                verify_all()
                raise corrupt_shard(p, f"column 'text_hash' cannot be decoded ({str(e).splitlines()[0]})", repair) from None
        sizes = np.array([len(h) for h in shard_hashes], dtype=np.int64)
        all_shard_hash = pa.chunked_array(shard_hashes, type=pa.string()) if shard_hashes else pa.chunked_array([], type=pa.string())
        pos = pc.index_in(all_shard_hash, value_set=hashes).combine_chunks() if len(all_shard_hash) else pa.array([], pa.int32())
        pos = pos.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)  # (R,) distinct-text index or -1
        cand = np.flatnonzero(pos >= 0)
        _, first = np.unique(pos[cand], return_index=True)  # a text in several shards (or twice): first seen wins
        take = np.sort(cand[first])  # global shard-row indices that become emb rows, in shard order
        row_of = np.full(M, -1, dtype=np.int64)  # distinct text -> row of emb
        row_of[pos[take]] = np.arange(len(take))
        if len(take) < M:  # fail before reading a single embedding
            verify_all()  # a damaged text_hash column looks like missing texts: name the shard instead
            missing = np.flatnonzero(row_of < 0)
            miss_keys = pc.filter(all_keys, pa.array(np.isin(key_rows, missing))).to_pylist()
            raise VLPError(
                f"{len(missing)} of {M} distinct texts ({len(miss_keys)} of {len(all_keys)} prompt keys of variant "
                f"{variant!r}) have no embedding in {cache} ({manifest.get('rows', '?')} rows in {len(shards)} shards): "
                f"e.g. {_examples(miss_keys)}; embed them with: {make_emb}"
            )

        out = np.empty((M, dim), dtype=np_out)  # (M, D)
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        starts = np.searchsorted(take, bounds)  # emb rows [starts[i], starts[i+1]) come from shard i
        jobs = []
        for i, path in enumerate(paths):
            sel = take[starts[i] : starts[i + 1]] - bounds[i]  # local rows of shard i, ascending
            entry = shards[i] if verify_sha256 else None  # every shard is verified, also one we take no row of
            if len(sel) or entry is not None:
                jobs.append((_copy_shard, path, dim, reader, shard_hashes[i], sel, out, int(starts[i]), entry, repair))
        bar = None
        if progress and len(jobs) >= 4:
            bar = progress_bar(total=len(jobs), desc=f"text bank {lm}/{variant}", unit="shard", leave=False)
        try:
            _run_parallel(jobs, workers=min(2, os.cpu_count() or 1), bar=bar)
        finally:
            if bar is not None:
                bar.close()

        order = np.empty(M, dtype=np.int64)
        order[row_of] = np.arange(M)
        hashes = pc.take(hashes, pa.array(order))  # (M,) text_hash of each row
        key_rows = row_of[key_rows]  # (K,)
        emb = torch.from_numpy(out)
        if emb.dtype != dtype:
            emb = emb.to(dtype)
        pa.default_memory_pool().release_unused()  # shard buffers go back to the OS, not just the pool
        return cls(emb, all_keys, key_rows, hashes, lm, variant, work, manifest)


EMBEDDINGS_RECORD = "embeddings.json"  # a run folder's record of the embedding cache it trained on


def embeddings_identity(manifest: dict) -> dict:
    """What names the embeddings a run trained on, from their cache's manifest: the LM and the cache key
    (pipeline/cache.py: the LM's weights and tokenizer, the compute and stored dtype, the pooling, ...; a
    control's key includes its source cache's), with the two dtypes spelled out for the error messages."""
    m = manifest if isinstance(manifest, dict) else {}
    return {"lm": m.get("lm"), "cache_key": m.get("cache_key"), "compute_dtype": m.get("compute_dtype"),
            "dtype": m.get("dtype")}


def same_embeddings(a: dict, b: dict) -> bool:
    return (a.get("lm"), a.get("cache_key")) == (b.get("lm"), b.get("cache_key"))


def describe_embeddings(e: dict) -> str:
    return (f"{e.get('lm')} cache {str(e.get('cache_key'))[:12]} (computed in {e.get('compute_dtype')}, "
            f"stored {e.get('dtype')})")


def load_bank_file(path, dtype=None, expect_dim: int | None = None) -> TextBank:
    """An exported bank file (`.safetensors` | `.npz`, `vlp/core/bank_file.py`) -> `TextBank` (numpy + torch only).

    dtype: torch dtype of `emb` (default float32); expect_dim: fail unless the bank's dim is this
    (e.g. the adapters' text_dim). A missing, truncated or foreign file, or one whose arrays
    disagree with each other or its metadata, is a VLPError naming the file and what is wrong.
    """
    import torch

    emb, keys, key_rows, hashes, meta, targets = read_bank_file(path, expect_dim=expect_dim)
    dtype = torch.float32 if dtype is None else dtype
    t = torch.from_numpy(np.ascontiguousarray(emb))  # (M, D)
    t = t.to(dtype) if t.dtype != dtype else t
    bank = TextBank(t, keys, key_rows, hashes, meta["lm"], meta["variant"], None, meta, source=Path(path))
    bank.targets = targets  # format 2 with export-bank --targets; else None
    return bank
