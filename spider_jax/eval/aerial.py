"""Aerial-MegaDepth test subset (``AerialMegaDepthPoseEstimationBenchmark``, ``spider/benchmarks.py``): scenes
0015 and 0022, 3355 pairs. The official script scores only the first 300 (``range(300)``); all pairs are
evaluated here unless ``--max-pairs 300`` is given."""

from __future__ import annotations

import os

import numpy as np

from spider_jax.eval.common import PosePair, check_image_files, dataset_error, load_npz, matrix, require_file
from spider_jax.geometry.pose import relative_pose_c2w

INDEX = "aerial_megadepth_test_scenes0015_0022.npz"
LAYOUT = f"""\
  {{root}}/{INDEX}: scenes (names), images (names), pairs (rows: scene_id, idx0, idx1, score)
  {{root}}/{{scenes[scene_id]}}/{{images[idx]}}.jpg
  {{root}}/{{scenes[scene_id]}}/{{images[idx]}}.npz  with intrinsics (3x3) and cam2world (4x4)"""


def _camera(npz_path):
    """``(K [3, 3], camera-to-world [4, 4])`` of one image."""
    cam = load_npz(require_file(npz_path, LAYOUT), ("intrinsics", "cam2world"), LAYOUT)
    K = matrix(cam["intrinsics"], (3, 3), npz_path, "intrinsics", LAYOUT)
    return K, matrix(cam["cam2world"], (4, 4), npz_path, "cam2world", LAYOUT)


def load_pairs(root, max_pairs: int | None = None) -> list[PosePair]:
    path = os.path.join(root, INDEX)
    data = load_npz(path, ("scenes", "images", "pairs"), LAYOUT)
    pairs = []
    for k, row in enumerate(data["pairs"][:max_pairs]):
        try:
            scene = str(data["scenes"][int(row[0])])
            names = [str(data["images"][int(i)]) for i in row[1:3]]
        except (TypeError, ValueError, IndexError) as e:
            raise dataset_error(
                path, f"pairs[{k}] is not (scene_id, idx0, idx1, score) into scenes/images", LAYOUT
            ) from e
        stems = [os.path.join(root, scene, n) for n in names]
        (K0, T0), (K1, T1) = (_camera(s + ".npz") for s in stems)
        R, t = relative_pose_c2w(T0, T1)
        pairs.append(
            PosePair(f"{scene}/{names[0]}-{names[1]}", stems[0] + ".jpg", stems[1] + ".jpg", K0, K1, np.c_[R, t])
        )
    check_image_files(pairs, LAYOUT)
    return pairs
