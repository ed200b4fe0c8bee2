"""MegaDepth-1500 (``MegaDepthPoseEstimationBenchmark``, ``spider/benchmarks.py``): LoFTR's five scene-info
files, 300 pairs each, all pairs evaluated."""

from __future__ import annotations

import os

import numpy as np

from spider_jax.eval.common import PosePair, check_image_files, dataset_error, load_npz, matrix
from spider_jax.geometry.pose import relative_pose_c2w, rigid_inverse

SCENES = ("0015_0.1_0.3", "0015_0.3_0.5", "0022_0.1_0.3", "0022_0.3_0.5", "0022_0.5_0.7")
"""LoFTR's five MegaDepth-1500 scene-info files (scene id, overlap range)."""
LAYOUT = """\
  {root}/{scene}.npz for scene in 0015_0.1_0.3, 0015_0.3_0.5, 0022_0.1_0.3, 0022_0.3_0.5, 0022_0.5_0.7
      (LoFTR's assets/megadepth_test_1500_scene_info; also accepted under
      {root}/megadepth_test_1500_scene_info/), object arrays: image_paths (relative to {root}),
      intrinsics (3x3 per image), poses (4x4 world->cam per image),
      pair_infos (((idx0, idx1), overlap, central_matches) per pair)
  {root}/Undistorted_SfM/{scene_id}/images/*.jpg   (as listed in image_paths)"""


def scene_file(root, scene: str) -> str:
    """``{root}/{scene}.npz``, or the copy in LoFTR's ``megadepth_test_1500_scene_info`` folder."""
    direct = os.path.join(root, f"{scene}.npz")
    nested = os.path.join(root, "megadepth_test_1500_scene_info", f"{scene}.npz")
    return nested if not os.path.isfile(direct) and os.path.isfile(nested) else direct


def _scene_pairs(root, scene: str) -> list[PosePair]:
    path = scene_file(root, scene)
    info = load_npz(path, ("image_paths", "intrinsics", "poses", "pair_infos"), LAYOUT)
    pairs = []
    for k, pair_info in enumerate(info["pair_infos"]):
        try:
            i0, i1 = (int(i) for i in pair_info[0])
            names = info["image_paths"][i0], info["image_paths"][i1]
        except (TypeError, ValueError, IndexError) as e:
            raise dataset_error(path, f"pair_infos[{k}] is not ((idx0, idx1), ...) into image_paths", LAYOUT) from e
        K0, K1 = (matrix(info["intrinsics"][i], (3, 3), path, f"intrinsics[{i}]", LAYOUT) for i in (i0, i1))
        w2c = (matrix(info["poses"][i], (4, 4), path, f"poses[{i}]", LAYOUT) for i in (i0, i1))
        R, t = relative_pose_c2w(*(rigid_inverse(T) for T in w2c))
        image0, image1 = (os.path.join(root, str(n)) for n in names)
        pairs.append(PosePair(f"{scene}/{k}", image0, image1, K0, K1, np.c_[R, t]))
    return pairs


def load_pairs(root, max_pairs: int | None = None) -> list[PosePair]:
    """All pairs of the five scenes in the official order (scene by scene), or the first ``max_pairs``."""
    pairs = [p for scene in SCENES for p in _scene_pairs(root, scene)][:max_pairs]
    check_image_files(pairs, LAYOUT)
    return pairs
