"""`python cli.py build-prompts --dataroot D [--version V] --work W [--variants ...] [--split ...]`

Derives the tables when missing or stale (`build-tables`), then renders the ALP/SLP prompts
into WORK/prompts/prompts.parquet (+ manifest.json, written last) and prints, per kind and
variant, the rows, the share of distinct texts and the CLIP token length (max / p99).
A rerun with unchanged inputs is a no-op that says so.
"""
from __future__ import annotations


def add_arguments(parser) -> None:
    from pipeline.prompts import VARIANTS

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
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from pipeline.prompts import PromptConfig, build_prompts, parse_variants

    cfg = PromptConfig(variants=parse_variants(args.variants), split=args.split)
    build_prompts(args.work, cfg, dataroot=args.dataroot, version=args.version, progress=not args.quiet)
    return 0
