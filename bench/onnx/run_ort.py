"""Time an ONNX file written by ``bench/onnx/check.py`` in ONNX Runtime (CPU): one JSON line, the fields of
``bench/official/run_official.py`` and ``python -m spider_jax.bench`` (``median_s``, ``peak_rss_gb``) so that
``bench/onnx/side_by_side.sh`` can put the three side by side.

    .cache/venv_onnx/bin/python bench/onnx/run_ort.py /tmp/spider_onnx_released/spider.onnx --runs 3 --threads 2

The inputs are a random uint8 pair of the graph's input shape (the graph normalises them itself).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

LEVELS = {"all": "ORT_ENABLE_ALL", "extended": "ORT_ENABLE_EXTENDED", "basic": "ORT_ENABLE_BASIC"}
LEVELS["none"] = "ORT_DISABLE_ALL"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="spider.onnx (its .data file beside it)")
    p.add_argument("--runs", type=int, default=3, help="timed runs after the first")
    p.add_argument("--threads", type=int, default=0, help="ORT intra-op threads (0: ORT's default)")
    p.add_argument("--opt-level", choices=tuple(LEVELS), default="all", help="ORT graph optimisation level")
    p.add_argument("--low-memory", action="store_true", help="no weight prepacking, no CPU memory arena")
    p.add_argument("--save", help="write the inputs and outputs to this .npz (compare them with JAX later)")
    args = p.parse_args()
    if not Path(args.model).is_file():
        raise SystemExit(f"no ONNX file at {args.model} (write one with bench/onnx/check.py --out DIR)")
    if args.runs < 1:
        raise SystemExit("--runs must be >= 1")
    import numpy as np
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, LEVELS[args.opt_level])
    if args.low_memory:
        opts.add_session_config_entry("session.disable_prepacking", "1")
        opts.enable_cpu_mem_arena = False
    if args.threads:
        opts.intra_op_num_threads = args.threads
        opts.inter_op_num_threads = 1
    t = time.perf_counter()
    sess = ort.InferenceSession(args.model, opts, providers=["CPUExecutionProvider"])
    init_s = time.perf_counter() - t
    session_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"session {init_s:.1f} s, peak RSS {session_rss:.2f} GiB", file=sys.stderr, flush=True)
    inputs = sess.get_inputs()
    rng = np.random.default_rng(0)
    feed = {i.name: rng.integers(0, 256, i.shape, dtype=np.uint8) for i in inputs}
    t = time.perf_counter()
    out = sess.run(None, feed)
    first = time.perf_counter() - t
    runs = []
    for _ in range(args.runs):
        t = time.perf_counter()
        sess.run(None, feed)
        runs.append(time.perf_counter() - t)
    if args.save:
        names = [o.name for o in sess.get_outputs()]
        np.savez(args.save, **{f"input/{k}": v for k, v in feed.items()}, **dict(zip(names, out)))
    row = {
        "impl": "onnxruntime",
        "size": list(inputs[0].shape[1:3]),
        "threads": args.threads,
        "opt_level": args.opt_level,
        "low_memory": args.low_memory,
        "onnxruntime": ort.__version__,
        "session_s": round(init_s, 2),
        "peak_rss_after_session_gb": round(session_rss, 2),
        "first_run_s": round(first, 3),
        "run_s": [round(v, 3) for v in runs],
        "median_s": round(statistics.median(runs), 3),
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
        "outputs_finite": bool(all(np.isfinite(o).all() for o in out)),
    }
    print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
