"""`python cli.py build-tables --dataroot D [--version V] --work W [--force]`

Derives WORK/tables/{samples,agents,lanes,cameras}.parquet (+ manifest.json, written last)
from a nuScenes-format dataroot. A rerun with unchanged inputs is a no-op that says so.
"""
from __future__ import annotations


def add_arguments(parser) -> None:
    parser.add_argument("--dataroot", required=True, help="nuScenes-format dataroot (holds <version>/ and maps/)")
    parser.add_argument("--version", default=None,
                        help="version folder, e.g. v1.0-trainval (optional when the dataroot holds one version)")
    parser.add_argument("--work", required=True, help="work folder; tables go to WORK/tables/")
    parser.add_argument("--force", action="store_true", help="rebuild even when the tables are up to date")
    parser.add_argument("--jobs", type=int, default=None,
                        help="processes: 2 builds the agents table in a worker alongside the rest, 1 does all in one "
                             "(default: 2 for a large dataset on >= 2 cores)")
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def run(args) -> int:
    from data.tables import ensure_tables

    ensure_tables(args.dataroot, args.version, args.work, progress=not args.quiet, force=args.force, jobs=args.jobs)
    return 0
