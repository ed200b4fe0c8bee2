"""Throughput of calibrate.py: images/s and pairs/s per stage, and its growth with the number of images.

    PYTHONPATH=. python bench/calibrate_bench.py --views 20 50 100 200 --matchers sift \\
        --size 192x256 --pairs sequential:3 --workdir /tmp/calib_bench
    PYTHONPATH=. python bench/calibrate_bench.py --views 20 50 --matchers spider-tiny --coarse-size 256

``spider`` is the released architecture with random weights, timed on the matching stage only
(``match_pairs_to_cache``, no mapping: random matches do not register), once pair by pair and once encoding
each image once (``--encode pairs once``), each in its own process:

    nice -n 10 env PYTHONPATH=. python bench/calibrate_bench.py --matchers spider --views 6 \
        --size 384x512 --coarse-size 512 --pairs sequential:2 exhaustive --batch 1

Each (matcher, number of views) runs in its own process (so its peak RSS is its own) on a synthetic
arc of views (:func:`spider_jax.testing.scenes.make_multiview_scene`, rendered once per size and kept in
``--workdir``), with the true model as ``--gt``. ``spider-tiny`` is the tiny architecture with random
weights: it measures matching speed only (random matches do not register, so its mapping stage fails
and is reported as such). Prints one JSON line per run and a Markdown table at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time

import numpy as np


def _scene(workdir, n, H, W):
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    root = os.path.join(workdir, f"scene_{n}_{H}x{W}")
    if not os.path.exists(os.path.join(root, "gt", "images.txt")):
        write_scene(make_multiview_scene(n, H=H, W=W, seed=0), os.path.join(root, "images"), os.path.join(root, "gt"))
    return root


def run_matching(args) -> dict:
    """``--matchers spider``: the matching stage alone (``match_pairs_to_cache`` into a fresh cache) of the
    released architecture with random weights, pair by pair (``--encode pairs``) or encoding each image once
    (``once``), timed after a warm-up pair (compilation). Retrieval pairs come from colour thumbnails (random
    weights retrieve nothing meaningful)."""
    from spider_jax.sfm.cache import MatchCache
    from spider_jax.sfm.images import list_images
    from spider_jax.sfm.matching import make_calibration_matcher, match_pairs_to_cache
    from spider_jax.sfm.pairs import make_pairs, thumbnail_descriptor

    H, W = (int(v) for v in args.size.split("x"))
    root = _scene(args.workdir, args.n, H, W)
    images = list_images(os.path.join(root, "images"))
    desc = None
    if args.pairs.startswith("retrieval"):
        from spider_jax.preprocess import load_image

        desc = np.stack([thumbnail_descriptor(load_image(im.path)) for im in images])
    pairs = make_pairs(args.pairs, len(images), desc)
    t0 = time.perf_counter()
    matcher, _ = make_calibration_matcher(
        "spider", random_weights=True, config=None, coarse_size=args.coarse_size, num=args.num,
        encode_once=args.encode == "once", bn_mode=args.bn, cache_bytes=int(args.cache_gb * 2**30),
    )  # fmt: skip
    build_s = time.perf_counter() - t0
    spec = args.pairs.replace(":", "")
    out = os.path.join(args.workdir, f"out_spider_{args.encode}_{args.bn}_{args.n}_{H}x{W}_{spec}")
    # warm-up: compile (and XLA:CPU's slow first run) on one pair outside the timing, then an empty cache
    for folder in (out, out + "_warmup"):  # a warm-up pair read from an earlier run's cache would compile nothing
        shutil.rmtree(folder, ignore_errors=True)
    t0 = time.perf_counter()
    match_pairs_to_cache(images, pairs[:1], matcher, MatchCache(out + "_warmup", {}), batch=args.batch)
    warmup_s = time.perf_counter() - t0
    if matcher.cache is not None:
        matcher.cache = type(matcher.cache)(matcher.cache.max_bytes)
    timed = pairs
    if args.encode == "pairs" and args.sample_pairs and args.sample_pairs < len(pairs):
        timed = [pairs[i] for i in np.unique(np.linspace(0, len(pairs) - 1, args.sample_pairs).round().astype(int))]
    stats = match_pairs_to_cache(images, timed, matcher, MatchCache(out, {}), batch=args.batch)
    row = {"matcher": f"spider/{args.encode}", "views": args.n, "size": args.size, "pairs_spec": args.pairs}
    row["bn_mode"] = args.bn
    if args.encode == "once":
        row["cache_gb"] = args.cache_gb
    row |= {"pairs": len(pairs), "pairs_timed": len(timed), "build_s": build_s, "warmup_s": warmup_s}
    row["seconds"] = {"matching": stats["seconds"]}
    row["pairs_per_s"] = {"matching": len(timed) / stats["seconds"]}
    if len(timed) == len(pairs):
        row["images_per_s"] = {"matching": args.n / stats["seconds"]}
    if matcher.cache is not None:
        row |= {"encodes": matcher.cache.encodes, "cache_hits": matcher.cache.hits}
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def run_one(args) -> dict:
    """One run in this process (``--child``): returns the row of the table."""
    if args.matcher == "spider":
        return run_matching(args)
    from spider_jax.sfm import CalibrationError
    from spider_jax.sfm.matching import make_calibration_matcher
    from spider_jax.sfm.pipeline import calibrate

    H, W = (int(v) for v in args.size.split("x"))
    t0 = time.perf_counter()
    root = _scene(args.workdir, args.n, H, W)
    render_s = time.perf_counter() - t0
    out = os.path.join(args.workdir, f"out_{args.matcher}_{args.n}_{H}x{W}")
    if args.matcher == "sift":
        matcher, extra = make_calibration_matcher("sift")
    else:
        matcher, extra = make_calibration_matcher(
            "spider", random_weights=True, config="tiny", coarse_size=args.coarse_size, num=args.num
        )
    row = {"matcher": args.matcher, "views": args.n, "size": args.size, "pairs_spec": args.pairs, "render_s": render_s}
    try:
        s = calibrate(
            os.path.join(root, "images"), out, matcher, pairs=args.pairs, camera_model="PINHOLE", single_camera=True,
            gt_dir=os.path.join(root, "gt"), batch=args.batch, progress=False, config=extra, rematch=True,
            overwrite=True,
        )  # fmt: skip
        row |= {"registered": s["registered"], "pairs": s["n_pairs"], "seconds": s["seconds"]}
        row |= {"points3d": s["points3d"], "auc30": s["scores"]["auc30"], "rra5": s["scores"]["rra5"]}
        row["max_rot_err_deg"] = s["scores"]["max_rotation_error_deg"]
    except CalibrationError as e:
        row |= {"error": str(e).splitlines()[0][:160], "seconds": getattr(e, "seconds", {})}
        from spider_jax.sfm.pairs import make_pairs

        row["pairs"] = len(make_pairs(args.pairs, args.n)) if not args.pairs.startswith("retrieval") else None
    sec = row["seconds"]
    row["images_per_s"] = {k: args.n / v for k, v in sec.items() if v > 0 and k in ("matching", "mapping", "total")}
    if row.get("pairs"):
        row["pairs_per_s"] = {k: row["pairs"] / v for k, v in sec.items() if v > 0 and k in ("matching", "keypoints",
                                                                                           "verification")}  # fmt: skip
    row["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, nargs="+", default=[20, 50, 100, 200])
    ap.add_argument("--matchers", nargs="+", default=["sift"], choices=("sift", "spider-tiny", "spider"))
    ap.add_argument("--size", default="192x256", help="HxW of the rendered views")
    ap.add_argument("--pairs", nargs="+", default=["sequential:3"])
    ap.add_argument("--encode", nargs="+", default=["pairs", "once"], choices=("pairs", "once"),
                    help="spider: pair by pair and/or each image once")  # fmt: skip
    ap.add_argument("--coarse-size", type=int, default=256, help="spider-tiny: matcher resolution")
    ap.add_argument("--num", type=int, default=2000, help="spider-tiny: warp samples per pair")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--bn", default="official", choices=("official", "eval"), help="spider: BatchNorm mode")
    ap.add_argument("--cache-gb", type=float, default=1.0, help="spider, --encode once: the per-image cache (GiB)")
    ap.add_argument(
        "--sample-pairs",
        type=int,
        help="spider, --encode pairs: time this many of the pairs, evenly "
        "spaced (every pair pass is the same work, so a sample gives the rate of all)",
    )
    ap.add_argument("--workdir", default="/tmp/calib_bench")
    ap.add_argument("--out", help="write the rows as JSON here")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--matcher", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if not args.cache_gb > 0:
        ap.error(f"--cache-gb must be positive, got {args.cache_gb}")
    if args.sample_pairs is not None and args.sample_pairs < 1:
        ap.error(f"--sample-pairs must be at least 1, got {args.sample_pairs}")
    os.makedirs(args.workdir, exist_ok=True)
    if args.child:
        args.pairs, args.encode = args.pairs[0], args.encode[0]
        print("ROW " + json.dumps(run_one(args), default=float), flush=True)
        return 0
    rows = []
    runs = [(m, n, p, e) for m in args.matchers for p in args.pairs for n in args.views
            for e in (args.encode if m == "spider" else ["pairs"])]  # fmt: skip
    for matcher, n, pairs, encode in runs:
        cmd = [sys.executable, __file__, "--child", "--n", str(n), "--matcher", matcher, "--size", args.size,
               "--pairs", pairs, "--coarse-size", str(args.coarse_size), "--num", str(args.num),
               "--batch", str(args.batch), "--workdir", args.workdir, "--encode", encode, "--bn", args.bn,
               "--cache-gb", str(args.cache_gb)] + (["--sample-pairs", str(args.sample_pairs)]
                                                    if args.sample_pairs else [])  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("ROW ")]
        if proc.returncode or not lines:
            print(proc.stderr[-3000:], file=sys.stderr)
            return 1
        row = json.loads(lines[-1][4:])
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=1)
    if any(r["matcher"].startswith("spider/") for r in rows):
        print("\n| matcher | views | pairs spec | pairs (timed) | encodes | match s | match pairs/s | peak RSS MB |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            if r["matcher"].startswith("spider/"):
                timed = r.get("pairs_timed", r["pairs"])
                cells = [r["matcher"], r["views"], r["pairs_spec"], f"{r['pairs']} ({timed})",
                         r.get("encodes", 2 * timed),
                         f"{r['seconds']['matching']:.1f}", f"{r['pairs_per_s']['matching']:.4f}",
                         f"{r['peak_rss_mb']:.0f}"]  # fmt: skip
                print("| " + " | ".join(str(c) for c in cells) + " |")
        rows = [r for r in rows if not r["matcher"].startswith("spider/")]
        if not rows:
            return 0
    print("\n| matcher | views | pairs | registered | match pairs/s | keypoints pairs/s | verify pairs/s | "
          "mapping s | total s | total images/s | peak RSS MB |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        s, pps = r["seconds"], r.get("pairs_per_s", {})
        reg = r.get("registered", "fails (" + r.get("error", "")[:30] + ")")
        cells = [r["matcher"], r["views"], r.get("pairs"), reg, f"{pps.get('matching', 0):.1f}",
                 f"{pps.get('keypoints', 0):.0f}", f"{pps.get('verification', 0):.1f}", f"{s.get('mapping', 0):.1f}",
                 f"{s.get('total', sum(s.values())):.1f}", f"{r['images_per_s'].get('total', 0):.2f}",
                 f"{r['peak_rss_mb']:.0f}"]  # fmt: skip
        print("| " + " | ".join(str(c) for c in cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
