"""``spider-aot`` (``python -m spider_jax.aot``): the command line of :mod:`spider_jax.aot` (its docstring is the
help)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence

import spider_jax.aot
from spider_jax.aot.analysis import AotError
from spider_jax.aot.lowering import PROGRAMS, CompileOptions, compile_program


def build_parser() -> argparse.ArgumentParser:
    from spider_jax.models.policy import PRECISIONS, REMATS

    p = argparse.ArgumentParser(
        prog="spider-aot",
        description=spider_jax.aot.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--program", choices=PROGRAMS, default="train", help="the program to compile: %(choices)s "
                   "(default train)")  # fmt: skip
    p.add_argument("--config", required=True, help="config name in spider_jax/configs/ or a path to a .py file")
    p.add_argument("--target", required=True, help="cpu, gpu, or tpu:<topology> (e.g. tpu:v5e:2x4)")
    p.add_argument("--size", default="384x512", help="image size HxW, multiples of 16 (default 384x512)")
    p.add_argument("--batch", type=int, default=1, help="global batch in pairs, a multiple of the devices (default 1)")
    p.add_argument("--mesh", default="auto", help="data x fsdp, as train.py (default auto; infer: data only)")
    p.add_argument("--precision", choices=PRECISIONS, help="compute precision: %(choices)s (default: the config's)")
    p.add_argument("--remat", choices=REMATS, help="rematerialisation policy: %(choices)s (default: the config's)")
    p.add_argument("--devices", type=int, help="use the first N devices of the target (default: all)")
    p.add_argument("--cpu-devices", type=int, help="fake this many host devices (target cpu)")
    p.add_argument("--shard-backbone", action="store_true", help="FSDP-shard the frozen backbone too")
    p.add_argument("--min-shard-bytes", type=int, help="leaves below this stay replicated (default 1 MiB)")
    p.add_argument("--out", help="also append the JSON object as one line to this file")
    p.add_argument("overrides", nargs="*", help="config overrides, key=value (as train.py)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.cpu_devices:
        if args.target != "cpu":
            print("error: --cpu-devices is for --target cpu", file=sys.stderr)
            return 2
        os.environ["XLA_FLAGS"] = (
            f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={args.cpu_devices}"
        )
    if args.target.startswith("tpu:"):
        os.environ.setdefault("JAX_PLATFORMS", "cpu")  # compile only: never look for an attached TPU
    try:
        fields = {f.name for f in dataclasses.fields(CompileOptions)}
        print(f"lowering and compiling the {args.program} program for {args.target} (XLA) ...", file=sys.stderr,
              flush=True)  # fmt: skip
        report = compile_program(CompileOptions(**{k: v for k, v in vars(args).items() if k in fields}))
    except AotError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    line = json.dumps(report)
    print(line)
    if args.out:
        with open(args.out, "a") as f:
            f.write(line + "\n")
    return 0
