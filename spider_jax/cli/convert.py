"""Convert a PyTorch SPIDER_two / MASt3R / torchvision VGG19-BN checkpoint, or a train.py run, to spider_jax weights.

    spider-convert ckpt.pth [--out DIR] [--kind KIND] [--dtype float32|bfloat16]
        [--allow-unmapped] [--allow-missing] [--vgg-into cnn1,cnn2] [--config CONFIG.json]
        [--backbone-from MAST3R.pth] [--overwrite]
    spider-convert WORKDIR [--out DIR] [--step N] [--dtype ...] [--overwrite]

Without ``--out`` the checkpoint is written next to the ``.pth`` (or the workdir), as ``<name>_spider_jax/``.
A ``train.py --workdir`` is read by :mod:`spider_jax.train.weights` (the newest readable step unless
``--step``). Load the result with ``spider_jax.checkpoint.load(DIR)``. ``python convert_weights.py`` runs the
same command.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from spider_jax.checkpoint import CheckpointError
from spider_jax.cli import train_weights
from spider_jax.config import SpiderConfig
from spider_jax.convert.convert import KINDS, convert, summary
from spider_jax.convert.load import MappingError
from spider_jax.convert.pth import PthError
from spider_jax.train import weights


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-convert", description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", help="the .pth file (torch>=1.6 zip format), or a train.py workdir")
    ap.add_argument("--out", help="output checkpoint directory (must not exist; default: next to the .pth)")
    ap.add_argument(
        "--kind", choices=KINDS, help="source kind: %(choices)s (default: detected from keys and args.model)"
    )
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                    help="stored weight dtype: float32 (default) or bfloat16")  # fmt: skip
    ap.add_argument("--allow-unmapped", action="store_true", help="skip (and report) keys without a mapping rule")
    ap.add_argument("--allow-missing", action="store_true", help="initialise parameters the checkpoint lacks")
    ap.add_argument(
        "--vgg-into",
        default="cnn1,cnn2",
        help="vgg19_bn: which fine encoders to fill, comma-separated (default cnn1,cnn2)",
    )
    ap.add_argument("--config", help="SpiderConfig JSON for what a mast3r / vgg19_bn checkpoint does not define")
    ap.add_argument("--backbone-from", help="vgg19_bn / spider_two: take the backbone from this MASt3R .pth")
    ap.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier spider_jax checkpoint at --out (never a file or another folder)",
    )
    train_weights.add_step_argument(ap)
    return ap


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.out is None:
        src = Path(args.checkpoint)
        args.out = str(src.with_name(f"{src.stem if src.is_file() else src.name}_spider_jax"))
    if weights.is_workdir(args.checkpoint):
        flags = ("kind", "allow_unmapped", "allow_missing", "config", "backbone_from")
        given = [f"--{f.replace('_', '-')}" for f in flags if getattr(args, f)]
        if given:
            print(f"error: {', '.join(given)}: for .pth files only, not for a train.py workdir", file=sys.stderr)
            return 2
        return train_weights.run(args.checkpoint, args.out, step=args.step, dtype=args.dtype, overwrite=args.overwrite)
    if args.step is not None:
        print("error: --step applies to a train.py workdir, not to a .pth file", file=sys.stderr)
        return 2
    try:
        config = SpiderConfig.from_json(Path(args.config).read_text()) if args.config else None
        result = convert(
            args.checkpoint, args.out, kind=args.kind, dtype=args.dtype, vgg_into=tuple(args.vgg_into.split(",")),
            allow_missing=args.allow_missing, allow_unmapped=args.allow_unmapped, config=config,
            backbone_from=args.backbone_from, overwrite=args.overwrite,
        )  # fmt: skip
    except (PthError, MappingError, CheckpointError, FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary(result))
    print(f"wrote {args.out}")
    return 0
