"""``spider-from-colmap`` (``python -m spider_jax.data.from_colmap``): a COLMAP model and depth maps to the
fine-tuning layout; what it writes and checks: :mod:`spider_jax.data.from_colmap` (its docstring is the help).
"""

from __future__ import annotations

import argparse
import json
import sys

from spider_jax.data import from_colmap
from spider_jax.data.sources import SampleError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spider-from-colmap",
        description=from_colmap.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("model_dir", help="COLMAP model folder (cameras/images/points3D .bin or .txt)")
    parser.add_argument("image_dir", help="the images the model's names are relative to")
    parser.add_argument("--depth", required=True, help="folder of depth maps, by image name (module docstring)")
    parser.add_argument("--out", required=True, help="the layout's root (a new or empty folder)")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace an earlier layout at --out (its from_colmap.json), no other"
    )
    parser.add_argument(
        "--link",
        choices=("copy", "symlink"),
        default="copy",
        help="how images get into --out: copy (default) or symlink",
    )
    parser.add_argument(
        "--mvs",
        choices=tuple(from_colmap.MVS_SUFFIXES),
        default="geometric",
        help="preferred MVS depth map: geometric (default) or photometric",
    )
    parser.add_argument(
        "--depth-scale", type=float, default=1e-3, help="metres per unit of 16-bit .png depth (default 1e-3)"
    )
    parser.add_argument("--min-shared", type=int, default=30, help="fewest shared 3D points of a pair (default 30)")
    parser.add_argument(
        "--min-overlap", type=float, default=0.1, help="smallest shared / smaller image's points (default 0.1)"
    )
    parser.add_argument(
        "--max-overlap", type=float, default=0.9, help="largest shared / smaller image's points (default 0.9)"
    )
    parser.add_argument("--max-pairs", type=int, default=0, help="keep the N most overlapping pairs (0: all)")
    parser.add_argument(
        "--min-points",
        type=int,
        default=100,
        help="fewest observations of 3D points on depth for the scale (default 100)",
    )
    parser.add_argument("--max-spread", type=float, default=0.1, help="largest relative MAD of the scale (default 0.1)")
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    options = from_colmap.ConversionOptions(
        link=args.link,
        mvs=args.mvs,
        depth_scale=args.depth_scale,
        min_shared=args.min_shared,
        min_overlap=args.min_overlap,
        max_overlap=args.max_overlap,
        max_pairs=args.max_pairs,
        min_points=args.min_points,
        max_spread=args.max_spread,
        overwrite=args.overwrite,
    )
    try:
        summary = from_colmap.convert(args.model_dir, args.image_dir, args.depth, args.out, options)
    except (from_colmap.ConversionError, SampleError, FileNotFoundError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: summary[k] for k in ("written", "pairs", "scale", "measured_scale", "scale_spread")}))
    return 0
