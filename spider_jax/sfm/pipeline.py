"""``calibrate``: a folder of images to a COLMAP model (the stages of ``calibrate.py``).

Stages (each timed, each with a progress bar where it loops): images (list and check), pairs, matching
(into the per-pair cache: an interrupted run resumes, a re-run with other mapping options re-maps
without re-matching), keypoints (dense to sparse, two streaming passes over the cache), database
(cameras, images, keypoints, matches), verification, mapping, scores (``gt_dir``).

Outputs in ``out_dir``: ``database.db``, ``sparse/0`` (binary and text), ``pairs.txt``, ``matches/``
and ``summary.json``. ``summary.json`` and ``sparse/0`` of an earlier run are removed when a run starts
and written atomically (temporary name, then ``os.replace``) only when it succeeds, so an interrupted
or failed run never leaves a model that looks complete.
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np

from spider_jax.sfm import CalibrationError
from spider_jax.sfm.cache import MatchCache
from spider_jax.sfm.features import KeypointIndex
from spider_jax.sfm.images import atomic_write_json, list_images
from spider_jax.sfm.matching import match_pairs_to_cache
from spider_jax.sfm.pairs import SpiderGlobalDescriptor, make_pairs, parse_pairs_spec, thumbnail_descriptor


def default_cell(matcher_name: str, width: int, height: int) -> float:
    """Keypoint cell in pixels: exact keypoints for SIFT, one pixel for the (fully dense) oracle, and for
    SPIDER ``max(W, H) / 192`` (2.7 px at the matcher's 512 resolution).

    Tracks form when a cell is hit by several pairs: with ~5000 warp samples per 512x384 pair SPIDER
    hits ~2.5 % of the pixels. Measured on the 8-view oracle scene at 96x128 with that sampling rate and
    0.5 px noise: 1 px cells register 2 of 8 views, 2 px cells 8/8 (largest rotation error 0.64 deg), 4 px
    8/8 (0.60 deg); at a 10 % rate 1/2/4 px give 0.29/0.26/0.79 deg: big cells cost accuracy, small ones
    tracks.
    """
    if matcher_name == "sift":
        return 0.0
    if matcher_name == "oracle":
        return 1.0
    return max(1.0, max(width, height) / 192)


def _progress(enabled: bool):
    if not enabled:
        return None
    from spider_jax.matchers import PairProgress

    return PairProgress


def calibrate(image_dir, out_dir, matcher, *, pairs="exhaustive", mapper="incremental", camera_model="SIMPLE_RADIAL",
              single_camera=False, camera_params="", intrinsics=None, gt_dir=None, cell=None, min_conf=0.0,
              batch=1, seed=0, progress=True, config=None, max_error=4.0, rematch=False,
              min_registered=3) -> dict:  # fmt: skip
    """Run every stage; returns the summary (also written to ``out_dir/summary.json`` by process 0).

    Args:
      matcher: a pair matcher (``match_pairs``, ``describe``, ``name``; see :mod:`spider_jax.sfm.matching`).
      pairs: ``exhaustive``, ``sequential:K`` or ``retrieval:K``. mapper: ``incremental`` or ``global``.
      camera_params: COLMAP parameter string of ``camera_model`` (known intrinsics for every image).
      intrinsics: name -> OpenCV ``K`` of known per-image intrinsics.
      cell: keypoint cell in pixels (:mod:`spider_jax.sfm.features`); ``None``: :func:`default_cell`.
      min_conf: matches below this confidence are dropped before the keypoints are built.
      batch: pairs per matcher call (SPIDER: one forward of same-size pairs over the data mesh).
      config: extra entries of the summary's ``config`` and of the match cache's key (e.g. the weights).
      rematch: delete the match cache first.
      min_registered: fewer registered images (at most the number of images) is a failure, not a model: a
        two-view model is what spurious matches that pass verification typically give.

    Raises:
      CalibrationError: bad input or a failed stage (the message says which and why).
    """
    seconds: dict = {}
    try:
        return _calibrate(seconds, image_dir, out_dir, matcher, pairs, mapper, camera_model, single_camera,
                          camera_params, intrinsics, gt_dir, cell, min_conf, batch, seed, progress, config, max_error,
                          rematch, min_registered)  # fmt: skip
    except CalibrationError as e:
        e.seconds = {k: round(v, 3) for k, v in seconds.items()}  # the stages that ran (the benchmark reads them)
        raise


def _calibrate(seconds, image_dir, out_dir, matcher, pairs, mapper, camera_model, single_camera, camera_params,
               intrinsics, gt_dir, cell, min_conf, batch, seed, progress, config, max_error, rematch,
               min_registered):  # fmt: skip
    import jax

    main = jax.process_index() == 0
    prog = _progress(progress and main)
    t_all = t = time.perf_counter()
    parse_pairs_spec(pairs)
    if main:  # before hours of matching, not after
        from spider_jax.sfm.database import require_pycolmap

        require_pycolmap()
    images = list_images(image_dir)
    n = len(images)
    seconds["images"] = time.perf_counter() - t
    if gt_dir is not None and not os.path.isdir(gt_dir):
        raise CalibrationError(f"--gt {gt_dir}: not a directory")
    os.makedirs(out_dir, exist_ok=True)
    if main:  # a run that fails or is interrupted leaves no model of an earlier run that looks like its own
        for stale in ("summary.json", "database.db", "pairs.txt"):
            if os.path.exists(os.path.join(out_dir, stale)):
                os.remove(os.path.join(out_dir, stale))
        shutil.rmtree(os.path.join(out_dir, "sparse", "0"), ignore_errors=True)
        if rematch:
            shutil.rmtree(os.path.join(out_dir, "matches"), ignore_errors=True)
    if jax.process_count() > 1:  # the other hosts write into matches/ only after process 0 cleaned up
        from spider_jax import distributed

        distributed.barrier()

    # -- pairs
    t = time.perf_counter()
    descriptors = None
    if parse_pairs_spec(pairs)[0] == "retrieval":
        from spider_jax.preprocess import load_image

        describe = SpiderGlobalDescriptor(matcher.matcher) if hasattr(matcher, "matcher") else thumbnail_descriptor
        bar = prog(n, "retrieval") if prog else None
        descriptors = []
        for im in images:
            descriptors.append(describe(load_image(im.path)))
            if bar:
                bar.update()
        descriptors = np.stack(descriptors)
    pair_list = make_pairs(pairs, n, descriptors)
    seconds["pairs"] = time.perf_counter() - t

    # -- matching
    cache_config = {**matcher.describe(), **(config or {})}
    cache = MatchCache(out_dir, cache_config)
    t = time.perf_counter()
    match_stats = match_pairs_to_cache(images, pair_list, matcher, cache, batch=batch, seed=seed, progress=prog)
    seconds["matching"] = time.perf_counter() - t
    if not main:
        return {}

    # -- keypoints: two streaming passes over the cache
    t = time.perf_counter()
    if cell is None:
        cells = [default_cell(getattr(matcher, "name", "spider"), im.width, im.height) for im in images]
    else:
        cells = [float(cell)] * n
    index = KeypointIndex([im.width for im in images], cells, min_conf=min_conf)
    bar = prog(len(pair_list), "keypoints") if prog else None
    raw = 0
    for i, j in pair_list:
        k0, k1, c = cache.get(images[i].name, images[j].name)
        raw += len(c)
        index.add(i, j, k0, k1, c)
        if bar:
            bar.update()
    index.finalize()
    seconds["keypoints"] = time.perf_counter() - t

    # -- database
    t = time.perf_counter()
    from spider_jax.sfm import database as dbm
    from spider_jax.sfm.mapping import run_mapper, write_model

    db_tmp = os.path.join(out_dir, f"database.db.tmp{os.getpid()}")
    ids = dbm.create_database(db_tmp, image_dir, images, camera_model=camera_model, single_camera=single_camera,
                              camera_params=camera_params, intrinsics=intrinsics)  # fmt: skip

    def pair_iter():
        for i, j in pair_list:
            k0, k1, c = cache.get(images[i].name, images[j].name)
            yield images[i].name, images[j].name, index.pair_matches(i, j, k0, k1, c)

    names = [im.name for im in images]
    feat_stats = dbm.write_features(db_tmp, ids, names, index.keypoints, pair_iter())
    written = feat_stats.pop("written_pairs")
    seconds["database"] = time.perf_counter() - t
    if not written:
        os.remove(db_tmp)
        raise CalibrationError(f"no pair of the {n} images has a single match: nothing to calibrate")

    # -- verification
    t = time.perf_counter()
    ver = dbm.verify(db_tmp, os.path.join(out_dir, "pairs.txt"), written, max_error=max_error, seed=seed)
    db_path = os.path.join(out_dir, "database.db")
    os.replace(db_tmp, db_path)
    seconds["verification"] = time.perf_counter() - t
    if ver["verified_pairs"] == 0:
        raise CalibrationError(
            f"no pair of the {n} images passed geometric verification ({len(written)} pairs had matches): "
            "the images do not overlap, or the matcher failed on them"
        )

    # -- mapping
    t = time.perf_counter()
    work = os.path.join(out_dir, ".mapping")
    try:
        rec, n_models = run_mapper(db_path, image_dir, work, mapper=mapper, n_images=n, seed=seed)
    except CalibrationError as e:
        shutil.rmtree(work, ignore_errors=True)
        counts = f"{ver['verified_pairs']} of {len(written)} matched pairs verified, {ver['inlier_matches']} inliers"
        raise CalibrationError(f"{e} [{counts}; the database is kept in {db_path}]") from e
    shutil.rmtree(work, ignore_errors=True)
    seconds["mapping"] = time.perf_counter() - t

    # -- scores
    scores = None
    if gt_dir is not None:
        t = time.perf_counter()
        from spider_jax.sfm.scores import poses_of, read_model, score_poses

        gt = poses_of(read_model(gt_dir))
        unknown = sorted(set(gt) - set(names))
        if len(unknown) == len(gt):
            raise CalibrationError(f"--gt {gt_dir}: none of its {len(gt)} image names is in {image_dir}")
        scores = score_poses(gt, poses_of(rec))
        scores["gt_images_not_in_input"] = unknown
        seconds["scores"] = time.perf_counter() - t

    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    if len(registered) < min(min_registered, n):
        raise CalibrationError(
            f"only {len(registered)} of {n} images registered (--min-registered {min_registered}): no model written "
            f"[{ver['verified_pairs']} of {len(written)} matched pairs verified; the database is kept in {db_path}]"
        )
    model_dir = write_model(rec, os.path.join(out_dir, "sparse"))
    seconds["total"] = time.perf_counter() - t_all
    n_pairs = len(pair_list)
    summary = {
        "registered": len(registered),
        "n_images": n,
        "points3d": rec.num_points3D(),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "throughput": {
            "match_pairs_per_s": match_stats["matched_now"] / max(seconds["matching"], 1e-9),
            "keypoints_pairs_per_s": n_pairs / max(seconds["keypoints"], 1e-9),
            "mapping_images_per_s": len(registered) / max(seconds["mapping"], 1e-9),
            "total_images_per_s": n / max(seconds["total"], 1e-9),
        },
        "unregistered": sorted(set(names) - registered),
        "n_pairs": n_pairs,
        "pairs_matched_now": match_stats["matched_now"],
        "pairs_from_cache": match_stats["cached_before"],
        "raw_matches": raw,
        "n_keypoints": int(sum(len(k) for k in index.keypoints)),
        **feat_stats,
        "n_verified_pairs": ver["verified_pairs"],
        "inlier_matches": ver["inlier_matches"],
        "n_models": n_models,
        "model": os.path.relpath(model_dir, out_dir),
        "config": {
            "pairs": pairs,
            "mapper": mapper,
            "camera_model": camera_model,
            "single_camera": single_camera,
            "cell": cells[0] if len(set(cells)) == 1 else "per image",
            "min_conf": min_conf,
            "batch": batch,
            "seed": seed,
            "processes": jax.process_count(),
            **cache_config,
        },
    }
    if scores is not None:
        summary["scores"] = scores
    atomic_write_json(os.path.join(out_dir, "summary.json"), summary)
    return summary
