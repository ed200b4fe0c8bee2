"""calibrate.py at 100 to 1,000 views of a long capture: per-stage time and peak RSS, registered fraction
and AUC@30 against the truth.

    PYTHONPATH=. python bench/calibrate_scale.py --render 1000 --workdir /tmp/calib_scale
    PYTHONPATH=. python bench/calibrate_scale.py --views 300 --matcher oracle --pairs sequential:5 \\
        --mapper global --workdir /tmp/calib_scale

The scene is :func:`spider_jax.testing.scenes.write_corridor_scene`: a camera walking down a textured
corridor (0.5 units a view) looking ahead-left at a wall with boxes, so view i overlaps only its ~8
neighbours on each side. It is rendered once (``--render N``, flat memory: views are written as they
are rendered) and the first ``--views`` views are calibrated (their own folder of symlinks and true
model). One run per process (its peak RSS is its own); prints one JSON line: the summary's stage
timings, ``peak_rss_mb`` per stage (``/proc/self/status`` VmRSS sampled every 20 ms by a thread while
each stage of :func:`spider_jax.sfm.pipeline.calibrate` runs; the process's RSS, so a stage also carries
what earlier stages left allocated), ``rss_start_mb`` per stage, the process's ``VmHWM``, the registered
fraction and ``scores`` (AUC@30 etc., :func:`spider_jax.sfm.scores.score_poses`).

``--matcher oracle`` is :class:`spider_jax.testing.scenes.OracleMatcher` through the pair-matcher
(SPIDER) interface: true dense matches every ``--stride`` pixels, ``--noise`` px of noise, keypoint cell
``--cell`` (default: the stride; calibrate's 1 px default made the global mapper's positioning ten
times slower at 100 views, its many two-view tracks). ``--matcher sift`` is OpenCV SIFT
(:class:`spider_jax.sfm.matching.CachedSiftMatcher`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import sys
import threading
import time


def _rss_kb(field: str = "VmRSS") -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


class StageRSS:
    """Peak VmRSS per stage: a thread samples while :meth:`stage` says which stage runs."""

    def __init__(self, period_s: float = 0.02):
        self.period_s, self.current = period_s, "setup"
        self.peak: dict = {}
        self.start: dict = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _sample(self):
        rss = _rss_kb()
        self.peak[self.current] = max(self.peak.get(self.current, 0), rss)

    def _loop(self):
        while not self._stop.wait(self.period_s):
            self._sample()

    @contextlib.contextmanager
    def stage(self, name: str):
        prev = self.current
        self._sample()
        self.current = name
        self.start[name] = _rss_kb()
        self._sample()
        try:
            yield
        finally:
            self._sample()
            self.current = prev

    def stop(self) -> dict:
        self._stop.set()
        self._thread.join()
        mb = lambda d: {k: round(v / 1024, 1) for k, v in d.items()}  # noqa: E731
        return {"peak_rss_mb": mb(self.peak), "rss_start_mb": mb(self.start), "vm_hwm_mb": _rss_kb("VmHWM") / 1024}


def _scene_root(args) -> str:
    return os.path.join(args.workdir, f"corridor_{args.size}_step{args.step}_seed{args.seed}")


def render(args) -> dict:
    from spider_jax.testing.scenes import write_corridor_scene

    H, W = (int(v) for v in args.size.split("x"))
    t0 = time.perf_counter()
    write_corridor_scene(_scene_root(args), args.render, H=H, W=W, seed=args.seed, step=args.step)
    return {"rendered": args.render, "seconds": time.perf_counter() - t0, "vm_hwm_mb": _rss_kb("VmHWM") / 1024}


def _views(args):
    """The first ``args.views`` views: ``(scene, image dir of symlinks, gt dir)``."""
    from spider_jax.testing.scenes import read_corridor_scene, write_colmap_text_model

    root = _scene_root(args)
    scene = read_corridor_scene(root, args.views)
    if len(scene.names) < args.views:
        raise SystemExit(f"{root} has {len(scene.names)} views: run --render {args.views} first")
    sub = os.path.join(args.workdir, _views_dir(args))
    img_dir = os.path.join(sub, "images")
    os.makedirs(img_dir, exist_ok=True)
    for name in scene.names:
        link = os.path.join(img_dir, name)
        if not os.path.lexists(link):
            os.symlink(os.path.join(root, "images", name), link)
    H, W = scene.images.shape[1:3]
    gt = write_colmap_text_model(os.path.join(sub, "gt"), scene.names, scene.cam2world, scene.K, H, W)
    return scene, img_dir, gt


def near_scores(model_dir, gt_dir, max_gap: int = 10) -> dict:
    """AUC@30 over the pairs at most ``max_gap`` views apart (local accuracy: the all-pairs AUC of a long
    path is dominated by the drift between its far ends), with :func:`spider_jax.sfm.scores.pair_errors`
    on each window of ``max_gap + 1`` views, each pair counted once."""
    import numpy as np

    from spider_jax.sfm.scores import pair_errors, poses_of, read_model

    gt, est = poses_of(read_model(gt_dir)), poses_of(read_model(model_dir))
    names = sorted(gt)
    errors = []
    for a in range(len(names) - 1):
        window = names[a : a + max_gap + 1]
        pairs, e_r, e_t = pair_errors({n: gt[n] for n in window}, est)
        errors += [max(r, t) for (n0, _), r, t in zip(pairs, e_r, e_t) if n0 == names[a]]
    e = np.array(errors)
    return {f"auc30_within{max_gap}": 100 * float(np.mean([np.mean(e < t) for t in range(1, 31)]))}


def run_one(args) -> dict:
    from spider_jax.sfm import CalibrationError, pipeline
    from spider_jax.sfm.matching import make_calibration_matcher
    from spider_jax.testing.scenes import OracleMatcher

    rss = StageRSS()
    orig_timed = pipeline._Run.timed

    @contextlib.contextmanager
    def timed(self, stage):
        with rss.stage(stage), orig_timed(self, stage):
            yield

    pipeline._Run.timed = timed
    scene, img_dir, gt = _views(args)
    if args.matcher == "oracle":
        matcher, extra = OracleMatcher(scene, stride=args.stride, noise_px=args.noise, seed=args.seed), {}
    else:
        matcher, extra = make_calibration_matcher("sift")
    cell = args.cell if args.cell is not None else (float(args.stride) if args.matcher == "oracle" else None)
    tag = f"{args.matcher}_{args.pairs.replace(':', '')}_{args.mapper}" + (f"_cell{cell:g}" if cell is not None else "")
    out = os.path.join(args.workdir, f"out_{args.views}_{tag}")
    row = {"matcher": args.matcher, "views": args.views, "pairs_spec": args.pairs, "mapper": args.mapper,
           "size": args.size, "step": args.step, "cell": cell, "mapper_options": args.mapper_option}  # fmt: skip
    t0 = time.perf_counter()
    try:
        s = pipeline.calibrate(
            img_dir, out, matcher, pairs=args.pairs, mapper=args.mapper, camera_model="PINHOLE", single_camera=True,
            gt_dir=gt, batch=args.batch, progress=False, config=extra, rematch=True, overwrite=True, cell=cell,
            mapper_options=tuple(args.mapper_option),
        )  # fmt: skip
        sc = s["scores"]
        row |= {"registered": s["registered"], "registered_frac": s["registered"] / args.views, "n_pairs": s["n_pairs"]}
        row |= {"auc30": sc["auc30"], "rra5": sc["rra5"], "rta5": sc["rta5"], "seconds": s["seconds"]}
        row |= {k: s[k] for k in ("n_keypoints", "raw_matches", "matches", "n_verified_pairs", "points3d", "n_models")}
        row["mean_track_length"] = s["mean_track_length"]
        row |= near_scores(os.path.join(out, "sparse", "0"), gt)
    except CalibrationError as e:
        row |= {"error": str(e).splitlines()[0][:200], "seconds": getattr(e, "seconds", {})}
    row["wall_s"] = time.perf_counter() - t0
    row |= rss.stop()
    row["ru_maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if os.path.exists(os.path.join(out, "database.db")):
        row["database_mb"] = os.path.getsize(os.path.join(out, "database.db")) / 2**20
    return row


def merge_only(args) -> dict:
    """The keypoints stage alone, on the match cache of a finished run (``--merge-only OUT``), with
    ``--max-pending`` match ends held before compaction: its time and its RSS growth."""
    from spider_jax.sfm.cache import MatchCache
    from spider_jax.sfm.features import KeypointIndex
    from spider_jax.sfm.images import list_images
    from spider_jax.sfm.pairs import make_pairs

    with open(os.path.join(args.merge_only, "summary.json")) as f:
        summary = json.load(f)
    summary_dir = os.path.join(args.workdir, _views_dir(args), "images")
    images = list_images(summary_dir)
    with open(os.path.join(args.merge_only, "matches", "config.json")) as f:
        cache = MatchCache(args.merge_only, json.load(f))
    pairs = (
        make_pairs(summary["config"]["pairs"], len(images)) if summary["config"]["pairs"].startswith("seq") else None
    )
    if pairs is None:
        raise SystemExit("--merge-only reads sequential runs (their pairs are known without retrieval)")
    rss = StageRSS()
    t0 = time.perf_counter()
    with rss.stage("keypoints"):
        index = KeypointIndex([im.width for im in images], summary["config"]["cell"], max_pending=args.max_pending)
        for i, j in pairs:
            index.add(i, j, *cache.get(images[i].name, images[j].name))
        index.finalize()
    out = {"merge_only": args.merge_only, "images": summary_dir, "max_pending": args.max_pending}
    out |= {"seconds": time.perf_counter() - t0, "peak_pending": index.peak_pending}
    out |= {"n_keypoints": int(sum(len(k) for k in index.keypoints)), **rss.stop()}
    return out


def retrieval_only(args, max_gap: int = 8) -> dict:
    """The pairs stage alone: the fraction of ``--pairs retrieval:K`` pairs at most ``max_gap`` views apart
    (views overlap up to ~8 neighbours each side) with the colour thumbnail and with VLAD on SIFT
    (the descriptor calibrate uses without SPIDER), each with its time and peak RSS."""
    import numpy as np

    from spider_jax.preprocess import load_image
    from spider_jax.sfm.images import list_images
    from spider_jax.sfm.pairs import SiftVladDescriptor, make_pairs, parse_pairs_spec, thumbnail_descriptor

    if parse_pairs_spec(args.pairs)[0] != "retrieval":
        raise SystemExit("--retrieval-only measures --pairs retrieval:K")
    _, img_dir, _ = _views(args)
    images = list_images(img_dir)
    out = {"retrieval_only": args.pairs, "views": len(images), "max_gap": max_gap}
    rss = StageRSS()
    for name in ("thumbnail", "sift_vlad"):
        t0 = time.perf_counter()
        with rss.stage(name):
            describe = thumbnail_descriptor
            if name == "sift_vlad":
                describe = SiftVladDescriptor(seed=args.seed).fit((load_image(im.path) for im in images), len(images))
            d = np.stack([describe(load_image(im.path)) for im in images])
            pairs = make_pairs(args.pairs, len(images), d)
        near = float(np.mean([j - i <= max_gap for i, j in pairs]))
        out[name] = {"n_pairs": len(pairs), "within": round(near, 4), "seconds": round(time.perf_counter() - t0, 2)}
    out["peak_rss_mb"] = rss.stop()["peak_rss_mb"]
    return out


def _views_dir(args) -> str:
    return f"views_{args.views}_{args.size}_step{args.step}_seed{args.seed}"


STAGES = ("pairs", "matching", "keypoints", "database", "verification", "mapping", "scores")


def table(rows) -> str:
    """Markdown: per stage ``seconds / peak RSS MB``, then registered, AUC@30 and the database size."""
    head = ["matcher", "pairs", "mapper", "views", "n pairs", *STAGES, "total s", "peak RSS MB", "DB MB",
            "registered", "AUC@30", "AUC@30 ≤10 apart"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        sec, rss = r.get("seconds", {}), r.get("peak_rss_mb", {})
        mapper = " ".join([r["mapper"], *r.get("mapper_options", [])])
        cells = [r["matcher"], r["pairs_spec"], mapper, r["views"], r.get("n_pairs", "-")]
        cells += [f"{sec[k]:.1f} / {rss.get(k, 0):.0f}" if k in sec else "-" for k in STAGES]
        cells += [
            f"{sec['total']:.0f}" if "total" in sec else "-",
            f"{r['vm_hwm_mb']:.0f}" if "vm_hwm_mb" in r else "-",
        ]
        cells.append(f"{r['database_mb']:.0f}" if "database_mb" in r else "-")
        if "registered" in r:
            cells += [f"{r['registered']}/{r['views']}", f"{r['auc30']:.1f}", f"{r.get('auc30_within10', 0):.1f}"]
        else:
            cells += ["fails: " + r.get("error", "?")[:60], "-", "-"]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--render", type=int, help="render this many views (once) and exit")
    ap.add_argument("--views", type=int, default=100)
    ap.add_argument("--matcher", default="oracle", choices=("oracle", "sift"))
    ap.add_argument("--pairs", default="sequential:5")
    ap.add_argument("--mapper", default="global", choices=("incremental", "global"))
    ap.add_argument("--mapper-option", action="append", default=[], metavar="NAME=VALUE", help="as calibrate.py's")
    ap.add_argument("--size", default="144x192", help="HxW of the rendered views")
    ap.add_argument("--step", type=float, default=0.5, help="corridor length between views")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=4, help="oracle: a match every STRIDE pixels")
    ap.add_argument("--noise", type=float, default=0.5, help="oracle: match noise in pixels")
    ap.add_argument(
        "--cell",
        type=float,
        help="keypoint cell in pixels (default: the stride for the oracle, calibrate's for SIFT: exact keypoints)",
    )
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--merge-only", help="time the keypoints stage alone on this finished run's match cache")
    ap.add_argument("--max-pending", type=int, default=1 << 20, help="--merge-only: KeypointIndex's max_pending")
    ap.add_argument(
        "--retrieval-only", action="store_true", help="the pairs stage alone: retrieval pairs within 8 views"
    )
    ap.add_argument("--workdir", default="/tmp/calib_scale")
    ap.add_argument("--jsonl", help="also append the row to this file")
    ap.add_argument("--table", help="print the Markdown table of the rows of this JSON-lines file and exit")
    args = ap.parse_args(argv)
    if args.table:
        with open(args.table) as f:
            print(table([json.loads(line) for line in f if line.strip()]))
        return 0
    os.makedirs(args.workdir, exist_ok=True)
    if args.render:
        row = render(args)
    else:
        row = merge_only(args) if args.merge_only else retrieval_only(args) if args.retrieval_only else run_one(args)
    line = json.dumps(row, default=float)
    print(line, flush=True)
    if args.jsonl:
        with open(args.jsonl, "a") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
