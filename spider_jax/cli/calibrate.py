"""From a folder of images to calibrated cameras: SPIDER (or SIFT) matches, then COLMAP through pycolmap.

    spider-calibrate IMAGES_DIR --out OUT_DIR [--matcher spider --weights DIR | --matcher sift]
        [--pairs exhaustive | sequential:K | retrieval:K] [--mapper incremental | global]
        [--camera-model PINHOLE|SIMPLE_RADIAL|OPENCV] [--camera-mode auto|single|per-folder|per-image]
        [--camera-params P1,P2,... [--refine-intrinsics]]
        [--res low|high] [--gt MODEL_DIR] [--overwrite] [--rematch] [--quiet] [--no-preview]

Writes ``OUT_DIR/database.db``, ``OUT_DIR/sparse/0`` (COLMAP model, binary and text; open it with
``pycolmap.Reconstruction`` or the COLMAP GUI: File > Import model), ``OUT_DIR/preview.png`` (the cameras and
points from above and from the side, with registered images, reprojection error and, with ``--gt``, AUC@30),
``OUT_DIR/scene.glb`` (the same scene for a glTF viewer or gradio's ``gr.Model3D``; needs trimesh, else
skipped with a warning) and ``OUT_DIR/summary.json``. Matches
are cached per pair in ``OUT_DIR/matches``, each entry bound to its two images' contents: an interrupted run
resumes (and says so), a re-run re-maps without re-matching, a changed image re-matches only its pairs. An
``OUT_DIR`` with a finished model is refused unless ``--overwrite``, which keeps the earlier model until the
new one is complete. Needs pycolmap (``pip install -e '.[sfm]'``). Stages: :mod:`spider_jax.sfm.pipeline`.
SPIDER's batches are split over all local devices and, under ``jax.distributed``
(``--coordinator/--num-processes/--process-id``, SLURM, MPI), over hosts sharing ``OUT_DIR``.
``python calibrate.py`` runs the same command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from spider_jax import distributed

# COLMAP's parameter order of each --camera-model (pycolmap's Camera.params_info; a test keeps them equal).
CAMERA_PARAMS_ORDER = {"PINHOLE": "fx,fy,cx,cy", "SIMPLE_RADIAL": "f,cx,cy,k", "OPENCV": "fx,fy,cx,cy,k1,k2,p1,p2"}
CAMERA_PARAMS_HELP = "\n".join(f"  {m}: {order}" for m, order in CAMERA_PARAMS_ORDER.items())


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-calibrate", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawTextHelpFormatter)  # fmt: skip
    ap.add_argument("images", help="folder of images (searched recursively; names relative to it)")
    ap.add_argument(
        "--out", required=True, help="output folder (database.db, sparse/0, preview.png, scene.glb, summary.json, ...)"
    )
    ap.add_argument("--matcher", default="spider", choices=("spider", "sift"),
                    help="the pair matcher: spider (default; needs --weights or --random-weights) or sift")  # fmt: skip
    ap.add_argument("--weights", help="converted spider_jax checkpoint directory (--matcher spider)")
    ap.add_argument("--random-weights", action="store_true", help="random SPIDER weights (smoke tests only)")
    ap.add_argument("--config", help="SpiderConfig/fixture JSON or 'tiny' for --random-weights")
    ap.add_argument("--pairs", default="exhaustive",
                    help="which pairs are matched: exhaustive (default, all pairs), sequential:K (each image\n"
                    "with its next K in name order) or retrieval:K (each image with its K most similar)")  # fmt: skip
    ap.add_argument("--mapper", default="incremental", choices=("incremental", "global"),
                    help="COLMAP's mapper: incremental (default) or global")  # fmt: skip
    ap.add_argument(
        "--mapper-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a pycolmap mapper option, as COLMAP's --Mapper.NAME (repeatable), e.g. init_min_tri_angle=8",
    )
    ap.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=("PINHOLE", "SIMPLE_RADIAL", "OPENCV"),
                    help="COLMAP camera model of every camera: %(choices)s (default SIMPLE_RADIAL)")  # fmt: skip
    ap.add_argument("--camera-mode", default="auto", choices=("auto", "single", "per-folder", "per-image"),
                    help="which images share a camera: auto (EXIF make/model/focal and size; without EXIF, "
                    "folder and size; the default), single, per-folder (folder and size), per-image")  # fmt: skip
    ap.add_argument("--single-camera", action="store_true", help="= --camera-mode single")
    ap.add_argument("--camera-params", default="", metavar="P1,P2,...",
                    help="known intrinsics of every image: COLMAP's parameters of --camera-model, in its order\n"
                    f"{CAMERA_PARAMS_HELP}\n(pixels; the image's corner is 0,0, so the centre of a 640x480 "
                    "image is 320,240);\nchecked before matching, held fixed by bundle adjustment "
                    "(see --refine-intrinsics); default: none, self-calibrated")  # fmt: skip
    ap.add_argument("--refine-intrinsics", action="store_true",
                    help="let bundle adjustment refine the --camera-params (default: held fixed); an explicit\n"
                    "--mapper-option ba_refine_focal_length=... (global: mapper.bundle_adjustment.refine_focal_length) "
                    "wins")  # fmt: skip
    ap.add_argument(
        "--res", default="low", choices=("low", "high"), help="SPIDER: low (default): 512; high: 512 + 1600 refinement"
    )
    ap.add_argument("--num-matches", type=int, default=5000, help="SPIDER warp samples per pair (default 5000)")
    ap.add_argument("--coarse-size", type=int, default=512,
                    help="SPIDER: long side of the low-resolution pass in pixels (default 512)")  # fmt: skip
    ap.add_argument("--encode-once", action=argparse.BooleanOptionalAction, default=True,
                    help="SPIDER: each image's per-image work once while the cache holds it (default); "
                    "--no-encode-once: both images of every pair, the pair-by-pair pass")  # fmt: skip
    ap.add_argument(
        "--cache-gb", type=float, default=1.0, help="SPIDER: bound of that per-image cache (GiB, default 1)"
    )
    ap.add_argument("--bn-mode", default="official", choices=("official", "eval"),
                    help="SPIDER BatchNorm: official (per-pair statistics, as the released evaluation) or eval "
                    "(running statistics: the VGG trunks are then per-image work that encode once reuses); "
                    "default official")  # fmt: skip
    ap.add_argument("--cell", type=float, help="keypoint cell in pixels (default: SIFT exact, SPIDER max(W,H)/192)")
    ap.add_argument(
        "--min-conf", type=float, default=0.0, help="drop matches below this confidence (default 0: keep all)"
    )
    ap.add_argument("--max-error", type=float, default=4.0, help="RANSAC threshold of the verification (px, default 4)")
    ap.add_argument("--gt", help="COLMAP model (text or binary) with the true poses: adds scores")
    ap.add_argument("--batch", type=int, help="pairs per forward pass per process (default: local devices)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the match sampling, the retrieval descriptor, the verification and the mapper "
                    "(default 0)")  # fmt: skip
    ap.add_argument("--min-registered", type=int, default=3, help="fewer registered images is a failure (default 3)")
    ap.add_argument("--rematch", action="store_true", help="delete the match cache first (a finished --out "
                    "also needs --overwrite)")  # fmt: skip
    ap.add_argument("--overwrite", action="store_true", help="replace the finished model in --out (kept until the "
                    "new one is complete; the match cache is reused)")  # fmt: skip
    ap.add_argument("--no-progress", action="store_true", help="no progress bars and no COLMAP logging")
    ap.add_argument("--quiet", action="store_true", help="--no-progress, and no notes: only errors and warnings")
    ap.add_argument("--no-preview", action="store_true",
                    help="write neither preview.png (cameras and points from above and from the side) nor "
                    "scene.glb (the same scene as glTF binary)")  # fmt: skip
    distributed.add_arguments(ap)
    return ap


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    distributed.initialize_from_args(args)
    import jax

    from spider_jax.sfm import CalibrationError, matching, pipeline

    n_dev = jax.local_device_count()
    if not args.cache_gb > 0:
        print(f"error: --cache-gb must be positive, got {args.cache_gb}", file=sys.stderr)
        return 2
    try:
        matcher, extra = matching.make_calibration_matcher(
            args.matcher, args.weights, args.random_weights, args.config, res=args.res, num=args.num_matches,
            coarse_size=args.coarse_size, n_devices=n_dev, encode_once=args.encode_once,
            cache_bytes=int(args.cache_gb * 2**30), bn_mode=args.bn_mode,
        )  # fmt: skip
        options = pipeline.CalibrationOptions(
            pairs=args.pairs, mapper=args.mapper, camera_model=args.camera_model, single_camera=args.single_camera,
            camera_mode=args.camera_mode, camera_params=args.camera_params, refine_intrinsics=args.refine_intrinsics,
            gt_dir=args.gt, cell=args.cell,
            min_conf=args.min_conf,
            batch=args.batch or n_dev, seed=args.seed, progress=not args.no_progress, config=extra,
            max_error=args.max_error, rematch=args.rematch, min_registered=args.min_registered,
            mapper_options=tuple(args.mapper_option),
            overwrite=args.overwrite, quiet=args.quiet, preview=not args.no_preview,
        )  # fmt: skip
        summary = pipeline.calibrate(args.images, args.out, matcher, options)
    except (CalibrationError, ValueError, OSError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not distributed.is_main_process():
        return 0
    line = {k: summary[k] for k in ("registered", "n_images", "points3d", "mean_track_length")}
    line["mean_reprojection_error"] = round(summary["mean_reprojection_error"], 3)
    if "scores" in summary:
        line |= {k: round(v, 1) for k, v in summary["scores"].items() if k.startswith(("rra", "rta", "auc"))}
        line["gt_images_left_out"] = summary["scores"]["gt_images_left_out"]  # not in the input: not scored
    print(json.dumps(line))
    if summary["unregistered"]:
        print(
            f"warning: {len(summary['unregistered'])} of {summary['n_images']} images were not registered: "
            + ", ".join(summary["unregistered"][:10]),
            file=sys.stderr,
        )
    print(f"model: {os.path.join(args.out, summary['model'])}, summary: {os.path.join(args.out, 'summary.json')}")
    return 0
