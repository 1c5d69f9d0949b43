"""`vlp synth`: write the synthetic two-city dataset in nuScenes format."""
from __future__ import annotations

import argparse
import json

from vlp.core.errors import VLPError
from vlp.core.fileio import check_output_folder


def _size(text: str) -> tuple:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise VLPError(f"synth: --image-size must look like 400x225, got {text!r}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataroot to write (nuScenes layout)")
    p.add_argument("--scenes", type=int, default=20, help="total scenes, alternating over the cities (default 20)")
    p.add_argument("--seed", type=int, default=0, help="random seed; the same seed gives the same bytes")
    p.add_argument("--val-scenes", type=int, default=None, metavar="N",
                   help="total val scenes, shared evenly by the cities (default: 20 %% of each city's scenes); "
                        "a scene's content does not depend on it, only the split")
    p.add_argument("--cities", default="boston-seaport,singapore-onenorth",
                   help="comma-separated locations (boston-seaport, singapore-onenorth)")
    p.add_argument("--no-images", action="store_true", help="tables and maps only (no camera JPEGs)")
    p.add_argument("--no-lidar", action="store_true",
                   help="no LIDAR_TOP point clouds (written by default unless --no-images)")
    p.add_argument("--image-size", default="400x225", help="camera image size WxH (default 400x225)")
    p.add_argument("--version", default="v1.0-synth", help="table folder name (default v1.0-synth)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from data.synth import generate

    cities = tuple(c.strip() for c in args.cities.split(",") if c.strip())
    check_output_folder(args.out)
    summary = generate(args.out, scenes=args.scenes, seed=args.seed, cities=cities, images=not args.no_images,
                       lidar=not (args.no_images or args.no_lidar),
                       image_size=_size(args.image_size), version=args.version, progress=not args.quiet,
                       val_scenes=args.val_scenes)
    print(json.dumps(summary, indent=2))
    return 0
