"""ScanNet-1500 (``ScanNetBenchmark``, ``spider/benchmarks.py``): LoFTR's ``test.npz``, 1500 pairs, K from
each scene's ``intrinsic_color.txt``.

Real files (LoFTR ``assets/scannet_test_1500``): ``test.npz`` is a zip archive with ``name`` uint16
``[1500, 4]`` and ``rel_pose`` float ``[1500, 12]``; ``intrinsics.npz`` a zip archive of one 3x3 K per
``scene0{id}_00`` at 640x480 (fx ~ 575). The official code reads ``intrinsic_color.txt``; when a scene has
none, LoFTR's ``{root}/intrinsics.npz`` is used instead (it must match the stored image size too)."""

from __future__ import annotations

import os

import numpy as np

from spider_jax.eval.common import PosePair, check_image_files, dataset_error, load_npz, matrix, require_file

LAYOUT = """\
  {root}/test.npz  (LoFTR's assets/scannet_test_1500/test.npz):
      name      int [N, 4] = (scene id, sub-scene, frame A, frame B)
      rel_pose  float [N, 12] = row-major 3x4 T_AtoB
  {root}/scannet_test_1500/scene0{id}_00/color/{frame}.jpg
  {root}/scannet_test_1500/scene0{id}_00/intrinsic/intrinsic_color.txt  (4x4, whitespace-separated, at the
      stored image resolution; the sub-scene is always _00, as in the official code)
      or, for scenes without it, {root}/intrinsics.npz (LoFTR's: one 3x3 per scene0{id}_00)"""


def read_intrinsics(path) -> np.ndarray:
    """``[3, 3]`` from a whitespace-separated 4x4 (or 3x3) text matrix."""
    require_file(path, LAYOUT)
    try:
        rows = [[float(v) for v in line.split()] for line in open(path).read().splitlines() if line.strip()]
        K = np.array(rows, np.float64)
    except ValueError as e:
        raise dataset_error(path, f"not a whitespace-separated matrix ({e})", LAYOUT) from e
    return matrix(K, (3, 3), path, "the intrinsics", LAYOUT)


def load_pairs(root, max_pairs: int | None = None) -> list[PosePair]:
    """Pairs in file order (the official code shuffles them; only the RNG stream depends on the order)."""
    path = os.path.join(root, "test.npz")
    data = load_npz(path, ("name", "rel_pose"), LAYOUT)
    names, rel = np.asarray(data["name"]), np.asarray(data["rel_pose"])
    if names.ndim != 2 or names.shape[1] != 4 or rel.shape != (len(names), 12):
        raise dataset_error(path, f"name {names.shape} / rel_pose {rel.shape} are not [N, 4] / [N, 12]", LAYOUT)
    pairs, cache, loftr_K = [], {}, None
    for k, (scene_id, _, frame0, frame1) in enumerate(names[:max_pairs]):
        scene = f"scene0{int(scene_id)}_00"
        scene_dir = os.path.join(root, "scannet_test_1500", scene)
        if scene_dir not in cache:
            txt, npz = os.path.join(scene_dir, "intrinsic", "intrinsic_color.txt"), os.path.join(root, "intrinsics.npz")
            if not os.path.isfile(txt) and os.path.isfile(npz):
                loftr_K = loftr_K if loftr_K is not None else load_npz(npz, None, LAYOUT)
                if scene not in loftr_K:
                    raise dataset_error(npz, f"no intrinsics for {scene} (and no {txt})", LAYOUT)
                cache[scene_dir] = matrix(loftr_K[scene], (3, 3), npz, scene, LAYOUT)
            else:
                cache[scene_dir] = read_intrinsics(txt)
        K = cache[scene_dir]
        image0, image1 = (os.path.join(scene_dir, "color", f"{int(f)}.jpg") for f in (frame0, frame1))
        pairs.append(
            PosePair(
                f"scene0{int(scene_id)}_00/{int(frame0)}-{int(frame1)}", image0, image1, K, K, rel[k].reshape(3, 4)
            )
        )
    check_image_files(pairs, LAYOUT)
    return pairs
