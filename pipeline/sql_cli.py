"""`python cli.py sql --work WORK "SELECT ..." [--format table|csv|json|parquet] [--out FILE]`

Runs one read-only DuckDB query over the views samples, agents, lanes, cameras, prompts,
embeddings and results of WORK (pipeline/sql.py); `results` also reads the per-sample
evaluation results under each `--results DIR` (run or experiment folders). Output: an aligned table by default; csv / json to
stdout or --out; parquet needs --out (`--out -`: stdout). SQL errors print DuckDB's message, exit 2.
`--out` is written atomically and must be a new path or a regular file: a device, a named pipe,
a symbolic link or a folder is refused (write to stdout with `--out -` and redirect, to fill one).
A query is refused while a file of a view it names does not verify (tables, prompts and shards:
sha256 against their manifests; results: Parquet page CRCs; `--no-verify` skips the check).
`--timeout SECONDS` bounds the query and the writing of its output (rows are streamed), and
Ctrl-C / SIGTERM stop it within a second. `--threads` is at most 4 per CPU; DuckDB's memory is
bounded by `--memory-limit` (default 50% of the machine's).
Examples: docs/sql-examples.md.
"""
from __future__ import annotations
from pipeline.sql import check_memory_limit, check_out, check_threads, run_to_output


def add_arguments(parser) -> None:
    parser.add_argument("query", help='one SQL statement, e.g. "SELECT kind, count(*) FROM prompts GROUP BY kind"')
    parser.add_argument("--work", required=True, help="work folder (WORK/tables, WORK/prompts, WORK/embeddings)")
    parser.add_argument("--format", default="table", choices=("table", "csv", "json", "parquet"),
                        help="output format (default: an aligned table)")
    parser.add_argument("--out", default=None, help="write to FILE (atomically) instead of stdout; not inside WORK, "
                                                    "and not a device, pipe, link or folder ('-': stdout)")
    parser.add_argument("--threads", type=int, default=None,
                        help="DuckDB threads (default: all cores; at most 4 per CPU)")
    parser.add_argument("--memory-limit", default="50%", metavar="SIZE",
                        help="DuckDB's memory limit, e.g. 4GB, 512MiB or 25%% of the machine's memory (default 50%%); "
                             "past it, sorts and joins spill to a private temp folder or the query stops")
    parser.add_argument("--results", action="append", default=[], metavar="DIR",
                        help="also read eval-*.samples.parquet under DIR into the results view (repeatable; "
                             "WORK itself is always searched)")
    parser.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                        help="stop the query and the writing of its output after this many seconds (exit 2); "
                             "Ctrl-C stops it at any time")
    parser.add_argument("--no-verify", action="store_true",
                        help="skip the check of the view files (sha256 of tables, prompts, shards; page CRCs of "
                             "results); a warning says so")


def _exit_on_sigterm() -> None:
    """SIGTERM unwinds like Ctrl-C (the query is interrupted, the temp folder removed), exit 143."""
    import signal
    import threading

    def stop(signum, frame):
        raise SystemExit(128 + signum)

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)


def run(args) -> int:
    check_out(args.out, args.work)  # refuse a bad --out, --threads or --memory-limit before running the query
    check_threads(args.threads)
    check_memory_limit(args.memory_limit)
    _exit_on_sigterm()
    run_to_output(args.work, args.query, args.format, out=args.out, threads=args.threads, timeout=args.timeout,
                  verify=not args.no_verify, results=args.results, memory_limit=args.memory_limit)
    return 0
