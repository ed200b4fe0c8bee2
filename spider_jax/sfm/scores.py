"""Scores of a reconstruction against ground-truth poses (a COLMAP model; images matched by name).

Over all pairs of ground-truth images: the relative rotation error (RRA@t: % of pairs below t degrees),
the angle between the true and estimated relative translation directions (RTA@t; no sign folding, the
reconstruction fixes the direction) and AUC@30 = mean over thresholds 1..30 degrees of the fraction of
pairs whose ``max(rotation error, translation angle)`` is below it, in percent. A ground-truth image that
the reconstruction did not register fails all its pairs (errors of 180 degrees). ``calibrate`` passes only the
ground-truth images that are in its input (one that is not could not have been registered; its pairs are
left out of the scores, not counted as failures).
"""

from __future__ import annotations

import numpy as np

THRESHOLDS = (5, 15, 30)


def rotation_angle_deg(R) -> np.ndarray:
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def vector_angle_deg(a, b) -> np.ndarray:
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    cos = np.sum(a * b, -1) / np.maximum(na * nb, 1e-15)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where((na > 1e-12) & (nb > 1e-12), angle, 180.0)


def pair_errors(gt: dict, est: dict):
    """``gt`` / ``est``: name -> world-to-camera ``(R [3, 3], t [3])``. Returns the pair names and the
    rotation and translation-direction errors (degrees) of every pair of ``gt`` images, sorted by name
    (``(a, b)`` with ``a < b``, row by row). One vectorised row of pairs at a time: O(N) Python steps and
    O(N^2) floats for ``N`` images."""
    names = sorted(gt)
    n = len(names)
    Rg, tg = (np.array([gt[k][i] for k in names], np.float64).reshape(n, *s) for i, s in ((0, (3, 3)), (1, (3,))))
    have = np.array([k in est for k in names], bool)
    eye = (np.eye(3), np.zeros(3))
    Re, te = (
        np.array([est.get(k, eye)[i] for k in names], np.float64).reshape(n, *s) for i, s in ((0, (3, 3)), (1, (3,)))
    )
    pairs, e_r, e_t = [], [], []
    for a in range(n - 1):
        b = slice(a + 1, n)
        pairs += [(names[a], nb) for nb in names[b]]
        rel = []
        for R, t in ((Rg, tg), (Re, te)):
            Rab = R[b] @ R[a].T  # b's camera from a's
            rel.append((Rab, t[b] - Rab @ t[a]))
        (Rrg, trg), (Rre, tre) = rel
        ok = have[a] & have[b]
        e_r.append(np.where(ok, rotation_angle_deg(np.swapaxes(Rre, -1, -2) @ Rrg), 180.0))
        e_t.append(np.where(ok, vector_angle_deg(tre, trg), 180.0))
    if not pairs:
        return pairs, np.zeros(0), np.zeros(0)
    return pairs, np.concatenate(e_r), np.concatenate(e_t)


def score_poses(gt: dict, est: dict) -> dict:
    """``rra5 rra15 rra30 rta5 rta15 rta30 auc30`` in percent, plus counts and median errors."""
    pairs, e_r, e_t = pair_errors(gt, est)
    out = {}
    if not pairs:
        return {"n_pairs": 0}
    for t in THRESHOLDS:
        out[f"rra{t}"] = 100 * float(np.mean(e_r < t))
    for t in THRESHOLDS:
        out[f"rta{t}"] = 100 * float(np.mean(e_t < t))
    e = np.maximum(e_r, e_t)
    out["auc30"] = 100 * float(np.mean([np.mean(e < t) for t in range(1, 31)]))
    out["n_pairs"] = len(pairs)
    out["n_gt_images"] = len(gt)
    out["n_gt_images_registered"] = sum(n in est for n in gt)
    out["median_rotation_error_deg"] = float(np.median(e_r))
    out["max_rotation_error_deg"] = float(np.max(e_r))
    out["median_translation_angle_deg"] = float(np.median(e_t))
    return out


def poses_of(reconstruction) -> dict:
    """name -> world-to-camera ``(R, t)`` of a pycolmap Reconstruction's registered images."""
    out = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            T = image.cam_from_world().matrix()
            out[image.name] = (np.asarray(T[:3, :3], np.float64), np.asarray(T[:3, 3], np.float64))
    return out


def read_model(model_dir):
    """A COLMAP model directory (text or binary) as a pycolmap Reconstruction."""
    import os

    import pycolmap

    from spider_jax.sfm import CalibrationError

    found = [f for f in ("images.bin", "images.txt") if os.path.exists(os.path.join(model_dir, f))]
    if not found:
        raise CalibrationError(f"{model_dir}: not a COLMAP model (no images.bin or images.txt)")
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError / RuntimeError on malformed files
        raise CalibrationError(f"{model_dir}: cannot read the COLMAP model ({e})") from e
