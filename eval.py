"""Evaluate a matcher on a two-view benchmark with the official protocol (spec §8; spider_jax.eval).

    python eval.py --bench megadepth1500 --data-root data/megadepth_test_1500 --weights weights/spider
    python eval.py --bench scannet1500 --data-root data/scannet --weights weights/spider --res high
    python eval.py --bench hpatches --data-root data/hpatches-sequences-release --matcher sift

Writes ``--out`` (JSON: auc5/auc10/auc20 in percent — auc3/5/10 px and MMA for hpatches —, counts, the
config, OpenCV/JAX versions, timing per pair) and the per-pair CSV beside it. Exit status 2 on a
missing/malformed dataset file or a refused option, with the reason on stderr.
"""

from __future__ import annotations

import argparse
import sys

from spider_jax.eval import BENCHMARKS, make_matcher, run_benchmark
from spider_jax.eval.common import DatasetError, write_outputs

SPIDER_ONLY = ("weights", "random_weights", "config", "res", "bn_mode", "ensemble", "coarse_size", "fine_size")


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", required=True, choices=sorted(BENCHMARKS))
    ap.add_argument("--data-root", required=True, help="benchmark root (its layout is printed on error)")
    ap.add_argument("--matcher", default="spider", choices=("spider", "sift"))
    ap.add_argument("--weights", help="converted spider_jax checkpoint directory")
    ap.add_argument("--random-weights", action="store_true", help="random SPIDER weights (smoke tests only)")
    ap.add_argument("--config", help="SpiderConfig or fixture JSON for --random-weights (default: released)")
    ap.add_argument("--res", default="low", choices=("low", "high"), help="512, or 512 + 1600 refinement")
    ap.add_argument("--bn-mode", default="official", choices=("official", "eval"))
    ap.add_argument("--ensemble", default="concat", choices=("concat", "balanced"))
    ap.add_argument("--coarse-size", type=int, default=512)
    ap.add_argument("--fine-size", type=int, default=1600)
    ap.add_argument("--estimator", default="ransac", choices=("ransac", "usac_magsac"))
    ap.add_argument("--max-pairs", type=int, help="evaluate only the first N pairs (default: all)")
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--batch", type=int, default=1, help="pairs per forward pass (same-size pairs batch)")
    ap.add_argument("--out", help="results JSON (default: results/{bench}_{matcher}.json)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    spider_kw = dict(bn_mode=args.bn_mode, coarse_size=args.coarse_size, fine_size=args.fine_size)
    try:
        matcher = make_matcher(
            args.matcher, args.weights, args.random_weights, args.config, args.res, ensemble=args.ensemble, **spider_kw
        )
        pairs = BENCHMARKS[args.bench].load_pairs(args.data_root, args.max_pairs)
    except (DatasetError, ValueError, OSError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary, rows = run_benchmark(
        args.bench, pairs, matcher, seed=args.seed, batch=args.batch, estimator=args.estimator
    )
    skip = ("out",) if args.matcher == "spider" else ("out", *SPIDER_ONLY)
    config = {k: v for k, v in vars(args).items() if k not in skip} | matcher.describe()
    out = args.out or f"results/{args.bench}_{args.matcher}.json"
    json_path, csv_path = write_outputs(out, summary, rows, config)
    metrics = " ".join(f"{k}={v:.2f}" for k, v in summary.items() if k.startswith(("auc", "mma")))
    print(f"{args.bench} [{args.matcher}] {summary['n_pairs']} pairs: {metrics} -> {json_path}, {csv_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
