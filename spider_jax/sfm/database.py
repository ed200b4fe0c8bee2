"""The COLMAP database through pycolmap 4.2.1: cameras and images, keypoints, matches, verification.

API facts relied on (pycolmap 4.2.1): ``Database.open(path)`` creates the file; ``import_images(db,
image_dir, CameraMode, image_names, ImageReaderOptions)`` reads each image's size and EXIF focal length
(else ``default_focal_length_factor * max(W, H)``, COLMAP's prior) and writes cameras, images and the
4.x trivial rigs and frames (with ``CameraMode.SINGLE``, one new camera per call: how the camera
groups of :mod:`spider_jax.sfm.cameras` are imported); ``ImageReaderOptions.camera_params`` fixes known
intrinsics (a prior focal length); ``write_keypoints(image_id, float32 [n, 2])`` (pixel centres at
``+0.5``, this project's convention) and ``write_matches(id1, id2, uint32 [m, 2])``;
``verify_matches(db, pairs_txt, TwoViewGeometryOptions)`` writes the two-view geometries of the listed image-name pairs.
"""

from __future__ import annotations

import os

import numpy as np

from spider_jax.sfm import CalibrationError

CAMERA_MODELS = ("PINHOLE", "SIMPLE_RADIAL", "OPENCV")


def require_pycolmap():
    try:
        import pycolmap
    except ImportError as e:
        raise CalibrationError(
            "pycolmap is not installed: pip install -e '.[sfm]' (pycolmap==4.2.1, CPython 3.11 x86_64 wheel)"
        ) from e
    return pycolmap


def params_from_K(K, model: str) -> list[float]:
    """COLMAP parameters of ``model`` from an OpenCV ``K`` (principal point +0.5), no distortion."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5
    if model == "PINHOLE":
        return [fx, fy, cx, cy]
    if model == "SIMPLE_RADIAL":
        return [(fx + fy) / 2, cx, cy, 0.0]
    if model == "OPENCV":
        return [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0]
    raise ValueError(f"camera model {model!r}: use one of {CAMERA_MODELS}")


def create_database(db_path, image_dir, images, *, camera_model="SIMPLE_RADIAL", camera_mode="auto",
                    camera_params: str = "", intrinsics: dict | None = None, groups=None) -> dict:  # fmt: skip
    """A new database with ``images`` (:class:`~spider_jax.sfm.images.ImageInfo`). Returns name -> image id.

    Args:
      camera_mode: which images share a camera (:mod:`spider_jax.sfm.cameras`: ``auto``, ``single``,
        ``per-folder``, ``per-image``). groups: :func:`~spider_jax.sfm.cameras.camera_groups`' result, when
        already computed. Each group is imported with COLMAP's ``CameraMode.SINGLE``: one camera each.
      camera_params: COLMAP's parameter string of ``camera_model`` for every image (known intrinsics).
      intrinsics: name -> OpenCV ``K [3, 3]`` of known per-image intrinsics (overrides ``camera_params``).
    """
    pycolmap = require_pycolmap()
    if camera_model not in CAMERA_MODELS:
        raise CalibrationError(f"--camera-model {camera_model!r}: use one of {CAMERA_MODELS}")
    if os.path.exists(db_path):
        os.remove(db_path)
    pycolmap.Database.open(str(db_path)).close()
    options = pycolmap.ImageReaderOptions()
    options.camera_model = camera_model
    if camera_params:
        options.camera_params = camera_params
    if groups is None:
        from spider_jax.sfm.cameras import camera_groups

        groups = camera_groups(images, camera_mode, intrinsics)
    try:
        for _, names in groups:
            pycolmap.import_images(str(db_path), str(image_dir), pycolmap.CameraMode.SINGLE, names, options)
    except ValueError as e:
        raise CalibrationError(f"COLMAP could not import the images of {image_dir}: {e}") from e
    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        missing = [im.name for im in images if im.name not in ids]
        if missing:
            raise CalibrationError(
                f"COLMAP could not read {len(missing)} images, e.g. {missing[0]} (unsupported format?)"
            )
        if intrinsics:
            by_id = {im.image_id: im for im in db.read_all_images()}
            done = set()
            for name, K in intrinsics.items():
                cam = db.read_camera(by_id[ids[name]].camera_id)
                if cam.camera_id in done:
                    continue
                cam.params = params_from_K(K, camera_model)
                cam.has_prior_focal_length = True
                db.update_camera(cam)
                done.add(cam.camera_id)
    finally:
        db.close()
    return ids


def camera_ids(db_path) -> dict:
    """Image name -> camera id of a database."""
    db = require_pycolmap().Database.open(str(db_path))
    try:
        return {im.name: im.camera_id for im in db.read_all_images()}
    finally:
        db.close()


def write_features(db_path, ids: dict, names, keypoints, pair_iter) -> dict:
    """Keypoints of every image, then the matches ``(name0, name1, uint32 [m, 2])`` of ``pair_iter``.

    Returns counts; pairs with no match are not written (``pairs_without_matches``).
    """
    pycolmap = require_pycolmap()
    db = pycolmap.Database.open(str(db_path))
    stats = {"pairs_with_matches": 0, "pairs_without_matches": 0, "matches": 0}
    try:
        for name, kp in zip(names, keypoints):
            db.write_keypoints(ids[name], np.ascontiguousarray(kp, np.float32).reshape(-1, 2))
        written = []
        for name0, name1, m in pair_iter:
            if len(m) == 0:
                stats["pairs_without_matches"] += 1
                continue
            db.write_matches(ids[name0], ids[name1], np.ascontiguousarray(m, np.uint32))
            written.append((name0, name1))
            stats["pairs_with_matches"] += 1
            stats["matches"] += len(m)
    finally:
        db.close()
    stats["written_pairs"] = written
    return stats


def verify(db_path, pairs_path, written_pairs, *, max_error: float = 4.0, min_inliers: int = 15, seed: int = 0):
    """Geometric verification (F / E / H with RANSAC) of the written pairs. Returns the verified count."""
    pycolmap = require_pycolmap()
    with open(pairs_path, "w") as f:
        f.writelines(f"{a} {b}\n" for a, b in written_pairs)
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_error = max_error
    options.ransac.random_seed = seed
    options.min_num_inliers = min_inliers
    pycolmap.verify_matches(str(db_path), str(pairs_path), options)
    db = pycolmap.Database.open(str(db_path))
    try:
        return {"verified_pairs": db.num_verified_image_pairs(), "inlier_matches": db.num_inlier_matches()}
    finally:
        db.close()
