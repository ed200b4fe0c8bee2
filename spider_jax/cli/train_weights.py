"""``spider-train-weights`` (``python -m spider_jax.train.weights``): a training run's model as a ``--weights``
directory.

    spider-train-weights WORKDIR --out DIR [--step N] [--dtype float32|bfloat16] [--overwrite] [key=value ...]

Also ``spider-convert WORKDIR --out DIR``. What is rebuilt and what is read: :mod:`spider_jax.train.weights`.
"""

from __future__ import annotations

import argparse
import sys


def add_step_argument(parser: argparse.ArgumentParser) -> None:
    """``--step`` (this command's, and ``spider-convert``'s for a workdir)."""
    parser.add_argument("--step", type=int, help="the checkpoint step (default: the newest that restores)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spider-train-weights", description=__doc__.split("\n\n")[0])
    parser.add_argument("workdir", help="a train.py / spider-train --workdir (only read)")
    parser.add_argument("--out", required=True, help="the weights directory to write (must not exist)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                        help="stored weight dtype: float32 (default) or bfloat16")  # fmt: skip
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier spider_jax checkpoint at --out (never a file or another folder)",
    )
    add_step_argument(parser)
    parser.add_argument("overrides", nargs="*", help="config overrides, key=value (init=PATH for a moved backbone)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run(args.workdir, args.out, step=args.step, dtype=args.dtype, overrides=tuple(args.overrides),
               overwrite=args.overwrite)  # fmt: skip


def run(workdir, out, **kw) -> int:
    """:func:`spider_jax.train.weights.export_weights` for a command line: its errors printed, the exit status
    returned."""
    from spider_jax import checkpoint
    from spider_jax.train import weights

    print(f"rebuilding the run's model from {workdir} ...", file=sys.stderr, flush=True)
    try:
        out, step = weights.export_weights(workdir, out, **kw)
    except (weights.WorkdirError, FileExistsError, checkpoint.CheckpointError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} (step {step} of {workdir})")
    return 0
