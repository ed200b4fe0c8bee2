"""The robust estimators, one registry: relative pose for the pose benchmarks (``eval.py --estimator``)
and the OpenCV method of the homography benchmark.

The estimator is part of the result: glue-factory reports, for the same SuperPoint+LightGlue matches
on MegaDepth-1500, AUC@5 51.0 with OpenCV, 56.7 with pycolmap and 66.8 with PoseLib. So every results
file records :meth:`Estimator.describe` (name, library version, threshold, confidence, iterations).

* ``opencv`` (default): the paper's protocol (``spider/utils/utils.py: estimate_pose``) —
  ``cv2.findEssentialMat`` RANSAC on K-normalized points, threshold 0.5 px over the mean focal length,
  confidence 0.99999, OpenCV's 1000 iterations, ``recoverPose`` on every candidate
  (:func:`spider_jax.geometry.pose.estimate_pose`).
  ``ransac`` is its old name. ``usac_magsac`` is the same call with ``cv2.USAC_MAGSAC`` (GIM's
  ``test.py`` default).
* ``poselib``: ``poselib.estimate_relative_pose`` (LO-RANSAC on the essential matrix + non-linear
  refinement, PoseLib 2.0.5), PINHOLE cameras from K, ``max_epipolar_error`` = threshold in pixels
  (default 1.0 px, RoMa's PoseLib benchmark), fixed seed 0.
* ``pycolmap``: ``pycolmap.estimate_essential_matrix`` (COLMAP's LO-RANSAC + cheirality
  decomposition), ``RANSACOptions.max_error`` = threshold in pixels (default 1.0 px), seed 0.

All three see the same keypoints and intrinsics (the matching resolution, as the official code), and
the per-pair loop is the protocol's (:func:`spider_jax.geometry.pose.repeated_pose_errors`): 5 repetitions
on successive shuffles of the matches, a failure (fewer than 5 matches, no model, fewer than 5 inliers, an
exception inside the library) scores 90°. PoseLib and pycolmap are optional (imported when an estimator
needs them): ``pip install -e ".[estimators]"``. The homography benchmark takes the OpenCV ones only
(:func:`opencv_method`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from spider_jax.geometry import pose as P

# name -> (library, default threshold px, confidence, max iterations, OpenCV method of geometry.pose/homography)
DEFAULTS: dict[str, tuple[str, float, float, int, str | None]] = {
    "opencv": ("opencv", 0.5, 0.99999, 1000, "ransac"),
    "usac_magsac": ("opencv", 0.5, 0.99999, 1000, "usac_magsac"),
    "poselib": ("poselib", 1.0, 0.99999, 100_000, None),
    "pycolmap": ("pycolmap", 1.0, 0.99999, 100_000, None),
}
ALIASES = {"ransac": "opencv"}
CHOICES = (*DEFAULTS, *ALIASES)
MIN_INLIERS = 5


def canonical(name: str) -> str:
    """The registry name of ``name`` (``ransac`` is ``opencv``'s old name).

    Raises:
      ValueError: an unknown name.
    """
    name = ALIASES.get(name, name)
    if name not in DEFAULTS:
        raise ValueError(f"unknown estimator {name!r}; use one of {', '.join(CHOICES)}")
    return name


def opencv_method(name: str) -> str | None:
    """The method (``'ransac'``, ``'usac_magsac'``: :data:`spider_jax.geometry.pose.OPENCV_METHODS`) of an
    OpenCV estimator, ``None`` for the others (the homography benchmark refuses those)."""
    return DEFAULTS[canonical(name)][4]


def _library(name: str):
    try:
        return __import__(name)
    except ImportError as e:
        raise ImportError(
            f"--estimator {name} needs the {name} package: pip install -e '.[estimators]' "
            "(poselib==2.0.5, pycolmap==4.2.1)"
        ) from e


def _pinhole(K) -> tuple[list[float], int, int]:
    """PINHOLE params ``[fx, fy, cx, cy]`` and a nominal ``(width, height)`` (unused by the solvers)."""
    K = np.asarray(K, np.float64)
    return [K[0, 0], K[1, 1], K[0, 2], K[1, 2]], max(1, int(round(2 * K[0, 2]))), max(1, int(round(2 * K[1, 2])))


@dataclass(frozen=True)
class Estimator:
    """One configured estimator; call it as ``est(kpts0, kpts1, K0, K1) -> PoseEstimate``."""

    name: str
    threshold: float
    confidence: float
    max_iterations: int
    library: str = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "library", DEFAULTS[self.name][0])

    def describe(self) -> dict[str, Any]:
        lib = _library("cv2" if self.library == "opencv" else self.library)
        return {
            "name": self.name,
            "library": self.library,
            "library_version": getattr(lib, "__version__", "unknown"),
            "threshold_px": self.threshold,
            "threshold_meaning": (
                "pixels over the mean focal length of the pair (official protocol)"
                if self.library == "opencv"
                else ("max_epipolar_error (Sampson, pixels)" if self.library == "poselib" else "max_error (pixels)")
            ),
            "confidence": self.confidence,
            "max_iterations": self.max_iterations,
            "seed": None if self.library == "opencv" else 0,
            "repetitions_per_pair": 5,
        }

    def __call__(self, kpts0, kpts1, K0, K1) -> P.PoseEstimate:
        if self.library == "opencv":
            method = opencv_method(self.name)
            return P.estimate_pose(kpts0, kpts1, K0, K1, self.threshold, self.confidence, method=method)
        if len(kpts0) < 5:
            return P.PoseEstimate(None, None, None)
        k0, k1 = np.ascontiguousarray(kpts0, np.float64), np.ascontiguousarray(kpts1, np.float64)
        try:
            R, t, inliers = (self._poselib if self.library == "poselib" else self._pycolmap)(k0, k1, K0, K1)
        except (RuntimeError, ValueError):  # the protocol scores an exception as a failure
            return P.PoseEstimate(None, None, None)
        if R is None or int(np.sum(inliers)) < MIN_INLIERS:
            return P.PoseEstimate(None, None, None)
        return P.PoseEstimate(np.asarray(R, np.float64), np.asarray(t, np.float64).reshape(3, 1), inliers)

    def _poselib(self, k0, k1, K0, K1):
        poselib = _library("poselib")
        cams = []
        for K in (K0, K1):
            params, w, h = _pinhole(K)
            cams.append({"model": "PINHOLE", "width": w, "height": h, "params": params})
        opts = {"max_epipolar_error": self.threshold, "success_prob": self.confidence}
        opts |= {"max_iterations": self.max_iterations, "seed": 0}
        pose, info = poselib.estimate_relative_pose(k0, k1, cams[0], cams[1], opts, {})
        return pose.R, pose.t, np.asarray(info["inliers"], bool)

    def _pycolmap(self, k0, k1, K0, K1):
        pycolmap = _library("pycolmap")
        cams = []
        for K in (K0, K1):
            params, w, h = _pinhole(K)
            cams.append(pycolmap.Camera(model="PINHOLE", width=w, height=h, params=params))
        opts = pycolmap.RANSACOptions()
        opts.max_error, opts.confidence = self.threshold, self.confidence
        opts.max_num_trials, opts.random_seed = self.max_iterations, 0
        ans = pycolmap.estimate_essential_matrix(k0, k1, cams[0], cams[1], opts)
        if ans is None:
            return None, None, np.zeros(len(k0), bool)
        rig = ans["cam2_from_cam1"]
        return rig.rotation.matrix(), rig.translation, np.asarray(ans["inlier_mask"], bool)


def make_estimator(name: str = "opencv", threshold: float | None = None, confidence: float | None = None):
    """An :class:`Estimator` with the defaults of :data:`DEFAULTS` unless overridden.

    Raises:
      ValueError: unknown name or a non-positive threshold / confidence outside (0, 1).
      ImportError: ``poselib`` / ``pycolmap`` not installed (the message says how to install them).
    """
    name = canonical(name)
    library, thr, conf, iters, _ = DEFAULTS[name]
    thr = thr if threshold is None else float(threshold)
    conf = conf if confidence is None else float(confidence)
    if thr <= 0 or not 0 < conf < 1:
        raise ValueError(f"estimator threshold must be > 0 and confidence in (0, 1) (got {thr}, {conf})")
    if library != "opencv":
        _library(library)
    return Estimator(name, thr, conf, iters)
