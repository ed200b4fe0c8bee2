"""ONNX export of SPIDER's pass, checked in ONNX Runtime (:mod:`spider_jax.export.onnx`). Run it in the ONNX
environment (``bash bench/onnx/setup.sh``):

    .cache/venv_onnx/bin/python -m spider_jax.cli.onnx check --fixture tests/data/micro.json --size 48x64 --cg 12
    .cache/venv_onnx/bin/python -m spider_jax.cli.onnx check --config tiny --size 384x512 --sweep 8,16,32,64,128
    .cache/venv_onnx/bin/python -m spider_jax.cli.onnx time /tmp/spider_onnx/spider.onnx --runs 3 --threads 2

``check`` prints one JSON report (export, ONNX Runtime against JAX, CPU seconds), ``time`` one JSON line
(ONNX Runtime alone on a written graph).
"""

from __future__ import annotations

import argparse
import json
import sys

LEVELS = ("all", "extended", "basic", "none")  # spider_jax.export.onnx.LEVELS's keys


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want comma-separated integers, got {text!r}") from None


def _size(text: str) -> tuple[int, int]:
    parts = text.split("x")
    if len(parts) != 2 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise argparse.ArgumentTypeError(f"want HxW (e.g. 384x512), got {text!r}")
    return int(parts[0]), int(parts[1])


def _add_check(sub) -> None:
    p = sub.add_parser("check", help="export the pass to ONNX and compare ONNX Runtime with JAX (one JSON report)")
    p.add_argument("--config", choices=("tiny", "released"), help="random weights of this architecture")
    p.add_argument("--fixture", help="a fixture's .json (its model, and its pair when --size is the fixture's)")
    p.add_argument("--weights", help="a converted checkpoint (orbax: the main venv, e.g. for --gp-sweep)")
    p.add_argument("--size", type=_size, required=True, help="the input size HxW of both images")
    p.add_argument("--cg", type=int, default=0, help="CG steps of the GP solve in the ONNX graph")
    p.add_argument(
        "--sweep", type=_ints, default=(), help="comma-separated CG step counts: JAX only, deviation from Cholesky"
    )
    p.add_argument("--gp-sweep", type=_ints, default=(),
                   help="comma-separated CG step counts: the GP posterior alone against Cholesky")  # fmt: skip
    p.add_argument("--opset", type=int, default=23, help="the ONNX opset of the graph")
    p.add_argument("--repeats", type=int, default=2, help="timed runs after the first call, each of JAX and ORT")
    p.add_argument("--export-only", action="store_true", help="no JAX references, no ORT (then the time command)")
    p.add_argument("--unroll", action="store_true", help="export the scanned block stacks unrolled, not as Loops")
    p.add_argument("--against", help="an .npz of the time command's --save: compare it with the JAX pass, no export")
    p.add_argument("--out", default="/tmp/spider_onnx", help="the folder spider.onnx (and its .data) goes to")


def _add_time(sub) -> None:
    p = sub.add_parser("time", help="time a written graph in ONNX Runtime (CPU): one JSON line")
    p.add_argument("model", help="spider.onnx (its .data file beside it)")
    p.add_argument("--runs", type=int, default=3, help="timed runs after the first")
    p.add_argument("--threads", type=int, default=0, help="ORT intra-op threads (0: ORT's default)")
    p.add_argument("--opt-level", choices=LEVELS, default="all", help="ORT graph optimisation level")
    p.add_argument("--low-memory", action="store_true", help="no weight prepacking, no CPU memory arena")
    p.add_argument("--save", help="write the inputs and outputs to this .npz (compare them with JAX later)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="spider-onnx",
        description="ONNX export of SPIDER's pass, checked in ONNX Runtime (in the environment of bench/onnx/setup.sh)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="{check,time}", help="what to run")
    _add_check(sub)
    _add_time(sub)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from spider_jax.export import onnx as onnx_export

    try:
        if args.command == "time":
            row = onnx_export.time_graph(
                args.model, args.runs, args.threads, args.opt_level, args.low_memory, args.save
            )
            print(json.dumps(row), flush=True)
            return 0
        fields = {k: v for k, v in vars(args).items() if k != "command"}
        report = onnx_export.check(onnx_export.CheckOptions(**fields))
    except (ImportError, onnx_export.OnnxError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
