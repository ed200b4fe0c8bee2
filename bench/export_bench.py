"""The exported pass against SpiderMatcher on the same inputs, same run (docs/EXPORT.md, "Artefact against the
matcher").

    python bench/export_bench.py --config released --size 384x512 --out /tmp/export_released
    python bench/export_bench.py --fixture tests/data/micro.json --size 48x64 --out /tmp/export_micro

1. ``python -m spider_jax.export`` writes the artefact (``--platforms``, default cpu,cuda,tpu);
2. a fresh process with Flax and the model code unimportable loads it and runs one pair of random uint8
   images (first call: compile + run; then ``--repeats`` timed calls);
3. this process builds the same matcher (same weights), runs ``SpiderMatcher.match`` on the same images
   (first call, then ``--repeats`` timed calls) and prints one JSON object: the deviation
   (:func:`spider_jax.export.compare.deviation`), the file sizes and the seconds of every step.
The steps run one after the other, so their CPU times are comparable.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LOADER = textwrap.dedent(
    """
    import json, sys, time
    for name in ("flax", "spider_jax.models", "spider_jax.api", "spider_jax.export.write"):
        sys.modules[name] = None
    import numpy as np
    from spider_jax.export import load
    t0 = time.perf_counter()
    f = load(sys.argv[1])
    t1 = time.perf_counter()
    d = np.load(sys.argv[2])
    out = {k: np.asarray(v) for k, v in f(d["a"], d["b"]).items()}
    t2 = time.perf_counter()
    runs = []
    for _ in range(int(sys.argv[4])):
        t = time.perf_counter()
        [v.block_until_ready() for v in f(d["a"], d["b"]).values()]
        runs.append(time.perf_counter() - t)
    np.savez(sys.argv[3], **out)
    print(json.dumps({"load_s": t1 - t0, "first_call_s": t2 - t1, "run_s": runs}))
    """
)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=("tiny", "released"))
    p.add_argument("--fixture")
    p.add_argument("--size", required=True)
    p.add_argument("--platforms", default="cpu,cuda,tpu")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    source = ["--fixture", args.fixture] if args.fixture else ["--random-weights", "--config", args.config]
    report: dict = {"size": [h, w], "source": source}

    t = time.perf_counter()
    cmd = [sys.executable, "-m", "spider_jax.export", *source, "--size", args.size]
    proc = subprocess.run(
        [*cmd, "--platforms", args.platforms, "--out", args.out], cwd=ROOT, capture_output=True, text=True
    )
    if proc.returncode:
        print(proc.stdout + proc.stderr, file=sys.stderr)
        return 1
    report["export"] = json.loads(proc.stdout) | {"wall_s": time.perf_counter() - t}

    rng = np.random.default_rng(0)
    a, b = (rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(2))
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "in.npz", a=a, b=b)
        cmd = [sys.executable, "-c", LOADER, args.out, str(Path(tmp) / "in.npz"), str(Path(tmp) / "out.npz")]
        proc = subprocess.run([*cmd, str(args.repeats)], cwd=ROOT, capture_output=True, text=True)
        if proc.returncode:
            print(proc.stdout + proc.stderr, file=sys.stderr)
            return 1
        report["exported"] = json.loads(proc.stdout.strip().splitlines()[-1])
        exported = dict(np.load(Path(tmp) / "out.npz"))

    from spider_jax.export import OUTPUTS
    from spider_jax.export.compare import deviation
    from spider_jax.export.write import make_matcher

    t0 = time.perf_counter()
    matcher, _ = make_matcher(fixture=args.fixture, config=args.config, size=(h, w))
    t1 = time.perf_counter()
    r = matcher.match(a, b)
    ref = {k: np.asarray(getattr(r, k)) for k in OUTPUTS}
    t2 = time.perf_counter()
    runs = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        r = matcher.match(a, b)
        [getattr(r, k).block_until_ready() for k in OUTPUTS]
        runs.append(time.perf_counter() - t)
    report["matcher"] = {"build_s": t1 - t0, "first_call_s": t2 - t1, "run_s": runs}
    report["deviation"] = deviation(exported, ref, (h, w))
    print(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
