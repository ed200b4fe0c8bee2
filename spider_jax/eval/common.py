"""Shared pieces of the benchmarks: pair records, dataset-file checks, the pose loop and outputs.

Every benchmark module exposes ``LAYOUT`` (the expected files, printed with any dataset error) and
``load_pairs(root) -> list[PosePair]`` (or ``HomographyPair``). The matchers (:mod:`spider_jax.matchers`)
expose ``match_pairs(pairs, keys) -> list[Matches]`` with keypoints in pixels, centres at ``i + 0.5``
(:mod:`spider_jax.geometry.coords`).
"""

from __future__ import annotations

import csv
import json
import os
import time
from typing import NamedTuple

import jax
import numpy as np

from spider_jax.api import Matches
from spider_jax.geometry.estimators import Estimator, make_estimator
from spider_jax.geometry.pose import OPENCV_VERSION, benchmark_maps, pose_auc, repeated_pose_errors
from spider_jax.io import FileFormatError, UnsafePickleError, load_arrays
from spider_jax.matchers import PairProgress

POSE_THRESHOLDS = (5, 10, 20)


class DatasetError(Exception):
    """A missing or malformed benchmark file. The message names the file and the expected layout."""


class PosePair(NamedTuple):
    """One relative-pose pair: image paths, ``[3, 3]`` intrinsics of the stored images (pixels), and the
    ground-truth ``T_0to1 [3, 4]`` (camera 0 -> camera 1)."""

    name: str
    image0: str
    image1: str
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray


class HomographyPair(NamedTuple):
    """One homography pair: image paths and ``H_0to1 [3, 3]`` (image-0 pixels -> image-1 pixels, centres at
    integers as in HPatches)."""

    name: str
    image0: str
    image1: str
    H_0to1: np.ndarray


def dataset_error(path, problem: str, layout: str) -> DatasetError:
    return DatasetError(f"{path}: {problem}\n\nExpected layout:\n{layout}")


def require_file(path, layout: str) -> str:
    if not os.path.isfile(path):
        raise dataset_error(path, "file not found", layout)
    return str(path)


def load_npz(path, keys, layout: str) -> dict:
    """The values ``keys`` (all if ``None``) of an ``.npz``: a zip archive or a pickled dict (LoFTR's
    MegaDepth-1500 scene info), read with an allow-listed unpickler (:mod:`spider_jax.io`): a
    file that would run code is refused, naming the file and the global."""
    require_file(path, layout)
    try:
        data = load_arrays(path)
    except UnsafePickleError as e:
        raise DatasetError(str(e)) from e
    except (OSError, FileFormatError) as e:
        raise dataset_error(path, f"cannot read as .npz ({e})", layout) from e
    if keys is None:
        return dict(data)
    missing = [k for k in keys if k not in data]
    if missing:
        raise dataset_error(path, f"missing keys {missing} (has {sorted(data)})", layout)
    return {k: data[k] for k in keys}


def check_image_files(pairs, layout: str) -> None:
    """Fail early, naming the first missing image and how many are missing."""
    missing = [p for pair in pairs for p in (pair.image0, pair.image1) if not os.path.isfile(p)]
    if missing:
        raise dataset_error(missing[0], f"image not found ({len(set(missing))} missing images in all)", layout)


def matrix(value, shape, path, what: str, layout: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``; a larger 2-D array gives its top-left block
    (ScanNet's 4x4 intrinsics)."""
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.ndim != 2 or a.shape[0] < shape[0] or a.shape[1] < shape[1]:
        raise dataset_error(path, f"{what} is not a {shape[0]}x{shape[1]} matrix", layout)
    a = a[: shape[0], : shape[1]]
    if not np.isfinite(a).all():
        raise dataset_error(path, f"{what} has non-finite entries", layout)
    return a


# ---------------------------------------------------------------------------------------------- running
def chunks(items, size: int):
    for i in range(0, len(items), max(size, 1)):
        yield i, items[i : i + max(size, 1)]


def evaluate(pairs, matcher, score, *, seed: int = 42, batch: int = 1, label: str = "eval") -> list[dict]:
    """Match and score ``pairs``; returns one row per pair, in order, on every process.

    Each of the ``jax.process_count()`` processes takes pairs ``process_index, process_index + P, ...``
    (strided, so every process gets a similar mix of image sizes), matches them ``batch`` at a time on its
    own devices and scores them; the rows are then all-gathered (:func:`all_gather_json`), so results do
    not depend on the number of processes. Pair ``i`` draws its warp samples with
    ``fold_in(key(seed), i)`` and ``score(i, pair, matches)`` gets ``i`` for its own randomness, so
    results do not depend on ``batch`` either. Only process 0 draws the progress bar.
    """
    key, rank, count = jax.random.key(seed), jax.process_index(), jax.process_count()
    mine = list(range(rank, len(pairs), count))
    bar = PairProgress(len(mine), label if count == 1 else f"{label} [process 0 of {count}]")
    rows: dict[int, dict] = {}
    for _, idx in chunks(mine, batch):
        t0 = time.perf_counter()
        matches = matcher.match_pairs([pairs[i] for i in idx], [jax.random.fold_in(key, i) for i in idx])
        match_s = (time.perf_counter() - t0) / len(idx)
        for i, m in zip(idx, matches):
            rows[i] = {"pair": pairs[i].name, **score(i, pairs[i], m), "match_s": round(match_s, 4)}
            if rank == 0:
                bar.update()
    if count > 1:
        rows = {int(i): r for part in all_gather_json({str(i): r for i, r in rows.items()}) for i, r in part.items()}
    return [rows[i] for i in range(len(pairs))]


def all_gather_json(obj) -> list:
    """``obj`` (JSON-serialisable; floats may be inf/nan) of every process, in process order.

    Two ``process_allgather`` collectives (the byte lengths, then the padded bytes): no shared file
    system is needed, and it works wherever training's collectives do (gloo on CPU).
    """
    from jax.experimental import multihost_utils

    data = np.frombuffer(json.dumps(obj, default=float).encode(), np.uint8)
    sizes = np.asarray(multihost_utils.process_allgather(np.array([data.size], np.int32))).reshape(-1)
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[: data.size] = data
    gathered = np.asarray(multihost_utils.process_allgather(padded)).reshape(len(sizes), -1)
    return [json.loads(gathered[p, : sizes[p]].tobytes()) for p in range(len(sizes))]


def run_pose(pairs, matcher, seed: int = 42, batch: int = 1, estimator="opencv", label="pose"):
    """The official pose protocol (``benchmark_two`` of ``spider/benchmarks.py``) over ``pairs``: 5 shuffled
    RANSAC runs per pair, failures 90°.

    ``estimator`` is a name or an :class:`~spider_jax.geometry.estimators.Estimator` (default: the paper's
    OpenCV RANSAC); the summary records it under ``"estimator"``.

    RANSAC sees the keypoints at the matching resolution with the intrinsics scaled to it (``kpts*_res``,
    ``K0``, ``K1`` of :class:`~spider_jax.api.Matches`), as the official code does. Pair ``i`` shuffles
    with ``numpy.random.default_rng((seed, i))`` and samples the warp with ``fold_in(key(seed), i)``, so
    results depend neither on ``batch`` nor on the number of processes (:func:`evaluate`).

    Returns:
      ``(summary, rows)``: AUC@5/10/20 and mAP in percent, counts, timings; one CSV row per pair.
    """

    rows, errors, est = pose_rows(pairs, matcher, seed, batch, estimator, label)
    summary = _pose_summary(np.concatenate(errors) if errors else np.zeros(0), rows)
    return summary | {"estimator": est.describe()}, rows


def pose_rows(pairs, matcher, seed: int = 42, batch: int = 1, estimator="opencv", label="pose"):
    """``(rows, per-pair error arrays, Estimator)`` of :func:`run_pose`, before summarizing."""
    est = estimator if isinstance(estimator, Estimator) else make_estimator(estimator)

    def score(i, pair, m):
        t0 = time.perf_counter()
        rng = np.random.default_rng((seed, i))
        e = repeated_pose_errors(m.kpts0_res, m.kpts1_res, m.K0, m.K1, pair.T_0to1, est, rng=rng)
        return _pose_row(m, e, time.perf_counter() - t0)

    rows = evaluate(pairs, matcher, score, seed=seed, batch=batch, label=label)
    errors = [np.asarray(r.pop("_e_pose"), np.float64) for r in rows]
    return rows, errors, est


def _pose_row(m: Matches, e, pose_s: float) -> dict:
    return {
        "n_matches": len(m),
        "n_descriptor_matches": int((m.source == 0).sum()),
        "e_t_mean": float(e.e_t.mean()),
        "e_R_mean": float(e.e_R.mean()),
        "e_pose_mean": float(e.e_pose.mean()),
        "e_pose_max": float(e.e_pose.max()),
        "n_failed": e.n_failed,
        "n_opencv_errors": e.n_opencv_errors,
        "pose_s": round(pose_s, 4),
        "_e_pose": e.e_pose.tolist(),  # the per-repetition errors behind the AUC (not a CSV column)
    }


def _pose_summary(errors: np.ndarray, rows: list) -> dict:
    aucs = pose_auc(errors, POSE_THRESHOLDS) if len(errors) else [0.0] * 3
    out = {f"auc{t}": 100 * a for t, a in zip(POSE_THRESHOLDS, aucs)}
    out.update({k: 100 * v for k, v in benchmark_maps(errors).items()} if len(errors) else {})
    out["n_pairs"], out["n_error_samples"] = len(rows), len(errors)
    out["n_failed_estimates"] = sum(r["n_failed"] for r in rows)
    out["n_opencv_errors"] = sum(r["n_opencv_errors"] for r in rows)
    out["timing_s_per_pair"] = _timing(rows)
    return out


def _timing(rows: list) -> dict:
    if not rows:
        return {}
    match = np.array([r["match_s"] for r in rows])
    # The first batch pays for jit compilation; the median is the steady-state cost.
    return {"match_mean": float(match.mean()), "match_median": float(np.median(match)), "first_pair": match[0]}


def write_outputs(out_path, summary: dict, rows: list, config: dict) -> tuple[str, str]:
    """``out_path`` (JSON: summary + config + OpenCV/JAX versions) and ``out_path`` with ``.csv`` (per pair)."""
    result = {**summary, "config": config, "opencv_version": OPENCV_VERSION, "jax_version": jax.__version__}
    result["jax_backend"] = jax.default_backend()
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    with open(out_path, "w") as f:
        json.dump(result, f, indent=1, default=float)
    csv_path = os.path.splitext(out_path)[0] + ".csv"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["pair"])
        writer.writeheader()
        writer.writerows(rows)
    return str(out_path), csv_path
