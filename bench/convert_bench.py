"""Benchmark: convert a synthetic checkpoint with the released SPIDER_two shapes (663 M parameters).

    python bench/convert_bench.py [--dtype float32|bfloat16] [--workdir DIR]

Writes a ~2.7 GB ``.pth`` from ``../shared/fixtures/manifest_spider_two_full.json`` with random
values (``save_pth`` + ``LazyTensor``: one tensor in memory at a time), then converts it and loads the
result, each in a fresh subprocess so that its peak RSS (``ru_maxrss``) is its own. Prints the wall
time of every phase and the peak RSS against the checkpoint size (targets: < 1 min, < 2x).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT.parent / "shared" / "fixtures"
sys.path.insert(0, str(ROOT))


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def synthesize(pth: Path) -> int:
    """Write the released-shape checkpoint with random values; returns its size in bytes."""
    from spider_jax.convert.pth import LazyTensor, save_pth

    manifest = json.loads((FIXTURES / "manifest_spider_two_full.json").read_text())
    ctor = json.loads((FIXTURES / "manifests_summary.json").read_text())["spider_two"]["config"]
    rng = np.random.default_rng(0)

    def draw(key: str, shape: tuple, dtype: str):
        if dtype != "float32":  # num_batches_tracked
            return lambda: np.zeros(shape, dtype)
        if key.endswith("running_var"):
            return lambda: rng.uniform(0.5, 1.5, shape).astype(np.float32)
        return lambda: rng.standard_normal(shape, dtype=np.float32) * np.float32(0.02)

    state = OrderedDict((k, LazyTensor(tuple(s), d, draw(k, tuple(s), d))) for k, (s, d) in manifest.items())
    save_pth(pth, {"model": state, "args": argparse.Namespace(model=ctor), "epoch": 0})
    return pth.stat().st_size


def child_convert(pth: str, out: str, dtype: str) -> dict:
    from spider_jax.convert.convert import convert, summary

    start = time.perf_counter()
    result = convert(pth, out, dtype=dtype)
    print(summary(result), file=sys.stderr)
    return {**result.timings, "total": time.perf_counter() - start, "peak_rss_gb": peak_rss_gb()}


def child_load(out: str) -> dict:
    import jax

    from spider_jax import checkpoint

    start = time.perf_counter()
    model = checkpoint.load(out)
    jax.block_until_ready(jax.tree.leaves(model))
    return {"load": time.perf_counter() - start, "peak_rss_gb": peak_rss_gb()}


def run_child(*args: str) -> dict:
    """Run this script in a fresh interpreter (own RSS peak, cold imports); returns its JSON line."""
    done = subprocess.run([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--workdir", help="where to write the ~2.7 GB checkpoint and its conversion (default: a temp dir)")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        mode, *rest = args.child
        print(json.dumps(child_convert(*rest) if mode == "convert" else child_load(*rest)))
        return
    work = Path(tempfile.mkdtemp(prefix="convert_bench-", dir=args.workdir))
    try:
        free = shutil.disk_usage(work).free / 1e9
        if free < 6.5:  # the .pth (2.7 GB) plus its conversion (2.7 GB in float32) plus headroom
            sys.exit(f"need ~6.5 GB free in {work}, have {free:.1f} GB")
        t0 = time.perf_counter()
        size = synthesize(work / "spider_two.pth")
        print(f"synthesized {size / 1e9:.2f} GB checkpoint in {time.perf_counter() - t0:.1f} s")
        conv = run_child("--child", "convert", str(work / "spider_two.pth"), str(work / "out"), args.dtype)
        load = run_child("--child", "load", str(work / "out"))
        phases = ", ".join(f"{k} {v:.1f} s" for k, v in conv.items() if k not in ("total", "peak_rss_gb"))
        print(f"convert ({args.dtype}): {conv['total']:.1f} s in-process ({phases})")
        print(f"  peak RSS {conv['peak_rss_gb']:.2f} GiB = {conv['peak_rss_gb'] * 2**30 / size:.2f}x the checkpoint")
        print(f"load: {load['load']:.1f} s, peak RSS {load['peak_rss_gb']:.2f} GiB")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
