"""Relative-pose estimation and metrics of the official benchmarks (``spider/utils/utils.py``,
``spider/benchmarks.py``).

Conventions: absolute poses are 4x4 **camera-to-world** (``T_c2w``, the training data's ``cam2world0/1``),
the one convention of :func:`relative_pose_c2w`; world-to-camera poses of a benchmark file are inverted
(:func:`rigid_inverse`) where they are read. ``T_0to1`` is ``[3, 4]`` (or ``[4, 4]``) and maps camera-0
coordinates to camera-1 coordinates. Keypoints are pixels of the (resized) images the intrinsics ``K0``,
``K1`` belong to. Errors are in degrees.

OpenCV 5.x: ``cv2.findEssentialMat`` (RANSAC) can raise ``solvePoly``'s assertion
``std::abs(coeffs[n].re) + std::abs(coeffs[n].im) > DBL_EPSILON`` when a minimal sample is degenerate
(duplicate or quantized points, e.g. integer descriptor matches, or zero motion); OpenCV 4.x, which produced
the published numbers, did not raise. :func:`estimate_pose` catches that ``cv2.error`` and retries up to
``opencv_retries`` times on a fixed, seeded permutation of the matches (another RANSAC sample sequence;
independent of the evaluation RNG). If every try raises, the estimate is a failure, which the protocol
scores as 90 degrees. :class:`PairPoseErrors` counts both events; write :data:`OPENCV_VERSION` next to
every result.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

OPENCV_VERSION: str = cv2.__version__
FAILURE_ERROR_DEG = 90.0
OPENCV_METHODS = {"ransac": cv2.RANSAC, "usac_magsac": cv2.USAC_MAGSAC}
"""The robust method flag of each OpenCV method name (pose here, homography in :mod:`.homography`); the
estimator names behind them are :mod:`spider_jax.geometry.estimators`'."""


def relative_pose_c2w(T0_c2w, T1_c2w):
    """``T_0to1 = T1_c2w^-1 T0_c2w`` of two **camera-to-world** poses ``[..., 4, 4]`` (or ``[..., 3, 4]``), as
    ``(R [..., 3, 3], t [..., 3])``: it maps camera-0 coordinates to camera-1 coordinates.

    numpy in, numpy out (float64 for the benchmarks); jax arrays in (also traced), jax arrays out (the
    jitted GT warp). The rigid inverse ``(R^T, -R^T t)`` replaces a general 4x4 inverse, which keeps float32
    accurate: ``R = R1^T R0``, ``t = R1^T (t0 - t1)``.
    """
    xp = jnp if isinstance(T0_c2w, jax.Array) or isinstance(T1_c2w, jax.Array) else np
    R0, t0 = T0_c2w[..., :3, :3], T0_c2w[..., :3, 3]
    R1, t1 = T1_c2w[..., :3, :3], T1_c2w[..., :3, 3]
    R1t = xp.swapaxes(R1, -1, -2)
    return R1t @ R0, xp.einsum("...ij,...j->...i", R1t, t0 - t1)


def rigid_inverse(T) -> np.ndarray:
    """Inverse ``[4, 4]`` of a rigid ``[4, 4]`` (or ``[3, 4]``) transform ``(R, t)``: ``(R^T, -R^T t)``;
    e.g. a world-to-camera pose to camera-to-world."""
    T = np.asarray(T, np.float64)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def angle_error_mat(R1, R2) -> float:
    """Rotation angle of ``R1^T R2`` in degrees, ``arccos(clip((tr - 1) / 2))``."""
    cos = np.clip((np.trace(R1.T @ R2) - 1) / 2, -1.0, 1.0)
    return float(np.rad2deg(np.abs(np.arccos(cos))))


def angle_error_vec(v1, v2) -> float:
    """Angle between two vectors in degrees."""
    n = np.linalg.norm(v1) * np.linalg.norm(v2)
    return float(np.rad2deg(np.arccos(np.clip(np.dot(v1, v2) / n, -1.0, 1.0))))


def compute_pose_error(T_0to1, R, t) -> tuple[float, float]:
    """``(e_t, e_R)`` in degrees of an estimate ``(R [3, 3], t [3] or [3, 1])`` against ``T_0to1``.

    ``e_t`` is the translation-direction angle folded to ``min(e, 180 - e)`` (E fixes t only up to sign).
    """
    e_t = angle_error_vec(np.ravel(t), T_0to1[:3, 3])
    return min(e_t, 180 - e_t), angle_error_mat(R, T_0to1[:3, :3])


def pose_auc(errors, thresholds) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (values in [0, 1]).

    Errors are sorted and prepended with 0 (recall too); the curve is closed at ``(t, recall[k - 1])``
    with ``k = searchsorted(errors, t)``, and integrated with ``np.trapezoid`` (the official ``np.trapz``).
    """
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    recall = np.r_[0.0, (np.arange(len(errors)) + 1) / len(errors)]
    errors = np.r_[0.0, errors]
    aucs = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def benchmark_maps(errors) -> dict[str, float]:
    """The benchmarks' ``map_*``: the mean of ``mean(errors < t)`` over t in {5}, {5, 10}, {5, 10, 15, 20}."""
    errors = np.asarray(errors)
    acc = {t: float((errors < t).mean()) for t in (5, 10, 15, 20)}
    return {
        "map_5": acc[5],
        "map_10": float(np.mean([acc[5], acc[10]])),
        "map_20": float(np.mean([acc[5], acc[10], acc[15], acc[20]])),
    }


def normalize_keypoints(kpts, K):
    """Pixels ``[N, 2]`` -> normalized camera coordinates ``K[:2, :2]^-1 (x - K[:2, 2])``."""
    return (np.linalg.inv(K[:2, :2]) @ (kpts - K[None, :2, 2]).T).T


def _essential_with_retries(kpts0_n, kpts1_n, thresh, conf, method, retries):
    """``(E, mask, n_opencv_errors)`` from findEssentialMat; see the module docstring for the retries."""
    n, n_errors = len(kpts0_n), 0
    for attempt in range(retries + 1):
        order = np.arange(n) if attempt == 0 else np.random.default_rng(attempt).permutation(n)
        try:
            E, mask = cv2.findEssentialMat(
                kpts0_n[order], kpts1_n[order], np.eye(3), method=method, prob=conf, threshold=thresh
            )
        except cv2.error:
            n_errors += 1
            continue
        if mask is not None:
            restored = np.empty_like(mask)
            restored[order] = mask
            mask = restored
        return E, mask, n_errors
    return None, None, n_errors


class PoseEstimate(NamedTuple):
    """Result of :func:`estimate_pose`.

    R: ``[3, 3]``, t: ``[3, 1]`` unit vector, inliers: ``[N]`` bool (cheirality-checked RANSAC inliers of
    the chosen E); all three are ``None`` when estimation failed. n_opencv_errors: ``cv2.error`` raised.
    """

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray | None
    n_opencv_errors: int = 0

    @property
    def ok(self) -> bool:
        return self.R is not None


def estimate_pose(
    kpts0, kpts1, K0, K1, norm_thresh=0.5, conf=0.99999, method="ransac", opencv_retries=2
) -> PoseEstimate:
    """Essential-matrix pose as in the official benchmarks.

    Keypoints are normalized with their K, and RANSAC runs on them with
    ``threshold = norm_thresh / (mean|K0[:2, :2]| + mean|K1[:2, :2]|)``, i.e. ``norm_thresh`` pixels
    over the mean focal length (the benchmarks pass 0.5 px); OpenCV's default maxIters (1000).
    ``cv2.recoverPose`` (distance threshold 1e9) then runs on every returned candidate E and the one with
    the most cheirality inliers is kept.

    Args:
      kpts0, kpts1: ``[N, 2]`` matching pixels in image 0 / image 1.
      K0, K1: ``[3, 3]`` intrinsics of those images.
      norm_thresh: inlier threshold in pixels (converted as above).
      conf: RANSAC confidence.
      method: ``'ransac'`` (the official protocol) or ``'usac_magsac'``.
      opencv_retries: retries after a ``cv2.error`` (module docstring); 0 reproduces "exception = failure".
    """
    if len(kpts0) < 5:
        return PoseEstimate(None, None, None)
    K0, K1 = np.asarray(K0, np.float64), np.asarray(K1, np.float64)
    kpts0_n = normalize_keypoints(np.asarray(kpts0, np.float64), K0)
    kpts1_n = normalize_keypoints(np.asarray(kpts1, np.float64), K1)
    thresh = float(norm_thresh / (np.mean(np.abs(K0[:2, :2])) + np.mean(np.abs(K1[:2, :2]))))
    E, mask, n_errors = _essential_with_retries(kpts0_n, kpts1_n, thresh, conf, OPENCV_METHODS[method], opencv_retries)
    best = PoseEstimate(None, None, None, n_errors)
    if E is None:
        return best
    best_inliers = 0
    for E_i in np.split(E, len(E) // 3):
        # recoverPose narrows `mask` in place to the cheirality inliers, and the next candidate E starts
        # from that narrowed mask; the official loop shares the array the same way.
        n, R, t, _ = cv2.recoverPose(E_i, kpts0_n, kpts1_n, np.eye(3), 1e9, mask=mask)
        if n > best_inliers:
            best_inliers = n
            best = PoseEstimate(R, t, mask.ravel() > 0, n_errors)
    return best


class PairPoseErrors(NamedTuple):
    """Per-repetition errors of one pair (degrees, ``[n_repeats]`` each) and failure bookkeeping."""

    e_t: np.ndarray
    e_R: np.ndarray
    e_pose: np.ndarray
    n_failed: int
    n_opencv_errors: int


def repeated_pose_errors(
    kpts0, kpts1, K0, K1, T_0to1, estimate: Callable[..., PoseEstimate] = estimate_pose, n_repeats=5, rng=None
) -> PairPoseErrors:
    """The benchmarks' per-pair loop: ``n_repeats`` estimates, each on a fresh shuffle of the matches.

    As in the official loop, each shuffle permutes the already shuffled arrays. A failed estimate (fewer
    than 5 matches, no model, OpenCV errors on every try) scores ``e_t = e_R = 90``.
    ``e_pose = max(e_t, e_R)``.

    Args:
      kpts0, kpts1: ``[N, 2]`` pixels; K0, K1: ``[3, 3]``; T_0to1: ``[3, 4]`` ground truth.
      estimate: ``estimate(kpts0, kpts1, K0, K1) -> PoseEstimate``; default :func:`estimate_pose` with the
        official settings; any :class:`spider_jax.geometry.estimators.Estimator`.
      rng: ``np.random.Generator`` (or a seed) for the shuffles.
    """
    rng = np.random.default_rng(rng)
    kpts0, kpts1 = np.asarray(kpts0), np.asarray(kpts1)
    e_t, e_R = np.full(n_repeats, FAILURE_ERROR_DEG), np.full(n_repeats, FAILURE_ERROR_DEG)
    n_failed = n_errors = 0
    for i in range(n_repeats):
        perm = rng.permutation(len(kpts0))
        kpts0, kpts1 = kpts0[perm], kpts1[perm]
        est = estimate(kpts0, kpts1, K0, K1)
        n_errors += est.n_opencv_errors
        if not est.ok:
            n_failed += 1
            continue
        e_t[i], e_R[i] = compute_pose_error(T_0to1, est.R, est.t)
    return PairPoseErrors(e_t, e_R, np.maximum(e_t, e_R), n_failed, n_errors)
