"""Evaluate a matcher on a two-view benchmark with the official protocol (``spider/benchmarks.py``;
spider_jax.eval). ``python eval.py`` runs the same command.

    spider-eval --bench megadepth1500 --data-root data/megadepth_test_1500 --weights weights/spider
    spider-eval --bench scannet1500 --data-root data/scannet --weights weights/spider --res high
    spider-eval --bench hpatches --data-root data/hpatches-sequences-release --matcher sift
    spider-eval --bench zeb --data-root data/zeb --matcher sift --datasets gl3d,kitti --max-pairs-per-dataset 50
    spider-eval --bench megadepth1500 --data-root data/megadepth_test_1500 --matcher sift --estimator poselib

Writes ``--out`` (JSON: auc5/auc10/auc20 in percent — auc3/5/10 px and MMA for hpatches; for zeb the
mean over the datasets present and ``per_dataset`` —, counts, the estimator with its threshold and
confidence, the config, OpenCV/JAX versions, timing per pair) and the per-pair CSV beside it.
``spider-report RESULTS...`` lays results files out as the paper's Table 1. Exit
status 2 on a missing/malformed dataset file (or one that would run code), or a refused option, with
the reason on stderr.

Aerial-MegaDepth evaluates all 3,355 pairs by default; the official script stops at the first 300
(``--max-pairs 300`` reproduces it).

Scale-out (docs/SCALING.md): the pairs of a batch are split over this process's devices (weights
replicated; ``--batch`` defaults to the local device count), and under ``jax.distributed``
(``--coordinator/--num-processes/--process-id``, the JAX_* variables, SLURM/MPI, ``--distributed auto``)
every process evaluates its own share of the pairs; process 0 gathers the rows and writes the outputs.
Results are identical for any number of devices, processes and batch size.
"""

from __future__ import annotations

import argparse
import sys

from spider_jax import distributed
from spider_jax.eval import BENCHMARKS, run_benchmark
from spider_jax.eval.common import DatasetError, write_outputs
from spider_jax.eval.homography import homography_method
from spider_jax.geometry.estimators import CHOICES as ESTIMATORS
from spider_jax.geometry.estimators import make_estimator
from spider_jax.matchers import make_matcher
from spider_jax.models.policy import PRECISIONS

MULTIHOST = ("coordinator", "num_processes", "process_id", "distributed")
SPIDER_ONLY = ("weights", "random_weights", "config", "res", "bn_mode", "ensemble", "coarse_size", "fine_size")
SPIDER_ONLY += ("no_crops", "precision")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", required=True, choices=sorted(BENCHMARKS), help="the benchmark: %(choices)s")
    ap.add_argument("--data-root", required=True, help="benchmark root (its layout is printed on error)")
    ap.add_argument("--matcher", default="spider", choices=("spider", "sift"), help="spider (default) or sift")
    ap.add_argument("--weights", help="converted spider_jax checkpoint directory (--matcher spider)")
    ap.add_argument("--random-weights", action="store_true", help="random SPIDER weights (smoke tests only)")
    ap.add_argument("--config", help="SpiderConfig or fixture JSON for --random-weights (default: released)")
    ap.add_argument("--res", default="low", choices=("low", "high"),
                    help="low: 512 (default); high: 512 + 1600 refinement")  # fmt: skip
    ap.add_argument("--bn-mode", default="official", choices=("official", "eval"),
                    help="BatchNorm: official (per-pair statistics, as the released evaluation; default) or eval "
                    "(running statistics)")  # fmt: skip
    ap.add_argument("--precision", default="float32", choices=PRECISIONS,
                    help="compute precision, spider_jax.models.policy: %(choices)s (default float32)")  # fmt: skip
    ap.add_argument("--ensemble", default="concat", choices=("concat", "balanced"),
                    help="how the two heads' matches combine: concat (default, the paper's) or balanced")  # fmt: skip
    ap.add_argument("--coarse-size", type=int, default=512, help="SPIDER's coarse resolution, long side (default 512)")
    ap.add_argument("--fine-size", type=int, default=1600, help="--res high: the refinement's long side (default 1600)")
    ap.add_argument("--no-crops", action="store_true", help="--res high: scaled 512 descriptor matches, no crops")
    ap.add_argument(
        "--estimator",
        default="opencv",
        choices=ESTIMATORS,
        help="robust estimator: opencv (the paper's RANSAC protocol; 'ransac' is its old name), usac_magsac, "
        "poselib, pycolmap (the last two: pip install -e '.[estimators]'); default opencv",
    )
    ap.add_argument("--ransac-thresh", type=float, help="inlier threshold in px (default per estimator)")
    ap.add_argument("--ransac-conf", type=float, help="estimator confidence (default 0.99999)")
    ap.add_argument("--max-pairs", type=int, help="evaluate only the first N pairs (default: all)")
    ap.add_argument("--datasets", help="zeb: comma-separated dataset folders (default: all present)")
    ap.add_argument("--max-pairs-per-dataset", type=int, help="zeb: the first N pairs of each dataset")
    ap.add_argument("--seed", type=int, default=42, help="seed of the match sampling and RANSAC (default 42)")
    ap.add_argument("--batch", type=int, help="pairs per forward pass per process (default: local devices)")
    ap.add_argument("--devices", type=int, help="split each batch over the first N local devices (default: all)")
    ap.add_argument("--out", help="results JSON (default: results/{bench}_{matcher}.json)")
    distributed.add_arguments(ap)
    return ap


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    distributed.initialize_from_args(args)
    import jax  # after jax.distributed is up

    from spider_jax.mesh import data_mesh

    local = jax.local_devices()
    n_dev = len(local) if args.devices is None else args.devices
    if not 1 <= n_dev <= len(local):
        print(f"error: --devices {n_dev}: this process has {len(local)} devices", file=sys.stderr)
        return 2
    batch = args.batch or n_dev
    spider_kw = dict(bn_mode=args.bn_mode, coarse_size=args.coarse_size, fine_size=args.fine_size)
    spider_kw["precision"] = args.precision
    spider_kw["crops"] = not args.no_crops
    spider_kw["mesh"] = data_mesh(local[:n_dev]) if n_dev > 1 else None
    try:
        if args.bench != "zeb" and (args.datasets or args.max_pairs_per_dataset):
            raise ValueError("--datasets / --max-pairs-per-dataset only apply to --bench zeb")
        for flag in ("max_pairs", "max_pairs_per_dataset"):
            if getattr(args, flag) is not None and getattr(args, flag) < 1:
                raise ValueError(f"--{flag.replace('_', '-')} must be at least 1")
        if args.bench == "hpatches":
            homography_method(args.estimator)  # refused before the data is read
            estimator = args.estimator
        else:
            estimator = make_estimator(args.estimator, args.ransac_thresh, args.ransac_conf)
        matcher = make_matcher(
            args.matcher, args.weights, args.random_weights, args.config, args.res, ensemble=args.ensemble, **spider_kw
        )
        extra = {}
        if args.bench == "zeb":
            datasets = [d.strip() for d in args.datasets.split(",") if d.strip()] if args.datasets else None
            extra = dict(datasets=datasets, max_pairs_per_dataset=args.max_pairs_per_dataset)
        pairs = BENCHMARKS[args.bench].load_pairs(args.data_root, args.max_pairs, **extra)
    except (DatasetError, ValueError, OSError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    note = None
    if args.bench == "aerialmega" and args.max_pairs is None:
        note = f"all {len(pairs)} pairs; the official script scores only the first 300 (--max-pairs 300)"
        if distributed.is_main_process():
            print(f"aerialmega: evaluating {note}", file=sys.stderr)
    if args.matcher == "spider" and distributed.is_main_process():
        print("the first batch compiles SPIDER's pass first (XLA); later batches reuse it", file=sys.stderr, flush=True)
    summary, rows = run_benchmark(args.bench, pairs, matcher, seed=args.seed, batch=batch, estimator=estimator)
    if not distributed.is_main_process():
        return 0
    skip = ("out", *MULTIHOST) if args.matcher == "spider" else ("out", *MULTIHOST, *SPIDER_ONLY)
    config = {k: v for k, v in vars(args).items() if k not in skip} | matcher.describe()
    config |= {"batch": batch, "devices_per_process": n_dev, "processes": jax.process_count()}
    if note:
        config["pairs_note"] = note
    out = args.out or f"results/{args.bench}_{args.matcher}.json"
    json_path, csv_path = write_outputs(out, summary, rows, config)
    metrics = " ".join(f"{k}={v:.2f}" for k, v in summary.items() if k.startswith(("auc", "mma")))
    for name, d in summary.get("per_dataset", {}).items():
        aucs = " ".join(f"auc{t}={d[f'auc{t}']:.2f}" for t in (5, 10, 20))
        print(f"  {name:>16} {d['n_pairs']:5d} pairs: {aucs}")
    est = summary["estimator"]["name"]
    print(f"{args.bench} [{args.matcher}, {est}] {summary['n_pairs']} pairs: {metrics} -> {json_path}, {csv_path}")
    return 0
