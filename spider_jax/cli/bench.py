"""``spider-bench`` (``python -m spider_jax.bench``): the inference benchmark of the full released SPIDER
configuration (random weights); what it measures and prints: :mod:`spider_jax.bench`.

    spider-bench [--size 384x512] [--runs 3] [--precision float32|official|bfloat16] [--stages] [--batch 1,max]
"""

from __future__ import annotations

import argparse
import json
import sys

from spider_jax import bench
from spider_jax.models.policy import PRECISIONS


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-bench", description=bench.__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="384x512", help="HxW of both images, multiples of 16 (default 384x512)")
    ap.add_argument("--runs", type=int, default=3, help="timed runs after the first, untimed one (default 3)")
    ap.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="float32",
        help="compute precision, spider_jax.models.policy: %(choices)s (default float32)",
    )
    ap.add_argument("--stages", action="store_true", help="also time the per-image work and the decoders alone")
    ap.add_argument(
        "--float32-weights",
        action="store_true",
        help="keep float32 kernels under a bfloat16 precision (default: bfloat16, as the matcher)",
    )
    ap.add_argument(
        "--batch", default="1", help="comma list of pairs per call; 'max': the largest that fits (default 1)"
    )
    ap.add_argument(
        "--max-batch", type=int, default=64, help="cap of 'max' (its value without a memory limit; default 64)"
    )
    ap.add_argument(
        "--model",
        choices=("full", "tiny"),
        default="full",
        help="full (default): the released model; tiny: the micro fixture's widths",
    )
    ap.add_argument(
        "--matmul-precision", help="set jax_default_matmul_precision (e.g. highest: no TF32 on GPU; default: jax's)"
    )
    ap.add_argument(
        "--loop-hoisting",
        action=argparse.BooleanOptionalAction,
        help="compile the pass with (--loop-hoisting) or without (--no-loop-hoisting) XLA's while-loop invariant "
        "code motion; default: as the matcher compiles it (inference.compiler_options: off for bfloat16 on CPU)",
    )
    ap.add_argument("--cache-dir", help="persistent compilation cache directory (default: none)")
    ap.add_argument("--out", help="also append every JSON line to this file")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def emit(row: dict) -> None:
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")

    print(f"building the model, then compiling the pass per batch (XLA) at {args.size} ...", file=sys.stderr,
          flush=True)  # fmt: skip
    return bench.run(args, emit)
