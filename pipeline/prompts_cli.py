"""`python cli.py build-prompts --dataroot D [--version V] --work W [--variants ...] [--split ...] [--x-range=A,B ...]`

Derives the tables when missing or stale (`build-tables`), then renders the ALP/SLP prompts
into WORK/prompts/prompts.parquet (+ manifest.json, written last) and prints, per kind and
variant, the rows, the share of distinct texts and the CLIP token length (max / p99).
A rerun with unchanged inputs is a no-op that says so.
"""
from __future__ import annotations
from data.tables_cli import add_range_arguments, tables_config
from vlp.core.contracts import VARIANTS
from vlp.core.errors import VLPError


def add_arguments(parser) -> None:
    parser.add_argument("--dataroot", default=None,
                        help="nuScenes-format dataroot; tables are (re)built from it when missing or stale "
                             "(optional when WORK/tables already exists)")
    parser.add_argument("--version", default=None, help="version folder, e.g. v1.0-trainval (optional when the "
                                                        "dataroot holds one version)")
    parser.add_argument("--work", required=True, help="work folder; prompts go to WORK/prompts/")
    parser.add_argument("--variants", default=",".join(VARIANTS),
                        help=f"comma-separated prompt variants (default: all: {','.join(VARIANTS)})")
    parser.add_argument("--split", default="all",
                        help="scenes to render: a split name, city:<name>, location:<name>, all, or terms "
                             "joined by & (default: all)")
    add_range_arguments(parser)  # passed to build-tables (needs --dataroot)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from pipeline.prompts import PromptConfig, build_prompts, parse_variants

    if (args.x_range or args.y_range) and args.dataroot is None:
        raise VLPError("--x-range / --y-range set the range the tables are built with: pass --dataroot too")
    cfg = PromptConfig(variants=parse_variants(args.variants), split=args.split)
    # the summary (rows, distinct share, token lengths per kind and variant) is the command's result: stdout
    build_prompts(args.work, cfg, dataroot=args.dataroot, version=args.version, progress=not args.quiet,
                  tables_cfg=tables_config(args), log=print)
    return 0
