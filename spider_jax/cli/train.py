"""Train SPIDER's warp head or descriptor heads on a frozen backbone.

    spider-train --config NAME --workdir DIR [--steps N] [key=value ...]     (or: python train.py ...)

NAME is a config of the package, ``spider_jax/configs/`` (``warp_head``, ``desc_head``, ``warp_head_tiny``,
``desc_head_tiny``), or a path to a ``.py`` with ``get_config()``. A run resumes by itself from the latest
checkpoint in DIR.
Overrides use dotted paths into the config: ``optim.lr=3e-4 data.batch_size=4 data.sources.0.root=/data``.
Everything lives in :mod:`spider_jax.train` (``trainer.train``); this module only parses the command line.
"""

from __future__ import annotations

import argparse
import logging
import sys

from spider_jax import configs, distributed
from spider_jax.train.config import apply_overrides
from spider_jax.train.sharding import MIN_SHARD_BYTES
from spider_jax.train.trainer import NonFiniteError, train


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spider-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--config", required=True,
                        help="config name in spider_jax/configs/ (warp_head, desc_head, warp_head_tiny, "
                        "desc_head_tiny) or a path to a .py file with get_config()")  # fmt: skip
    parser.add_argument("--workdir", required=True,
                        help="run directory (checkpoints, metrics.jsonl, config); a run resumes from it")  # fmt: skip
    parser.add_argument("--steps", type=int, help="total number of steps (default: the config's)")
    parser.add_argument("--mesh", help="shard over all devices: data x fsdp, e.g. 4x2, 8, auto (docs/SCALING.md; "
                        "default: one device)")  # fmt: skip
    parser.add_argument("--shard-backbone", action="store_true", help="FSDP-shard the frozen backbone too")
    parser.add_argument("--min-shard-bytes", type=int, default=MIN_SHARD_BYTES,
                        help="FSDP-split leaves of this size or more (default 1 MiB)")  # fmt: skip
    distributed.add_arguments(parser)
    parser.add_argument("overrides", nargs="*", help="config overrides, key=value (dotted paths, e.g. optim.lr=3e-4)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    distributed.initialize_from_args(args)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    overrides = args.overrides + ([f"steps={args.steps}"] if args.steps is not None else [])
    try:
        cfg = apply_overrides(configs.load(args.config), overrides)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        sharding = {"mesh": args.mesh, "shard_backbone": args.shard_backbone, "min_shard_bytes": args.min_shard_bytes}
        if distributed.is_main_process():
            print("building the model; the first step compiles the train step (XLA) before the first progress line",
                  file=sys.stderr, flush=True)  # fmt: skip
        train(cfg, args.workdir, **sharding)
    except NonFiniteError as err:
        print(f"training stopped: {err}", file=sys.stderr)
        return 1
    except FileNotFoundError as err:  # a dataset file: say which override points at the data
        sources = enumerate(cfg.data.sources)
        roots = ", ".join(f"data.sources.{i}.root=DIR" for i, s in sources if s.kind != "synthetic")
        hint = f"set the dataset roots with {roots or 'data.sources.N.root=DIR'} (layouts: spider_jax/data/sources.py"
        print(f"error: {err}\n  {hint}; the config's docstring has the full command)", file=sys.stderr)
        return 2
    return 0
