"""Read-only DuckDB SQL over a work folder: views `samples, agents, lanes, cameras, prompts,
embeddings` (see docs/sql-examples.md for worked examples).

- `samples`, `agents`, `lanes`, `cameras`: WORK/tables/<name>.parquet (docs/contracts.md).
- `prompts`: WORK/prompts/prompts.parquet.
- `embeddings`: the union over every WORK/embeddings/<lm>/manifest.json of the shards that
  manifest lists (only those: a shard not yet in a manifest is not committed), columns
  `text_hash, embedding (FLOAT[]), n_tokens, truncated, lm`. No cache is an empty view.
- `results`: every evaluation's per-sample results (`eval-*.samples.parquet`, written by
  `cli.py evaluate`) found under WORK (the baselines) and under each `results=` folder (run or
  experiment folders), one row per sample and step (`vlp/eval/evaluate.py: SAMPLE_RESULT_COLUMNS`)
  plus `file`. None found is an empty view.

Read-only guarantee: the database is in memory; only single read statements (SELECT / WITH /
FROM / DESCRIBE / SHOW / SUMMARIZE / EXPLAIN of those) are accepted, as DuckDB's own parser
classifies them; and before the query runs DuckDB's external file access is switched off
(`enable_external_access=false`, only the view files readable) and the configuration is
locked, so COPY ... TO, ATTACH, EXPORT, INSTALL or reading/writing any other file fail even if
a statement got through. DuckDB may spill to a private temp folder outside WORK, removed on
every exit (an error, Ctrl-C, SIGTERM, --timeout).

Integrity: DuckDB (2.0.1) does not check Parquet page CRCs, so before a query the files of every
view it names are checked here (`verify_view_files`): tables, prompts and embedding shards by
their sha256 against their manifests, per-sample results by every page's CRC; a file that does not
verify is refused with a message naming it and the command that repairs it. Nothing is remembered,
not even between two queries of one process: each query hashes what it reads. `verify=False`
(`sql --no-verify`) skips the check with a warning.

Stopping: the query runs in a worker thread while the main thread waits, so Ctrl-C (and
SIGTERM, and `timeout`) reach DuckDB's `interrupt()` within a fraction of a second.
`run_to_output` (the CLI) runs the query *and the writing of its output* in that worker: rows are
streamed from DuckDB in record batches and written as they come (csv, json, parquet; the aligned
table keeps its first 1,000 rows and counts the rest), so `timeout` bounds the whole command and
its memory stays that of a batch, not of the result.

Bounds: `threads` at most `max_threads()` (the CPU count x 4); DuckDB's `memory_limit` is set
(default `DEFAULT_MEMORY_LIMIT`, half the machine's memory; `sql --memory-limit 4GB` or `25%`), so a
large sort or join spills to the private temp folder instead of taking the machine.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from vlp.core.errors import VLPError
from vlp.core.fileio import STDOUT, atomic_path, check_output_file, parquet_writer
from vlp.core.log import get_logger
from vlp.core.fileio import read_parquet_schema, verify_parquet_pages, verify_sha256_once
from vlp.core.manifest import EMBEDDINGS_FORMAT, read_manifest, verify_listed_file

TABLES = ("samples", "agents", "lanes", "cameras")
VIEWS = TABLES + ("prompts", "embeddings", "results")
RESULT_GLOB = "eval-*.samples.parquet"  # vlp/eval/evaluate.py: samples_path
RESULT_COLUMNS = ("run VARCHAR, split VARCHAR, protocol VARCHAR, sample_token VARCHAR, scene_token VARCHAR, "
                  "scene_name VARCHAR, city VARCHAR, step INTEGER, t_s FLOAT, evaluated BOOLEAN, gt_valid BOOLEAN, "
                  "l2 FLOAT, col BOOLEAN, pred_col BOOLEAN, gt_col BOOLEAN, curb BOOLEAN, gt_curb BOOLEAN, file VARCHAR")
EMBEDDING_COLUMNS = "text_hash VARCHAR, embedding FLOAT[], n_tokens INTEGER, truncated BOOLEAN, lm VARCHAR"
BATCH_ROWS = 8192  # rows per record batch streamed from DuckDB to the output
READ_STATEMENTS = ("SELECT",)  # StatementType names accepted as they are (DESCRIBE/SHOW/SUMMARIZE parse as SELECT)


def _q(s: str) -> str:
    """SQL string literal."""
    return "'" + str(s).replace("'", "''") + "'"


@dataclass
class ViewFiles:
    """The files behind each view (what the query may read)."""

    tables: dict  # name -> Path
    prompts: Path | None
    embeddings: dict  # lm -> [Path] (shards listed in its manifest)
    shard_sha256: dict = field(default_factory=dict)  # shard Path -> sha256 its manifest records (None: none)

    def all_files(self) -> list[Path]:
        files = list(self.tables.values()) + ([self.prompts] if self.prompts else [])
        for shards in self.embeddings.values():
            files += shards
        return files


def _build_hint(work: Path) -> str:
    return f"python cli.py build-prompts --dataroot DATAROOT --work {work}"


def _is_file(p: Path) -> bool:
    """`p.is_file()`, but a symbolic-link loop or an unreadable path is an error naming it, not "missing"."""
    try:
        os.stat(p)
    except FileNotFoundError:
        return False
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise VLPError(f"{p}: symbolic link loop (the link points back to itself); replace it with the file") from None
        raise
    return p.is_file()


def find_view_files(work) -> ViewFiles:
    """Locate the view files under WORK; clear errors for a missing/empty WORK or missing tables."""
    work = Path(work)
    if not work.exists():
        raise VLPError(f"work folder {work} does not exist (build it with `{_build_hint(work)}`)")
    if not work.is_dir():
        raise VLPError(f"work folder {work} is not a folder")
    if not any(work.iterdir()):
        raise VLPError(f"work folder {work} is empty: run `{_build_hint(work)}` first")
    tdir = work / "tables"
    if not (tdir / "manifest.json").is_file():
        raise VLPError(f"{tdir / 'manifest.json'} not found: the derived tables are missing; run "
                       f"`python cli.py build-tables --dataroot DATAROOT --work {work}` (or build-prompts) first")
    tables = {}
    for name in TABLES:
        p = tdir / f"{name}.parquet"
        if not _is_file(p):
            raise VLPError(f"{p}: table {name!r} missing; rerun `python cli.py build-tables --dataroot DATAROOT "
                           f"--work {work} --force`")
        tables[name] = p
    prompts = work / "prompts" / "prompts.parquet"
    embeddings: dict = {}
    shard_sha256: dict = {}
    edir = work / "embeddings"
    if edir.is_dir():
        for mpath in sorted(edir.glob("*/manifest.json")):
            try:
                man = read_manifest(mpath, "embeddings", EMBEDDINGS_FORMAT,
                                    f"repair the cache with: {_repair_hint(work, mpath.parent.name)}")
                shards = [s["file"] for s in man.get("shards", [])]
                sums = [s.get("sha256") for s in man.get("shards", [])]
            except (OSError, ValueError, TypeError, KeyError) as e:
                raise VLPError(f"{mpath}: unreadable embedding manifest ({e})") from None
            lm = str(man.get("lm") or mpath.parent.name)
            paths = []
            for f, sha in zip(shards, sums):
                p = mpath.parent / f
                if not _is_file(p):
                    raise VLPError(f"{mpath}: lists shard {f} but {p} does not exist; repair the cache with: "
                                   f"{_repair_hint(work, lm)}")
                paths.append(p)
                shard_sha256[p] = sha
            if lm in embeddings:
                raise VLPError(f"{mpath}: lm {lm!r} also has another manifest under {edir}")
            embeddings[lm] = paths
    return ViewFiles(tables=tables, prompts=prompts if _is_file(prompts) else None, embeddings=embeddings,
                     shard_sha256=shard_sha256)


# ----------------------------------------------------------------------------- shard verification


def _repair_hint(work: Path, lm: str) -> str:
    return f"python cli.py embed --work {work} --lm {lm} --repair"


def verify_shards(files: ViewFiles, work) -> int:
    """Check every embedding shard's sha256 against its manifest; VLPError naming the first bad one.

    Hashed before every query (DuckDB checks nothing as it reads, so nothing is remembered, not even
    in this process): a byte that changed on disk since the last query, at the same size and mtime,
    is seen. -> shards hashed."""
    hashed = 0
    for lm, paths in files.embeddings.items():
        fix = f"repair the cache with: {_repair_hint(Path(work), lm)} (or query with --no-verify)"
        for p in paths:
            hashed += verify_sha256_once(p, files.shard_sha256.get(p), fix, "shard", remember=False)
    return hashed


def _mentions(sql: str, name: str, path: Path) -> bool:
    """Does the query name the view `name` or the file `path` (as a word or a path)? (a false yes
    only costs a check)"""
    return bool(re.search(rf"\b{re.escape(name)}\b", sql, re.IGNORECASE)) or path.name.lower() in sql.lower()


def verify_view_files(files: ViewFiles, result_files: list[Path], work, sql: str) -> int:
    """Before a query: check the files of every view the query names, since DuckDB (2.0.1) does not
    check Parquet page CRCs. Tables and prompts: their sha256 against their manifests (every query);
    shards: `verify_shards`; per-sample results (no manifest vouches for them): every page's
    CRC, read by pyarrow. VLPError naming the first file that does not verify. -> files checked now."""
    work = Path(work)
    n = 0
    tables_fix = f"rebuild with `python cli.py build-tables --dataroot DATAROOT --work {work} --force` (or query with --no-verify)"
    for name, p in files.tables.items():
        if _mentions(sql, name, p):
            n += verify_listed_file(p, "tables", tables_fix, f"table {name!r}", remember=False)
    if files.prompts is not None and _mentions(sql, "prompts", files.prompts):
        n += verify_listed_file(files.prompts, "prompts", f"rebuild it with `{_build_hint(work)}` (or query with "
                                "--no-verify)", "prompts table", remember=False)
    if files.embeddings and (re.search(r"embeddings", sql, re.IGNORECASE)):  # the view, or a shard's path
        n += verify_shards(files, work)
    if result_files and any(_mentions(sql, "results", p) for p in result_files):
        for p in result_files:
            verify_parquet_pages(p, fix="rerun the evaluation that wrote it (or query with --no-verify)")
            n += 1
    return n


_DUCK_SCALARS = {"float": "FLOAT", "double": "DOUBLE", "bool": "BOOLEAN", "int8": "TINYINT", "int16": "SMALLINT",
                 "int32": "INTEGER", "int64": "BIGINT", "uint8": "UTINYINT", "uint16": "USMALLINT",
                 "uint32": "UINTEGER", "uint64": "UBIGINT", "halffloat": "FLOAT"}


def _duck_array_type(t) -> str | None:
    """Arrow fixed_size_list (nested) -> DuckDB ARRAY type ('FLOAT[2][6]'), else None."""
    import pyarrow as pa

    if pa.types.is_fixed_size_list(t):
        inner = t.value_type
        base = _duck_array_type(inner) if pa.types.is_fixed_size_list(inner) else _DUCK_SCALARS.get(str(inner))
        return None if base is None else f"{base}[{t.list_size}]"
    if (pa.types.is_list(t) or pa.types.is_large_list(t)) and pa.types.is_fixed_size_list(t.value_type):
        inner = _duck_array_type(t.value_type)  # e.g. lanes.points: list<FLOAT[2]> -> FLOAT[2][]
        return None if inner is None else f"{inner}[]"
    return None


def _select_list(path: Path) -> str:
    """Columns of a Parquet file; fixed-size arrays (stored as lists) cast back to DuckDB ARRAY
    types from the file's Arrow schema, so `fut_traj` is FLOAT[2][6] as in docs/contracts.md."""
    try:
        schema = read_parquet_schema(path)
    except Exception as e:  # noqa: BLE001 - any unreadable footer
        raise VLPError(f"{path}: unreadable Parquet file ({(str(e).strip().splitlines() or [type(e).__name__])[0]})") from None
    cols = []
    for f in schema:
        name = '"' + f.name.replace('"', '""') + '"'
        duck = _duck_array_type(f.type)
        cols.append(f"CAST({name} AS {duck}) AS {name}" if duck else name)
    return ", ".join(cols) or "*"


def _embeddings_sql(embeddings: dict) -> str:
    parts = []
    for lm, paths in embeddings.items():
        if not paths:
            continue
        files = ", ".join(_q(p) for p in paths)
        parts.append(f"SELECT text_hash::VARCHAR AS text_hash, embedding::FLOAT[] AS embedding, "
                     f"n_tokens::INTEGER AS n_tokens, truncated::BOOLEAN AS truncated, {_q(lm)} AS lm "
                     f"FROM read_parquet([{files}])")
    if not parts:
        return (f"SELECT * FROM (SELECT NULL::VARCHAR AS text_hash, NULL::FLOAT[] AS embedding, "
                f"NULL::INTEGER AS n_tokens, NULL::BOOLEAN AS truncated, NULL::VARCHAR AS lm) WHERE false")
    return " UNION ALL ".join(parts)


def find_result_files(work: Path, folders=()) -> list[Path]:
    """Per-sample result files under WORK and each folder (recursively), each once; a missing folder is an error."""
    found = []
    for d in [Path(work), *map(Path, folders)]:
        if not d.is_dir():
            raise VLPError(f"--results {d}: no such folder (a run or experiment folder with eval-*.samples.parquet)")
        found += sorted(p.resolve() for p in d.rglob(RESULT_GLOB) if p.is_file())
    return list(dict.fromkeys(found))


def _results_sql(files: list[Path]) -> str:
    if not files:
        cols = ", ".join(f"NULL::{c.split()[1]} AS {c.split()[0]}" for c in RESULT_COLUMNS.split(", "))
        return f"SELECT * FROM (SELECT {cols}) WHERE false"
    return (f"SELECT * EXCLUDE (filename), filename AS file FROM read_parquet([{', '.join(_q(p) for p in files)}], "
            f"union_by_name = true, filename = true)")


DEFAULT_MEMORY_LIMIT = "50%"  # of the machine's memory (DuckDB's own default is 80 %)
THREADS_PER_CPU = 4  # sql --threads at most this many per CPU core
_MEMORY = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*(B|KB|MB|GB|TB|KiB|MiB|GiB|TiB|%)\s*$", re.IGNORECASE)


def max_threads() -> int:
    """The most DuckDB threads `sql` starts: the CPU count x THREADS_PER_CPU."""
    return (os.cpu_count() or 1) * THREADS_PER_CPU


def check_threads(threads) -> None:
    if threads is None:
        return
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1 or threads > max_threads():
        raise VLPError(f"--threads {threads}: must be an integer in [1, {max_threads()}] ({os.cpu_count() or 1} CPUs x "
                       f"{THREADS_PER_CPU}); more threads than that only wait for each other")


def check_memory_limit(limit) -> str | None:
    """'4GB', '512MiB', '25%' (of the machine's memory) -> the same, checked; None: DuckDB's default."""
    if limit is None:
        return None
    m = _MEMORY.match(str(limit))
    value = float(m.group(1)) if m else 0.0
    if not m or value <= 0 or (m.group(2) == "%" and value > 100):
        raise VLPError(f"--memory-limit {limit!r}: expected a size such as 4GB, 512MiB or 25% (of the machine's "
                       "memory, at most 100%)")
    return f"{m.group(1)}{m.group(2)}"


class ReadOnlySQL:
    """An in-memory DuckDB with the WORK views, locked so queries can only read.

    Use as a context manager; `query(sql, timeout=None)` -> pyarrow.Table. `verify=False` skips the
    check of the view files (`verify_view_files`), with a warning."""

    def __init__(self, work, threads: int | None = None, verify: bool = True, results=(),
                 memory_limit: str | None = DEFAULT_MEMORY_LIMIT):
        import duckdb

        check_threads(threads)
        memory_limit = check_memory_limit(memory_limit)
        self.work = Path(work)
        self.verify = verify
        self.files = find_view_files(self.work)
        self.result_files = find_result_files(self.work, results)
        self._tmp = tempfile.mkdtemp(prefix="vlp-sql-")
        self.con = None
        try:
            self.con = con = duckdb.connect(":memory:")
            for name, p in self.files.tables.items():
                con.execute(f"CREATE VIEW {name} AS SELECT {_select_list(p)} FROM read_parquet({_q(p)})")
            if self.files.prompts is not None:
                p = self.files.prompts
                con.execute(f"CREATE VIEW prompts AS SELECT {_select_list(p)} FROM read_parquet({_q(p)})")
            self._embeddings_error = None
            try:  # DuckDB reads the shards' footers here; a damaged one must not take the other views down
                con.execute(f"CREATE VIEW embeddings AS {_embeddings_sql(self.files.embeddings)}")
            except duckdb.Error as e:
                self._embeddings_error = str(e).splitlines()[0]
                con.execute(f"CREATE VIEW embeddings AS {_embeddings_sql({})}")
            con.execute(f"CREATE VIEW results AS {_results_sql(self.result_files)}")
            allowed = ", ".join(_q(p.resolve()) for p in self.files.all_files() + self.result_files)
            con.execute(f"SET temp_directory = {_q(self._tmp)}")
            if threads:
                con.execute(f"SET threads = {int(threads)}")
            if memory_limit:
                con.execute(f"SET memory_limit = {_q(memory_limit)}")
            con.execute(f"SET allowed_paths = [{allowed}]")
            con.execute("SET enable_external_access = false")
            con.execute("SET lock_configuration = true")
        except duckdb.Error as e:
            self.close()
            raise VLPError(f"{self.work}: could not open the views: {e}") from None
        except BaseException:  # Ctrl-C / SIGTERM while the views open: the temp folder goes too
            self.close()
            raise

    def close(self) -> None:
        try:
            if self.con is not None:
                self.con.close()
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def check(self, sql: str) -> None:
        """Accept exactly one read statement (DuckDB's parser decides); VLPError otherwise."""
        import duckdb

        try:
            stmts = self.con.extract_statements(sql)
        except duckdb.Error as e:
            raise VLPError(_duck_message(e)) from None
        if len(stmts) != 1:
            raise VLPError(f"sql: give exactly one statement (got {len(stmts)})")
        st = stmts[0]
        kind = st.type.name
        if kind == "EXPLAIN":  # EXPLAIN [ANALYZE] <statement>: the inner statement must be a read too
            inner = re.sub(r"^\s*explain\s+(analyze\s+)?", "", st.query, flags=re.IGNORECASE)
            try:
                inner_st = self.con.extract_statements(inner)
            except duckdb.Error as e:
                raise VLPError(str(e)) from None
            if len(inner_st) == 1 and inner_st[0].type.name in READ_STATEMENTS:
                return
            kind = "EXPLAIN " + (inner_st[0].type.name if inner_st else "?")
        elif kind in READ_STATEMENTS:
            return
        elif kind == "LOAD":  # DuckDB's parser files INSTALL under LOAD too: name the statement given
            kind = (st.query.split(None, 1) or ["LOAD"])[0].upper()
        raise VLPError(f"sql is read-only: {kind} statements are not allowed (use SELECT, WITH, DESCRIBE, "
                       "SHOW, SUMMARIZE or EXPLAIN)")

    def query(self, sql: str, timeout: float | None = None, consume=None):
        """Run one read statement -> pyarrow.Table; `timeout` seconds at most (VLPError past it).

        `consume(batches, stopped)`: instead of the table, hand the result to `consume` as an iterator of
        pyarrow RecordBatches, in the worker thread, under the same timeout and interrupts (`stopped()` is
        true once the query should stop); -> what `consume` returns."""
        import duckdb

        self.check(sql)
        if self.verify:
            verify_view_files(self.files, self.result_files, self.work, sql)
        if self.files.embeddings and re.search(r"embeddings", sql, re.IGNORECASE):  # the view, or a shard's path
            if self._embeddings_error is not None:  # unreadable although verified, or not verified
                lms = ", ".join(self.files.embeddings)
                raise VLPError(f"{self.work / 'embeddings'}: the shards of {lms} cannot be read "
                               f"({self._embeddings_error}); repair the cache with: "
                               f"{_repair_hint(self.work, lms if len(self.files.embeddings) == 1 else 'LM')}")
        if not self.verify:

            get_logger(__name__).warning("the files of the views were not verified (--no-verify): a corrupt table, "
                                         "prompts file, shard or result file gives wrong rows")
        try:
            return self._execute(sql, timeout, consume)
        except duckdb.CatalogException as e:
            msg = str(e)
            if self.files.prompts is None and re.search(r"\bprompts\b", msg):
                raise VLPError(f"{self.work / 'prompts' / 'prompts.parquet'} not found: run "
                               f"`{_build_hint(self.work)}` first") from None
            raise VLPError(msg) from None
        except duckdb.Error as e:
            raise VLPError(_duck_message(e)) from None

    def _execute(self, sql: str, timeout: float | None, consume=None):
        """The query (and `consume`, the writing of its output) in a worker thread; the main thread waits
        in short waits, so Ctrl-C, SIGTERM (a handler that raises) and the timeout reach `interrupt()` at
        once, not when DuckDB returns, and the output writer stops at its next batch."""
        import threading
        import time

        box: dict = {}
        stop = threading.Event()

        def batches(rel):
            reader = rel.to_arrow_reader(BATCH_ROWS)

            def each():
                for batch in reader:
                    if stop.is_set():
                        raise VLPError("sql: stopped")
                    yield batch

            return _Batches(reader.schema, each())

        def work() -> None:
            try:
                rel = self.con.sql(sql)
                if rel is None:  # a statement without a result
                    import pyarrow as pa

                    box["table"] = pa.table({}) if consume is None else consume(_Batches(pa.schema([]), ()),
                                                                                 stop.is_set)
                elif consume is None:
                    box["table"] = rel.to_arrow_table()
                else:
                    box["table"] = consume(batches(rel), stop.is_set)
            except BaseException as e:  # noqa: BLE001 - handed to the main thread
                box["error"] = e
            finally:
                done.set()

        # wait on an Event, not Thread.join: a KeyboardInterrupt inside join() can leave the thread
        # looking finished while DuckDB still runs, and closing a busy connection aborts the process
        done = threading.Event()
        th = threading.Thread(target=work, name="vlp-sql", daemon=True)
        deadline = None if timeout is None else time.monotonic() + timeout
        th.start()
        try:
            while not done.wait(0.05):
                if deadline is not None and time.monotonic() >= deadline:
                    raise VLPError(f"sql: the query ran past --timeout {timeout:g} s and was stopped")
        except BaseException:
            stop.set()
            give_up = time.monotonic() + 5.0  # a writer blocked on a pipe nobody reads never returns
            while not done.is_set() and time.monotonic() < give_up:  # DuckDB checks for the interrupt
                self.con.interrupt()  # often; repeat it if it came early
                done.wait(0.05)
            raise
        if "error" in box:
            raise box["error"]
        return box["table"]


def _duck_message(e) -> str:
    """DuckDB's message, except advice that cannot be followed here (SET is locked in sql)."""
    msg = str(e)
    if "max_expression_depth" in msg:
        return (re.sub(r"\s*Use \"?SET max_expression_depth.*$", "", msg)
                + " Simplify the query (nest fewer expressions); sql's configuration is locked, SET is not available.")
    return msg


def run_query(work, sql: str, threads: int | None = None, timeout: float | None = None, verify: bool = True,
              results=(), memory_limit: str | None = DEFAULT_MEMORY_LIMIT):
    """-> pyarrow.Table of the query's result (read-only; see ReadOnlySQL); `results`: folders searched for
    per-sample results."""
    with ReadOnlySQL(work, threads=threads, verify=verify, results=results, memory_limit=memory_limit) as db:
        return db.query(sql, timeout=timeout)


def run_to_output(work, sql: str, fmt: str = "table", out=None, threads: int | None = None,
                  timeout: float | None = None, verify: bool = True, results=(),
                  memory_limit: str | None = DEFAULT_MEMORY_LIMIT, stdout=None) -> int:
    """The query and the writing of its result (`write_batches`: streamed, atomic for a file) under one
    `timeout` and the same interrupts (`sql` on the command line). -> rows written."""
    if fmt not in FORMATS:
        raise VLPError(f"unknown --format {fmt!r} (formats: {', '.join(FORMATS)})")
    check_out(out, work)
    if fmt == "parquet" and out is None:
        raise VLPError("--format parquet needs --out FILE (or --out - for stdout)")
    with ReadOnlySQL(work, threads=threads, verify=verify, results=results, memory_limit=memory_limit) as db:
        return db.query(sql, timeout=timeout,
                        consume=lambda batches, stopped: write_batches(batches, fmt, out=out, work=work,
                                                                       stdout=stdout, stopped=stopped))


# ----------------------------------------------------------------------------- output formats


def _cell(v, max_list: int = 8) -> str:
    if v is None:
        return "NULL"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        s = format(v, ".6g")
        return s if any(c in s for c in ".eni") else s + ".0"  # 3.0, not 3
    if isinstance(v, (list, tuple)):
        items = [_cell(x, max_list) for x in v[:max_list]]
        more = f", ... ({len(v)} values)" if len(v) > max_list else ""
        return "[" + ", ".join(items) + more + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_cell(x, max_list)}" for k, x in v.items()) + "}"
    if isinstance(v, bytes):
        return v.hex()
    return str(v).replace("\n", "\\n")


def format_table(table, max_rows: int = 1000, total: int | None = None) -> str:
    """Aligned text table (numbers right-aligned), like DuckDB's CLI, plus a row count (`total`, when
    `table` holds only the first rows of the result)."""
    import pyarrow as pa

    n = table.num_rows if total is None else total
    if table.column_names == ["explain_key", "explain_value"]:  # EXPLAIN: print the plan as it is
        return "".join(f"{k}\n{v}\n" for k, v in zip(*(c.to_pylist() for c in table.columns)))
    shown = table.slice(0, max_rows) if n > max_rows else table
    names = table.column_names
    numeric = [pa.types.is_integer(f.type) or pa.types.is_floating(f.type) or pa.types.is_decimal(f.type)
               for f in table.schema]
    cols = [[_cell(v) for v in _tidy_float32(shown.column(i)).to_pylist()] for i in range(len(names))]
    widths = [max([len(h)] + [len(c) for c in col]) for h, col in zip(names, cols)]

    def line(cells):
        return "  ".join(c.rjust(w) if num else c.ljust(w) for c, w, num in zip(cells, widths, numeric)).rstrip()

    out = [line(names), line(["-" * w for w in widths])]
    out += [line([col[r] for col in cols]) for r in range(shown.num_rows)]
    tail = f"({n:,} row{'s' if n != 1 else ''}" + (f"; showing the first {max_rows:,}: use --format csv, json or "
                                                    "parquet with --out FILE for all" if n > max_rows else "") + ")"
    return "\n".join(out + [tail]) + "\n"


def _plain(v):
    if isinstance(v, float) and v != v:
        return None
    if isinstance(v, float) and v in (float("inf"), float("-inf")):
        return None
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, bytes):
        return v.hex()
    return v


def _tidy_float32(arr):
    """float32 values (also inside lists) -> float64 holding their shortest float32 repr, so text
    output prints 8.097105, not 8.097105026245117."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    t = arr.type
    if pa.types.is_float32(t):
        return pc.cast(pc.cast(arr, pa.string()), pa.float64())
    if pa.types.is_fixed_size_list(t) and arr.offset == 0:
        return pa.FixedSizeListArray.from_arrays(_tidy_float32(arr.values), t.list_size, mask=arr.is_null())
    if pa.types.is_list(t) and arr.offset == 0:
        return pa.ListArray.from_arrays(arr.offsets, _tidy_float32(arr.values), mask=arr.is_null())
    return arr


def _rows(table) -> list[dict]:
    import pyarrow as pa

    cols = [_tidy_float32(c) for c in table.columns]
    return pa.table(cols, names=table.column_names).to_pylist() if cols else []


def format_json(table) -> str:
    """A JSON array of row objects, one per line (NaN/inf as null)."""
    rows = [json.dumps(_plain(r), default=str, allow_nan=False) for r in _rows(table)]
    return "[" + ",\n".join(rows) + "]\n"


def format_csv(table, header: bool = True) -> bytes:
    """CSV with a header; nested values (lists, structs) written as JSON."""
    import io

    import pyarrow as pa
    import pyarrow.csv as pacsv

    cols = []
    for f, col in zip(table.schema, table.columns):
        col = _tidy_float32(col)
        if pa.types.is_nested(f.type) or pa.types.is_binary(f.type) or pa.types.is_large_binary(f.type):
            col = pa.array([None if v is None else json.dumps(_plain(v), default=str) for v in col.to_pylist()],
                           pa.string())
        cols.append(col)
    buf = io.BytesIO()
    pacsv.write_csv(pa.table(cols, names=table.column_names), buf,
                    write_options=pacsv.WriteOptions(include_header=header))
    return buf.getvalue()


FORMATS = ("table", "csv", "json", "parquet")


def check_out(out, work) -> None:
    """`--out`: `-` (or none) is stdout; a file inside WORK is refused (sql never writes under WORK), and so
    is a path that exists and is not a regular file (a device, pipe, link or folder: `vlp.core.fileio`)."""
    if out is None or str(out) == STDOUT:
        return
    check_output_file(out, "--out")
    if work is None:
        return
    o, w = Path(out).resolve(), Path(work).resolve()
    if o == w or w in o.parents:
        raise VLPError(f"--out {out} is inside the work folder {work}; sql never writes under WORK")


class _Batches:
    """An iterable of RecordBatches with the result's schema (what the writers read)."""

    def __init__(self, schema, batches):
        self.schema, self._batches = schema, batches

    def __iter__(self):
        return iter(self._batches)


def write_result(table, fmt: str, out=None, work=None, stdout=None) -> None:
    """Write a pyarrow Table to `out` (atomically) or stdout (`out` None or `-`). `out` under WORK is refused."""
    write_batches(_Batches(table.schema, table.to_batches()), fmt, out=out, work=work, stdout=stdout)


def write_batches(batches, fmt: str, out=None, work=None, stdout=None, stopped=lambda: False) -> int:
    """Write a result given as record batches (`batches.schema`, iterable) as they come: to `out`
    atomically (the temp file is removed if anything stops it), or to stdout when `out` is None or `-`.
    `stopped()` is checked between batches (VLPError when true). -> rows written."""
    import contextlib
    import sys

    if fmt not in FORMATS:
        raise VLPError(f"unknown --format {fmt!r} (formats: {', '.join(FORMATS)})")
    check_out(out, work)
    to_stdout = out is None or str(out) == STDOUT
    if fmt == "parquet" and out is None:
        raise VLPError("--format parquet needs --out FILE (or --out - for stdout)")

    def each():
        for b in batches:
            if stopped():
                raise VLPError("sql: stopped while writing the output")
            yield b

    with contextlib.ExitStack() as stack:
        if to_stdout:
            stream = stdout or sys.stdout
            stream.flush()
            sink = stream.buffer if hasattr(stream, "buffer") else _TextSink(stream)
        else:
            sink = stack.enter_context(open(stack.enter_context(atomic_path(out)), "wb"))
        n = _write_format(each(), batches.schema, fmt, sink)
        sink.flush()
    return n


class _TextSink:
    """A bytes sink over a text stream (a StringIO in tests)."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, data: bytes) -> None:
        self.stream.write(data.decode())

    def flush(self) -> None:
        self.stream.flush()


def _write_format(batches, schema, fmt: str, sink) -> int:
    import pyarrow as pa

    n = 0
    if fmt == "parquet":
        with parquet_writer(pa.PythonFile(sink, mode="w"), schema, compression="zstd") as w:
            for b in batches:
                w.write_batch(b)
                n += b.num_rows
        return n
    if fmt == "table":  # the aligned table shows the first rows; the rest are counted
        kept, max_rows = [], 1000
        for b in batches:
            if n < max_rows:
                kept.append(b.slice(0, max_rows - n))
            n += b.num_rows
        sink.write(format_table(pa.Table.from_batches(kept, schema), max_rows=max_rows, total=n).encode())
        return n
    first = True
    for b in batches:
        t = pa.Table.from_batches([b], schema)
        if fmt == "csv":
            sink.write(format_csv(t, header=first))
        else:
            rows = [json.dumps(_plain(r), default=str, allow_nan=False) for r in _rows(t)]
            if rows:
                sink.write((("[" if first else ",\n") + ",\n".join(rows)).encode())
                first = False
                n += len(rows)
            continue
        first = False
        n += b.num_rows
    if fmt == "csv" and first:
        sink.write(format_csv(pa.Table.from_batches([], schema), header=True))
    elif fmt == "json":
        sink.write(b"[]\n" if first else b"]\n")
    return n
