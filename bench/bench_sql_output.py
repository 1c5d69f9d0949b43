"""Benchmark `sql`'s output path: the whole result as one Arrow table then written (before issue 22)
against the result streamed from DuckDB in record batches and written as it comes (`run_to_output`,
what `cli.py sql` does now: the same bytes, and `--timeout` covers the writing). Not a test.

    nice .venv/bin/python bench/bench_sql_output.py                 # 5,000,000 rows, csv, 3 repeats
    nice .venv/bin/python bench/bench_sql_output.py --rows 1000000 --format json --repeat 5

Makes a 1-scene synthetic WORK (synth --no-images + build-tables) in a temp folder, then runs each
way in a fresh process (so peak RSS is that run's alone), the two interleaved, and prints the
medians of wall time and peak RSS side by side, their ratio, and whether the files are identical.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
QUERY = "SELECT range AS x, range * 0.5 AS y, repeat('a', 20) || range::VARCHAR AS s FROM range({rows})"

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[1])
from pipeline.sql import run_query, run_to_output, write_result
mode, work, query, fmt, out = sys.argv[2:7]
t = time.perf_counter()
if mode == "whole":
    write_result(run_query(work, query, threads=1), fmt, out=out)
else:
    run_to_output(work, query, fmt, out=out, threads=1)
print(json.dumps({"s": time.perf_counter() - t, "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=5_000_000)
    ap.add_argument("--format", default="csv", choices=("csv", "json", "parquet"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="vlp-bench-sql-") as tmp:
        tmp = Path(tmp)
        py = [sys.executable, str(REPO / "cli.py")]
        subprocess.run([*py, "-q", "synth", "--out", str(tmp / "d"), "--scenes", "1", "--no-images", "--quiet"],
                       check=True, cwd=REPO, capture_output=True)
        subprocess.run([*py, "-q", "build-tables", "--dataroot", str(tmp / "d"), "--work", str(tmp / "w"), "--quiet"],
                       check=True, cwd=REPO, capture_output=True)
        q = QUERY.format(rows=args.rows)
        res: dict = {"whole": [], "streamed": []}
        for _ in range(args.repeat):
            for mode in res:
                out = tmp / f"{mode}.{args.format}"
                p = subprocess.run([sys.executable, "-c", CHILD, str(REPO), mode, str(tmp / "w"), q, args.format,
                                    str(out)], check=True, capture_output=True, text=True, cwd=REPO)
                res[mode].append(json.loads(p.stdout.strip().splitlines()[-1]))
        same = (tmp / f"whole.{args.format}").read_bytes() == (tmp / f"streamed.{args.format}").read_bytes()
        size = (tmp / f"streamed.{args.format}").stat().st_size / 2**20
    med = {m: {k: statistics.median(r[k] for r in rs) for k in ("s", "rss_mib")} for m, rs in res.items()}
    print(f"{args.rows:,} rows -> {args.format} ({size:.0f} MiB), {args.repeat} runs each, medians; identical files: {same}")
    print(f"{'':10} {'wall s':>8} {'peak RSS MiB':>13}")
    for m, v in med.items():
        print(f"{m:10} {v['s']:8.2f} {v['rss_mib']:13.0f}")
    print(f"{'ratio':10} {med['streamed']['s'] / med['whole']['s']:8.2f}x {med['streamed']['rss_mib'] / med['whole']['rss_mib']:12.2f}x"
          "  (streamed / whole)")


if __name__ == "__main__":
    main()
