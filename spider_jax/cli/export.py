"""Export SPIDER's both-orders pass as a ``jax.export`` artefact (:mod:`spider_jax.export`).

    spider-export --weights weights/spider_jax --size 384x512 --platforms cpu,cuda,tpu --out export/spider
    spider-export --fixture tests/data/micro.json --size 48x64 --out export/micro
    spider-export --random-weights --config released --size 384x512 --platforms cpu --out /tmp/released

prints one JSON object (the folder, the platforms, the module's and the weights' bytes, the seconds taken).
When the platforms do not lower together, each is lowered alone and the JSON says which fail and why.
``python -m spider_jax.export`` runs the same command.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="spider-export", description=__doc__.split("\n\n")[0])
    src = p.add_argument_group("weights (exactly one)")
    src.add_argument("--weights", help="a converted checkpoint directory (spider_jax.checkpoint)")
    src.add_argument("--fixture", help="a reference fixture's JSON (its deterministic weight rule)")
    src.add_argument("--random-weights", action="store_true", help="random initialisation of --config")
    p.add_argument("--config", choices=("tiny", "released"), help="architecture of --random-weights: tiny or released")
    p.add_argument("--seed", type=int, default=0, help="seed of --random-weights (default 0)")
    p.add_argument("--size", required=True, help="HxW of the input images, multiples of 16 (e.g. 384x512)")
    p.add_argument("--batch", type=int, default=1, help="pairs per call (default 1)")
    p.add_argument("--precision", default="float32", choices=("float32", "official", "bfloat16"),
                   help="compute precision, spider_jax.models.policy: %(choices)s (default float32)")  # fmt: skip
    p.add_argument(
        "--platforms", default="cpu,cuda,tpu", help="comma-separated jax.export platforms (default cpu,cuda,tpu)"
    )
    p.add_argument("--out", required=True, help="artefact folder (a new path; see --overwrite)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace --out if it is an earlier artefact (a folder with manifest.json); the old one stays until "
        "the new one is complete. A file or any other folder is never replaced",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from spider_jax.export import write  # flax and the model: only for the writer
    from spider_jax.io import OutputExistsError

    try:
        if args.random_weights != (args.config is not None):
            raise write.ExportError("--random-weights and --config NAME go together")
        size = write.parse_size(args.size)
        platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
        if args.batch < 1:
            raise write.ExportError(f"--batch must be >= 1, got {args.batch}")
        write.check_out(args.out, args.overwrite)  # before the model is built and lowered
        print(f"building the model and lowering it for {','.join(platforms)} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        matcher, source = write.make_matcher(
            weights=args.weights, fixture=args.fixture, config=args.config, seed=args.seed,
            precision=args.precision, size=size,
        )  # fmt: skip
        t1 = time.perf_counter()
        try:
            manifest = write.write(
                args.out, matcher, size, batch=args.batch, platforms=platforms, source=source, overwrite=args.overwrite
            )
        except write.ExportError as err:
            failed = {p: e for p, e in write.try_platforms(matcher, size, args.batch, platforms).items() if e}
            print(json.dumps({"error": str(err).splitlines()[0], "platforms_failing": failed}, indent=1))
            return 1
    except (write.ExportError, OutputExistsError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary = {
        "out": args.out,
        "platforms": manifest["platforms"],
        "size": manifest["size"],
        "batch": manifest["batch"],
        "module_bytes": manifest["module"]["bytes"],
        "weights_bytes": manifest["weights"]["bytes"],
        "build_s": round(t1 - t0, 1),
        "export_s": round(time.perf_counter() - t1, 1),
        "versions": {k: manifest["versions"][k] for k in ("jax", "calling_convention", "serialization")},
    }
    print(json.dumps(summary, indent=1))
    return 0
