"""`python cli.py build-tables --dataroot D [--version V] --work W [--force] [--x-range=A,B --y-range=A,B]`

Derives WORK/tables/{samples,agents,lanes,cameras}.parquet (+ manifest.json, written last)
from a nuScenes-format dataroot. A rerun with unchanged inputs is a no-op that says so.
"""
from __future__ import annotations
from vlp.core.contracts import AGENT_X_RANGE_M, AGENT_Y_RANGE_M, parse_range
from vlp.core.errors import VLPError


def add_arguments(parser) -> None:
    parser.add_argument("--dataroot", required=True, help="nuScenes-format dataroot (holds <version>/ and maps/)")
    parser.add_argument("--version", default=None,
                        help="version folder, e.g. v1.0-trainval (optional when the dataroot holds one version)")
    parser.add_argument("--work", required=True, help="work folder; tables go to WORK/tables/")
    parser.add_argument("--force", action="store_true", help="rebuild even when the tables are up to date")
    parser.add_argument("--jobs", type=int, default=None,
                        help="processes: 2 builds the agents table in a worker alongside the rest, 1 does all in one "
                             "(default: 2 for a large dataset on >= 2 cores)")
    add_range_arguments(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def add_range_arguments(parser) -> None:
    """`--x-range` / `--y-range`: the range agents get `in_range` (and prompts) and lanes are clipped to."""
    for axis, (lo, hi) in (("x", AGENT_X_RANGE_M), ("y", AGENT_Y_RANGE_M)):
        parser.add_argument(f"--{axis}-range", default=None, metavar="A,B",
                            help=f"metres along {axis} ({'forward' if axis == 'x' else 'left'}) in the ego frame that "
                                 f"agents (in_range, ALP prompts) and lanes are taken from; at least the model's "
                                 f"model.{axis}_range (default: the range the tables in WORK were built with, else "
                                 f"{lo:g},{hi:g}; write --{axis}-range=A,B for a negative A)")


def tables_config(args):
    """The TablesConfig the range options ask for. An option not given keeps the range the tables in
    WORK were built with (so a later `build-prompts` does not rebuild them at the default range),
    else the default."""
    from data.tables import TablesConfig, built_range, read_manifest

    try:
        built = read_manifest(args.work)
    except VLPError:  # a damaged manifest: the tables are rebuilt anyway
        built = None
    cfg = TablesConfig()
    cfg.x_range, cfg.y_range = built_range(built)
    if getattr(args, "x_range", None):
        cfg.x_range = parse_range(args.x_range, "--x-range")
    if getattr(args, "y_range", None):
        cfg.y_range = parse_range(args.y_range, "--y-range")
    return cfg


def run(args) -> int:
    from data.tables import ensure_tables

    ensure_tables(args.dataroot, args.version, args.work, progress=not args.quiet, force=args.force, jobs=args.jobs,
                  cfg=tables_config(args))
    return 0
