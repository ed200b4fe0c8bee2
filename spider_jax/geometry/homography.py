"""Homography estimation and the HPatches-style metrics (corner error, MMA).

There is no homography benchmark in the SPIDER code; this follows RoMa's HPatches benchmark
(``romatch/benchmarks/hpatches_sequences_homog_benchmark.py``) and the D2-Net / glue-factory MMA. Points and
homographies are in pixels of the images they belong to; ``H_0to1`` maps image-0 pixels to image-1 pixels.
The convention of the pixel grid (centres at ``i`` or ``i + 0.5``) must be the same for the matches and the
ground truth; HPatches' H uses centres at integers, so subtract 0.5 from :mod:`spider_jax.geometry.coords`
pixels first.
"""

from __future__ import annotations

import cv2
import numpy as np

from spider_jax.geometry.pose import OPENCV_METHODS


def warp_points(pts, H) -> np.ndarray:
    """Apply ``H [3, 3]`` to ``pts [N, 2]`` (dehomogenized)."""
    pts = np.asarray(pts, np.float64)
    proj = np.c_[pts, np.ones(len(pts))] @ np.asarray(H, np.float64).T
    return proj[:, :2] / proj[:, 2:]


def estimate_homography(kpts0, kpts1, ransac_thresh=3.0, conf=0.99999, method="ransac", max_iters=2000):
    """Robust ``H_0to1`` with ``cv2.findHomography``.

    RoMa's HPatches protocol uses RANSAC with ``ransac_thresh = 3 * min(w, h) / 480``, ``w x h`` being
    the size of image 1 (the target).

    Args:
      kpts0, kpts1: ``[N, 2]`` matching pixels.
      method: ``'ransac'`` or ``'usac_magsac'``.

    Returns:
      ``(H [3, 3] float64, inliers [N] bool)``, or ``(None, None)`` with fewer than 4 matches or when
      OpenCV finds no model or raises (degenerate input).
    """
    if len(kpts0) < 4:
        return None, None
    try:
        H, mask = cv2.findHomography(
            np.asarray(kpts0, np.float64),
            np.asarray(kpts1, np.float64),
            method=OPENCV_METHODS[method],
            ransacReprojThreshold=ransac_thresh,
            maxIters=max_iters,
            confidence=conf,
        )
    except cv2.error:
        return None, None
    if H is None:
        return None, None
    return H, mask.ravel() > 0


def image_corners(w: int, h: int) -> np.ndarray:
    """``[4, 2]`` corner pixels ``(0, 0), (w-1, 0), (0, h-1), (w-1, h-1)`` (centres at integers, HPatches)."""
    return np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)


def corner_error(H_est, H_gt, w: int, h: int) -> float:
    """Mean distance in image-1 pixels between the 4 corners of image 0 (``w x h``) mapped by ``H_est``
    and by ``H_gt``; ``inf`` when ``H_est`` is ``None``. RoMa divides it by ``min(w, h) / 480`` of image 1.
    """
    if H_est is None:
        return float("inf")
    corners = image_corners(w, h)
    return float(np.linalg.norm(warp_points(corners, H_est) - warp_points(corners, H_gt), axis=1).mean())


def reprojection_errors(kpts0, kpts1, H_gt, symmetric=False) -> np.ndarray:
    """``[N]`` ``||pi(H kpts0) - kpts1||``; with ``symmetric`` the mean of that and the image-0 error
    ``||pi(H^-1 kpts1) - kpts0||`` (glue-factory's ``sym_homography_error``)."""
    err = np.linalg.norm(warp_points(kpts0, H_gt) - np.asarray(kpts1, np.float64), axis=1)
    if symmetric:
        back = np.linalg.norm(warp_points(kpts1, np.linalg.inv(H_gt)) - np.asarray(kpts0, np.float64), axis=1)
        err = (err + back) / 2
    return err


def mean_matching_accuracy(kpts0, kpts1, H_gt, thresholds=(1, 3, 5), symmetric=False) -> dict[int, float]:
    """MMA: fraction of matches whose reprojection error is below each threshold (pixels); 0 with no match."""
    err = reprojection_errors(kpts0, kpts1, H_gt, symmetric) if len(kpts0) else np.zeros(0)
    return {t: float((err < t).mean()) if len(err) else 0.0 for t in thresholds}
