"""`python cli.py sql --work WORK "SELECT ..." [--format table|csv|json|parquet] [--out FILE]`

Runs one read-only DuckDB query over the views samples, agents, lanes, cameras, prompts,
embeddings and results of WORK (pipeline/sql.py); `results` also reads the per-sample
evaluation results under each `--results DIR` (run or experiment folders). Output: an aligned table by default; csv / json to
stdout or --out; parquet needs --out. SQL errors print DuckDB's message, exit 2.
A query is refused while a file of a view it names does not verify (tables, prompts and shards:
sha256 against their manifests; results: Parquet page CRCs; `--no-verify` skips the check); `--timeout SECONDS` bounds a query, and Ctrl-C / SIGTERM stop it within a second.
Examples: docs/sql-examples.md.
"""
from __future__ import annotations
from pipeline.sql import check_out, run_query, write_result


def add_arguments(parser) -> None:
    parser.add_argument("query", help='one SQL statement, e.g. "SELECT kind, count(*) FROM prompts GROUP BY kind"')
    parser.add_argument("--work", required=True, help="work folder (WORK/tables, WORK/prompts, WORK/embeddings)")
    parser.add_argument("--format", default="table", choices=("table", "csv", "json", "parquet"),
                        help="output format (default: an aligned table)")
    parser.add_argument("--out", default=None, help="write to FILE (atomically) instead of stdout; "
                                                    "not inside WORK")
    parser.add_argument("--threads", type=int, default=None, help="DuckDB threads (default: all cores)")
    parser.add_argument("--results", action="append", default=[], metavar="DIR",
                        help="also read eval-*.samples.parquet under DIR into the results view (repeatable; "
                             "WORK itself is always searched)")
    parser.add_argument("--timeout", type=float, default=None, metavar="SECONDS",
                        help="stop the query after this many seconds (exit 2); Ctrl-C stops it at any time")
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
    check_out(args.out, args.work)  # refuse a bad --out before running the query
    _exit_on_sigterm()
    table = run_query(args.work, args.query, threads=args.threads, timeout=args.timeout, verify=not args.no_verify,
                      results=args.results)
    write_result(table, args.format, out=args.out, work=args.work)
    return 0
