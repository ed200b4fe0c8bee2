"""Mini benchmarks of synthetic scenes (:mod:`spider_jax.data.synthetic`) in the file layouts of LoFTR's
MegaDepth-1500 and ScanNet-1500 test sets (as the official ``spider/benchmarks.py`` reads them), for
end-to-end eval tests and benchmarks.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from spider_jax.data.synthetic import make_pair
from spider_jax.eval.megadepth import SCENES
from spider_jax.geometry.gt import get_gt_warp


def _write_jpg(path, image_rgb):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise OSError(f"could not write {path}")


def _write_depth_megadepth(root, rel_stem, depth):
    """Write ``depth`` as LoFTR reads it (``h5py.File(path)['depth']``), or as ``.npy`` without h5py.

    Returns:
      the path written, relative to ``root``.
    """
    try:
        import h5py
    except ImportError:
        h5py = None
    rel = rel_stem + (".h5" if h5py is not None else ".npy")
    path = os.path.join(root, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if h5py is not None:
        with h5py.File(path, "w") as f:
            f.create_dataset("depth", data=depth)
    else:
        np.save(path, depth)
    return rel


def _covisible_fraction(pair):
    """Fraction of image-0 pixels (stride 8) with a valid GT warp into image 1: the pair's overlap score."""
    H, W = pair["depth0"].shape
    args = [pair[k][None] for k in ("depth0", "depth1", "cam2world0", "cam2world1", "K0", "K1")]
    _, prob = get_gt_warp(*args, max(1, H // 8), max(1, W // 8))
    return float(prob.mean())


def _object_array(items):
    out = np.empty(len(items), dtype=object)
    for i, item in enumerate(items):
        out[i] = item
    return out


def write_megadepth1500_layout(root, n_pairs, H=384, W=512, seed=0, scenes=None):
    """Write ``n_pairs`` synthetic pairs, spread round-robin over the five MegaDepth-1500 scene-info files.

    Layout (``MegaDepthPoseEstimationBenchmark`` loads ``{root}/{scene}.npz`` and ``{root}/{image_paths[i]}``):
      * ``{root}/{scene}.npz`` with object arrays ``image_paths``, ``depth_paths`` (relative to ``root``),
        ``intrinsics`` (3x3 OpenCV, at the stored image size), ``poses`` (4x4 **world->cam**) and
        ``pair_infos`` (``((idx0, idx1), overlap_score, central_matches)``; the score is the covisible
        fraction, ``central_matches`` an empty ``(0, 2)`` array);
      * ``Undistorted_SfM/{id}/images/*.jpg`` and ``phoenix/S6/zl548/MegaDepth_v1/{id}/dense0/depths/*.h5``
        (dataset ``depth``), or ``*.npy`` when h5py is not installed.

    Returns:
      the list of npz paths written.
    """
    if scenes is None:  # the benchmark's five scene-info files
        scenes = SCENES
    written = []
    for k, scene in enumerate(scenes):
        scene_id = scene.split("_")[0]
        cols = {key: [] for key in ("image_paths", "depth_paths", "intrinsics", "poses", "pair_infos")}
        for index in range(k, n_pairs, len(scenes)):
            pair = make_pair(index, H, W, seed)
            for view in ("0", "1"):
                name = f"synth{index:05d}_{view}"
                image_rel = f"Undistorted_SfM/{scene_id}/images/{name}.jpg"
                _write_jpg(os.path.join(root, image_rel), pair["image" + view])
                depth_stem = f"phoenix/S6/zl548/MegaDepth_v1/{scene_id}/dense0/depths/{name}"
                cols["depth_paths"].append(_write_depth_megadepth(root, depth_stem, pair["depth" + view]))
                cols["image_paths"].append(image_rel)
                cols["intrinsics"].append(pair["K" + view])
                cols["poses"].append(np.linalg.inv(pair["cam2world" + view]))
            i0 = len(cols["image_paths"]) - 2
            cols["pair_infos"].append(((i0, i0 + 1), _covisible_fraction(pair), np.zeros((0, 2))))
        path = os.path.join(root, f"{scene}.npz")
        os.makedirs(root, exist_ok=True)
        np.savez(path, **{key: _object_array(val) for key, val in cols.items()})
        written.append(path)
    return written


def write_scannet1500_layout(root, n_pairs, H=480, W=640, seed=0, first_scene=707):
    """Write ``n_pairs`` synthetic pairs in ScanNet-1500's layout, one scene per pair (as ``ScanNetBenchmark``
    reads it).

    Layout: ``{root}/test.npz`` with ``name`` int64 ``[N, 4]`` = (scene id, 0, frame 0, frame 1) and
    ``rel_pose`` float64 ``[N, 12]`` = row-major 3x4 ``T_0to1`` (world->cam_1 @ cam_0->world); per scene
    ``scannet_test_1500/scene0{id}_00/`` with ``color/{frame}.jpg``, ``intrinsic/intrinsic_color.txt`` (4x4,
    shared by the scene's frames, OpenCV convention, at the stored size), and, as in LoFTR's copy,
    ``depth/{frame}.png`` (uint16 millimetres) and ``pose/{frame}.txt`` (4x4 cam->world).

    Returns:
      the path of ``test.npz``.
    """
    names, rel_poses = [], []
    for index in range(n_pairs):
        pair = make_pair(index, H, W, seed, same_intrinsics=True)
        scene_id, frames = first_scene + index, (0, 15)
        scene_dir = os.path.join(root, "scannet_test_1500", f"scene0{scene_id}_00")
        for view, frame in zip(("0", "1"), frames):
            _write_jpg(os.path.join(scene_dir, "color", f"{frame}.jpg"), pair["image" + view])
            os.makedirs(os.path.join(scene_dir, "depth"), exist_ok=True)
            depth_mm = np.clip(np.round(pair["depth" + view] * 1000), 0, 65535).astype(np.uint16)
            cv2.imwrite(os.path.join(scene_dir, "depth", f"{frame}.png"), depth_mm)
            os.makedirs(os.path.join(scene_dir, "pose"), exist_ok=True)
            np.savetxt(os.path.join(scene_dir, "pose", f"{frame}.txt"), pair["cam2world" + view])
        K44 = np.eye(4)
        K44[:3, :3] = pair["K0"]
        os.makedirs(os.path.join(scene_dir, "intrinsic"), exist_ok=True)
        np.savetxt(os.path.join(scene_dir, "intrinsic", "intrinsic_color.txt"), K44)
        T_0to1 = np.linalg.inv(pair["cam2world1"]) @ pair["cam2world0"]
        names.append((scene_id, 0, *frames))
        rel_poses.append(T_0to1[:3].reshape(12))
    path = os.path.join(root, "test.npz")
    names, rel_poses = np.array(names, np.int64).reshape(-1, 4), np.array(rel_poses).reshape(-1, 12)
    np.savez(path, name=names, rel_pose=rel_poses)
    return path
