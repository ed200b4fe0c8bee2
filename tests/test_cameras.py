"""Which images share a camera (issue 21.5): ``--camera-mode auto`` groups by EXIF make/model/focal and
image size, a folder of same-size images without EXIF is one camera; single, per-folder, per-image."""

from __future__ import annotations

import numpy as np
import pytest

from spider_jax.sfm import CalibrationError
from spider_jax.sfm.cameras import camera_groups
from spider_jax.sfm.images import list_images


def _save(path, hw, seed, focal=None, make="Acme", model="Cam 1"):
    from PIL import Image
    from PIL.ExifTags import IFD

    path.parent.mkdir(parents=True, exist_ok=True)
    image = Image.fromarray(np.random.default_rng(seed).integers(0, 255, (*hw, 3), dtype=np.uint8))
    if focal is None:
        image.save(path)
        return
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = make, model
    exif.get_ifd(IFD.Exif)[0x920A] = focal
    image.save(path, exif=exif)


def _sizes(groups):
    return sorted(len(names) for _, names in groups)


def test_same_size_images_without_exif_are_one_camera(tmp_path):
    for k in range(4):
        _save(tmp_path / f"{k}.png", (48, 64), k)
    images = list_images(tmp_path)
    (key, names), = camera_groups(images)  # fmt: skip
    assert key == {"folder": "", "size": [64, 48]} and len(names) == 4
    assert _sizes(camera_groups(images, "per-image")) == [1, 1, 1, 1]
    assert _sizes(camera_groups(images, "single")) == [4]
    with pytest.raises(CalibrationError, match="camera-mode"):
        camera_groups(images, "per-camera")


def test_two_sizes_and_two_folders(tmp_path):
    for k in range(3):
        _save(tmp_path / "a" / f"{k}.png", (48, 64), k)
        _save(tmp_path / "a" / f"big{k}.png", (60, 80), 10 + k)
        _save(tmp_path / "b" / f"{k}.png", (48, 64), 20 + k)
    images = list_images(tmp_path)
    groups = camera_groups(images)
    assert [(k["folder"], k["size"], len(n)) for k, n in groups] == [
        ("a", [64, 48], 3), ("a", [80, 60], 3), ("b", [64, 48], 3)]  # fmt: skip
    assert _sizes(camera_groups(images, "per-folder")) == [3, 3, 3]
    with pytest.raises(CalibrationError, match="2 sizes"):
        camera_groups(images, "single")


def test_exif_focal_lengths_make_cameras(tmp_path):
    for k in range(4):
        _save(tmp_path / f"{k}.jpg", (48, 64), k, focal=4.2 if k < 2 else 6.0)
    _save(tmp_path / "other.jpg", (48, 64), 9, focal=4.2, model="Cam 2")
    _save(tmp_path / "plain.jpg", (48, 64), 10)
    groups = camera_groups(list_images(tmp_path))
    keys = [(k.get("exif"), len(n)) for k, n in groups]
    assert keys == [(["Acme", "Cam 1", 4.2, None], 2), (["Acme", "Cam 1", 6.0, None], 2),
                    (["Acme", "Cam 2", 4.2, None], 1), (None, 1)]  # fmt: skip


def test_database_has_one_camera_per_group(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    from spider_jax.sfm.database import camera_ids, create_database

    for k in range(3):
        _save(tmp_path / "im" / f"{k}.png", (48, 64), k)
        _save(tmp_path / "im" / f"w{k}.png", (48, 80), 10 + k)
    images = list_images(tmp_path / "im")
    for mode, n in (("auto", 2), ("per-image", 6)):
        create_database(tmp_path / "db.db", tmp_path / "im", images, camera_mode=mode)
        cams = camera_ids(tmp_path / "db.db")
        assert len(set(cams.values())) == n, mode
    assert cams.keys() == {im.name for im in images}
    db = pycolmap.Database.open(str(tmp_path / "db.db"))
    assert db.num_cameras() == 6
    db.close()


def test_summary_says_how_cameras_were_grouped(tmp_path):
    pytest.importorskip("pycolmap")
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher, make_multiview_scene, write_scene

    s = make_multiview_scene(5, H=96, W=128, seed=0)
    write_scene(s, tmp_path / "images")
    summary = calibrate(tmp_path / "images", tmp_path / "out", OracleMatcher(s, stride=2), cell=2.0, progress=False)
    assert summary["cameras"] == {"mode": "auto", "groups": [
        {"camera_id": 1, "model": "SIMPLE_RADIAL", "images": 5, "key": {"folder": "", "size": [128, 96]}}]}  # fmt: skip
    assert summary["config"]["camera_mode"] == "auto" and summary["registered"] == 5
