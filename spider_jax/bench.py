"""Inference benchmark of the full released SPIDER configuration (random weights).

    python -m spider_jax.bench [--size 384x512] [--runs 3] [--dtype float32|bfloat16] [--stages]

Symmetric inference (both orders, both heads) on one pair: compile time, median wall time of
``--runs`` runs, peak RSS and achieved GFLOP/s against the official pass's 4.24 TFLOP at 384x512
(``perf_flops_384x512.json``: FLOPs of matmuls and convolutions only). ``--stages`` also times each
stage on its own (encoder, VGG trunks, decoders, warp head, descriptor heads) to show where the time
goes. Prints one JSON object per line.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.models.spider import SPIDER

OFFICIAL_FLOPS_384x512 = 4.244414548992e12
OFFICIAL_CPU = {"seconds": 23.0, "peak_rss_gb": 5.2, "threads": 2}


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def timed(fn, *args, runs: int):
    """(compile_s, [run_s...]) of a jitted ``fn``; every run blocks on all outputs."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, times


def _outputs(sym: dict) -> dict:
    """What a user keeps: finest warps/certainties of both directions, coarse certainty, descriptors."""
    keep = {k: {f: sym[k][1][f] for f in ("flow", "certainty")} for k in ("corresps12", "corresps21")}
    keep["cert16"] = (sym["corresps12"][16]["certainty"], sym["corresps21"][16]["certainty"])
    keep.update({r: (sym[r]["desc"], sym[r]["desc_conf"]) for r in ("res11", "res21", "res22", "res12")})
    return keep


def make_model(dtype) -> tuple[nnx.GraphDef, nnx.State]:
    model = SPIDER(SpiderConfig(), rngs=nnx.Rngs(0))
    model.set_bn_mode("eval")
    graphdef, state = nnx.split(model)
    return graphdef, jax.tree.map(lambda a: a.astype(dtype) if a.dtype == jnp.float32 else a, state)


def stage_fns(graphdef):
    """Jitted functions of each stage, for the breakdown."""

    def m(state):
        return nnx.merge(graphdef, state)

    def enc(state, x):
        return m(state).backbone.encode(x)["out"]

    def vgg(state, x):
        mm = m(state)
        return mm.cnn1(x, 2), mm.cnn2(x, 2)

    def full(state, x0, x1):
        return _outputs(m(state).symmetric(x0, x1))

    return {"encoder (both images)": jax.jit(enc), "vgg x2 (both images)": jax.jit(vgg), "total": jax.jit(full)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spider_jax.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="384x512", help="HxW of both images (multiples of 16)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    ap.add_argument("--stages", action="store_true", help="also time the encoder and the VGG trunks alone")
    args = ap.parse_args(argv)
    h, w = (int(v) for v in args.size.lower().split("x"))
    dtype = jnp.dtype(args.dtype)
    t0 = time.perf_counter()
    graphdef, state = make_model(dtype)
    init_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    x0, x1 = (jnp.asarray(rng.uniform(-1, 1, (1, h, w, 3)), dtype) for _ in range(2))
    fns = stage_fns(graphdef)
    flops = OFFICIAL_FLOPS_384x512 * (h * w) / (384 * 512)
    comp, times = timed(fns["total"], state, x0, x1, runs=args.runs)
    med = statistics.median(times)
    report = {
        "bench": "symmetric_inference",
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "size": [h, w],
        "dtype": args.dtype,
        "init_s": round(init_s, 2),
        "compile_s": round(comp, 2),
        "run_s": [round(t, 3) for t in times],
        "median_s": round(med, 3),
        "gflops_per_s": round(flops / med / 1e9, 1),
        "peak_rss_gb": round(peak_rss_gb(), 2),
        "official_pytorch_cpu": OFFICIAL_CPU,
    }
    print(json.dumps(report), flush=True)
    if args.stages:
        both = jnp.concatenate([x0, x1])
        for name in ("encoder (both images)", "vgg x2 (both images)"):
            c, t = timed(fns[name], state, both, runs=args.runs)
            print(json.dumps({"stage": name, "compile_s": round(c, 2), "median_s": round(statistics.median(t), 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
