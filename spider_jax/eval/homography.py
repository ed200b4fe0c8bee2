"""Homography benchmark on an HPatches-style directory (RoMa's protocol, ``hpatches_sequences_homog_benchmark``).

Per sequence, image 1 is matched against images 2-6. The estimate is ``cv2.findHomography`` (RANSAC,
threshold ``3 * min(w1, h1) / 480`` px, confidence 0.99999) on the matches shifted by -0.5 to HPatches'
integer pixel centres; the error is the mean corner distance divided by ``min(w1, h1) / 480`` of the target
image; failures count as ``inf``. Reported: corner-error AUC@3/5/10 px and MMA@1/3/5 px, in percent.
"""

from __future__ import annotations

import glob
import os

import numpy as np
from PIL import Image

from spider_jax.eval.common import HomographyPair, dataset_error, evaluate, matrix
from spider_jax.geometry.estimators import opencv_method
from spider_jax.geometry.homography import corner_error, estimate_homography, mean_matching_accuracy
from spider_jax.geometry.pose import pose_auc

CORNER_THRESHOLDS, MMA_THRESHOLDS = (3, 5, 10), (1, 3, 5)
IMAGE_EXTS = (".ppm", ".png", ".jpg")
LAYOUT = """\
  {root}/{sequence}/1.ppm ... 6.ppm   (also .png or .jpg)
  {root}/{sequence}/H_1_2 ... H_1_6   (3x3 text matrices mapping image-1 pixels to image-k pixels)
  A sequence may hold fewer targets, but every image k >= 2 needs its H_1_k and vice versa."""


def _image(seq_dir, k: int) -> str | None:
    found = [p for ext in IMAGE_EXTS if os.path.isfile(p := os.path.join(seq_dir, f"{k}{ext}"))]
    return found[0] if found else None


def _sequence_pairs(seq_dir) -> list[HomographyPair]:
    source = _image(seq_dir, 1)
    if source is None:
        raise dataset_error(os.path.join(seq_dir, "1.ppm"), "reference image not found", LAYOUT)
    pairs = []
    for k in range(2, 7):
        target, h_path = _image(seq_dir, k), os.path.join(seq_dir, f"H_1_{k}")
        if (target is None) != (not os.path.isfile(h_path)):
            missing = h_path if target else os.path.join(seq_dir, f"{k}.ppm")
            raise dataset_error(missing, "not found (each target image needs its homography)", LAYOUT)
        if target is None:
            continue
        try:
            H = np.loadtxt(h_path)
        except ValueError as e:
            raise dataset_error(h_path, f"not a text matrix ({e})", LAYOUT) from e
        H = matrix(H, (3, 3), h_path, "the homography", LAYOUT)
        pairs.append(HomographyPair(f"{os.path.basename(seq_dir)}/1-{k}", source, target, H))
    return pairs


def load_pairs(root, max_pairs: int | None = None) -> list[HomographyPair]:
    """All (1, k) pairs of every sequence folder under ``root``, sorted by sequence name."""
    seqs = sorted(d for d in glob.glob(os.path.join(root, "*")) if os.path.isdir(d))
    pairs = [p for d in seqs for p in _sequence_pairs(d)][:max_pairs]
    if not pairs:
        raise dataset_error(root, "no sequence folder with image pairs", LAYOUT)
    return pairs


def _size(path) -> tuple[int, int]:
    with Image.open(path) as im:
        return im.size


def eval_pair(kpts0, kpts1, H_gt, size0, size1, method: str = "ransac") -> dict:
    """Corner error (normalized to a 480-px short side) and MMA of one pair; pixels centred at ``i + 0.5``.

    Args:
      kpts0, kpts1: ``[N, 2]`` matches; H_gt: ``[3, 3]`` (integer-centred pixels);
      size0, size1: ``(w, h)`` of the two images.
    """
    k0, k1 = np.asarray(kpts0, np.float64) - 0.5, np.asarray(kpts1, np.float64) - 0.5
    scale = min(size1) / 480
    H_est, _ = estimate_homography(k0, k1, ransac_thresh=3 * scale, method=method)
    mma = mean_matching_accuracy(k0, k1, H_gt, MMA_THRESHOLDS)
    row = {"n_matches": len(k0), "corner_error": corner_error(H_est, H_gt, *size0) / scale}
    return row | {f"mma{t}": v for t, v in mma.items()}


def homography_method(estimator) -> str:
    """The ``cv2.findHomography`` method of ``estimator`` (a name or an ``Estimator``): ``opencv`` (=
    ``ransac``) or ``usac_magsac``; the pose-only estimators (``poselib``, ``pycolmap``) raise ``ValueError``."""
    name = getattr(estimator, "name", estimator)
    method = opencv_method(name)
    if method is None:
        raise ValueError(f"--estimator {name}: hpatches uses OpenCV (opencv or usac_magsac)")
    return method


def run_homography(pairs, matcher, seed: int = 42, batch: int = 1, estimator="opencv", label="homography"):
    """Match every pair and score it with :func:`eval_pair`. Returns ``(summary, rows)`` like ``run_pose``
    (and, like it, runs on several processes through :func:`~spider_jax.eval.common.evaluate`).

    ``estimator``: see :func:`homography_method`.
    """
    name, method = getattr(estimator, "name", estimator), homography_method(estimator)

    def score(i, pair, m):
        sizes = [_size(p) for p in (pair.image0, pair.image1)]
        return eval_pair(m.kpts0, m.kpts1, pair.H_0to1, *sizes, method=method)

    rows = evaluate(pairs, matcher, score, seed=seed, batch=batch, label=label)
    errors = np.array([r["corner_error"] for r in rows])
    summary = {f"auc{t}": 100 * a for t, a in zip(CORNER_THRESHOLDS, pose_auc(errors, CORNER_THRESHOLDS))}
    summary |= {f"mma{t}": 100 * float(np.mean([r[f"mma{t}"] for r in rows])) for t in MMA_THRESHOLDS}
    summary |= {"n_pairs": len(rows), "n_failed_estimates": int(np.isinf(errors).sum())}
    summary["timing_s_per_pair"] = {"match_mean": float(np.mean([r["match_s"] for r in rows]))}
    summary["estimator"] = {"name": name, "library": "opencv", "threshold_px": "3 * min(w1, h1) / 480"}
    summary["estimator"] |= {"confidence": 0.99999, "max_iterations": 2000}
    return summary, rows
