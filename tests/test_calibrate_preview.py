"""The previews of a calibration: ``preview.png`` (two panels and a caption) and ``scene.glb`` (the model's
points and one frustum node per registered image) are written after ``sparse/0``, before ``summary.json``;
``--no-preview`` and a failed run write neither; without trimesh only the picture, and one warning. Then the
functions of :mod:`spider_jax.sfm.preview` on hand-made arrays.

The calibrations use the synthetic 12-view scene with the oracle matcher (as tests/test_calibrate_outputs.py).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

from spider_jax.sfm import CalibrationError
from spider_jax.sfm import preview as pv

N_VIEWS = 12
FAIL_MAPPER = "mapper.init_min_num_inliers=1000000"  # no initial pair: the mapper builds no model


def _oracle_cli(monkeypatch, matcher, argv) -> int:
    import calibrate as cli
    from spider_jax.sfm import matching

    monkeypatch.setattr(matching, "make_calibration_matcher", lambda *a, **kw: (matcher, {}))
    return cli.main(argv)


def _argv(images, out, *extra) -> list[str]:
    return [str(images), "--out", str(out), "--camera-model", "PINHOLE", "--single-camera", "--cell", "4",
            "--batch", "4", "--no-progress", *extra]  # fmt: skip


def _drawn(panel: np.ndarray) -> int:
    """Pixels of a panel's drawing area (below its title) that are not the background."""
    area = panel[26:]
    return int(np.any(area != np.array(pv.BACKGROUND, np.uint8), axis=-1).sum())


def _check_previews(out) -> dict:
    """preview.png is a two-panel picture of the expected size, both panels drawn; scene.glb holds every point
    of sparse/0 and one frustum per registered image. Returns the glb's counts."""
    import cv2
    import pycolmap

    img = cv2.imread(str(out / "preview.png"))
    assert img is not None and img.shape == (pv.IMAGE_H, pv.IMAGE_W, 3)
    left, right = img[: pv.PANEL_H, : pv.PANEL_W], img[: pv.PANEL_H, pv.PANEL_W :]
    assert _drawn(left) > 500 and _drawn(right) > 500, (_drawn(left), _drawn(right))
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    counts = pv.glb_counts((out / "scene.glb").read_bytes())
    assert counts == {"points": rec.num_points3D(), "cameras": rec.num_reg_images()}, counts
    return counts


def test_calibration_writes_the_previews_a_failed_overwrite_keeps_them_no_preview_removes_them(
    scene12, tmp_path, monkeypatch, capsys
):
    pytest.importorskip("pycolmap")
    pytest.importorskip("trimesh")
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out"
    argv = _argv(root / "images", out, "--gt", str(root / "gt"))
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), argv) == 0
    counts = _check_previews(out)
    assert counts["cameras"] == N_VIEWS and counts["points"] > 100
    summary = json.loads((out / "summary.json").read_text())
    assert summary["preview"] == ["preview.png", "scene.glb"] and "preview" in summary["seconds"]
    mtime = {name: os.stat(out / name).st_mtime_ns for name in ("preview.png", "scene.glb", "summary.json")}
    model = os.stat(out / "sparse" / "0" / "points3D.bin").st_mtime_ns
    assert model <= mtime["preview.png"] <= mtime["scene.glb"] <= mtime["summary.json"]
    assert not [f for f in os.listdir(out) if ".tmp" in f], os.listdir(out)

    before = {name: (out / name).read_bytes() for name in ("preview.png", "scene.glb")}
    argv = _argv(root / "images", out, "--overwrite", "--mapper-option", FAIL_MAPPER)
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), argv) == 2
    assert {name: (out / name).read_bytes() for name in before} == before  # the earlier run's, unchanged

    capsys.readouterr()
    assert _oracle_cli(monkeypatch, OracleMatcher(s, stride=4), _argv(root / "images", out, "--overwrite",
                                                                      "--no-preview")) == 0  # fmt: skip
    assert not (out / "preview.png").exists() and not (out / "scene.glb").exists()  # they showed the earlier model
    assert json.loads((out / "summary.json").read_text())["preview"] == []


def test_failed_run_writes_no_preview_nor_does_no_preview_and_without_trimesh_only_the_picture(
    scene12, tmp_path, monkeypatch, capsys
):
    pytest.importorskip("pycolmap")
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12
    out = tmp_path / "out"
    kw = dict(cell=4.0, camera_model="PINHOLE", single_camera=True, progress=False, batch=4)
    with pytest.raises(CalibrationError, match="built no model"):
        calibrate(root / "images", out, OracleMatcher(s, stride=4), mapper_options=(FAIL_MAPPER,), **kw)
    assert not (out / "preview.png").exists() and not (out / "scene.glb").exists()

    summary = calibrate(root / "images", out, OracleMatcher(s, stride=4), preview=False, **kw)
    assert summary["registered"] == N_VIEWS and summary["preview"] == []
    assert not (out / "preview.png").exists() and not (out / "scene.glb").exists()

    monkeypatch.setitem(sys.modules, "trimesh", None)  # import trimesh raises ImportError
    capsys.readouterr()
    summary = calibrate(root / "images", out, OracleMatcher(s, stride=4), overwrite=True, **kw)
    err = capsys.readouterr().err
    assert summary["preview"] == ["preview.png"] and (out / "preview.png").exists()
    assert not (out / "scene.glb").exists()
    warnings = [line for line in err.splitlines() if "scene.glb" in line]
    assert len(warnings) == 1 and "trimesh" in warnings[0] and ".[sfm]" in warnings[0], err


# ---------------------------------------------------------------------------------------------- functions
def _camera(center, R, f=100.0, size=(100, 80)):
    K = np.array([[f, 0, size[0] / 2], [0, f, size[1] / 2], [0, 0, 1.0]])
    return np.asarray(center, float), np.asarray(R, float), K, np.asarray(size, float)


def _scene(cams, points, colors=None, camera_ids=None) -> pv.SceneArrays:
    centers, rotations, intrinsics, sizes = (np.stack(x) for x in zip(*cams))
    points = np.asarray(points, float).reshape(-1, 3)
    colors = np.full((len(points), 3), 200, np.uint8) if colors is None else colors
    ids = np.ones(len(cams), int) if camera_ids is None else np.asarray(camera_ids)
    return pv.SceneArrays([f"im{k:03d}.png" for k in range(len(cams))], centers, rotations, intrinsics, sizes, ids,
                          points, colors)  # fmt: skip


# A camera looking along world +y with its image "up" along world +z (cam_from_world rows: its x, y, z axes).
LOOK_Y = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def test_frustum_of_a_known_camera():
    center, R, K, size = _camera([1, 2, 3], LOOK_Y)
    lines = pv.frustum_lines(center[None], R[None], K[None], size[None], scale=2.0)
    assert lines.shape == (1, 8, 2, 3)
    assert np.allclose(lines[0, :4, 0], center)  # the spokes start at the centre
    # corner (0, 0): ray ((0 - 50) / 100, (0 - 40) / 100, 1) * 2 in the camera frame = (-1, -0.8, 2)
    # -> world: x = -1, y (the camera's z) = +2, z (minus the camera's y) = +0.8
    assert np.allclose(lines[0, 0, 1], center + [-1, 2, 0.8])
    assert np.allclose(lines[0, 2, 1], center + [1, 2, -0.8])  # corner (W, H)
    assert np.allclose(lines[0, 4:, 0], lines[0, :4, 1])  # the rectangle through the corners
    assert np.allclose(lines[0, 4:, 1], np.roll(lines[0, :4, 1], -1, axis=0))


def test_view_axes_and_projection_put_the_cameras_where_expected():
    rng = np.random.default_rng(0)
    points = rng.uniform([-4, 0, 0], [4, 2, 0.2], (2000, 3))  # a flat strip along x, in front of the cameras
    cams = [_camera([x, -2, 0.1], LOOK_Y) for x in (-1.0, 0.0, 1.0)]
    scene = _scene(cams, points)
    axes = pv.view_axes(scene.rotations, scene.points, scene.centers)
    assert np.allclose(axes[2], [0, 0, 1], atol=1e-6)  # up: the cameras' up
    assert np.allclose(axes[0], [1, 0, 0], atol=0.05)  # e1: along the strip, first camera on the left
    assert np.allclose(np.cross(axes[0], axes[1]), axes[2])
    top = pv._panels(axes)[0]
    lines = pv.frustum_lines(scene.centers, scene.rotations, scene.intrinsics, scene.sizes, 0.2)
    s, offset = pv.panel_fit(top, points, lines)
    uv = pv.project(scene.centers, top, s, offset)
    mid = pv.project(np.array([0.0, 1, 0]), top, s, offset)  # the strip's centre
    assert uv[0, 0] < uv[1, 0] < uv[2, 0]  # left to right in order
    assert np.all(uv[:, 1] > mid[1] + 20)  # seen from above, the cameras are below (in front of) the strip
    assert np.all((uv >= 0) & (uv < [pv.PANEL_W, pv.PANEL_H]))
    img = pv.render_preview(scene, pv.caption_lines(3, 3, len(points), 0.5))
    bgr = pv.camera_colors(scene.camera_ids)[:, ::-1]
    for k, (u, v) in enumerate(np.round(uv).astype(int)):  # each centre is drawn in its camera's colour
        assert np.abs(img[v, u].astype(int) - bgr[k]).max() <= 40, (k, img[v, u], bgr[k])


def test_outliers_do_not_shrink_the_scene():
    rng = np.random.default_rng(1)
    points = np.concatenate([rng.uniform(-1, 1, (5000, 3)), [[1e6, 1e6, 1e6], [-1e6, 0, 0]]])
    cams = [_camera([x, -2, 0], LOOK_Y) for x in (-0.5, 0.5)]
    scene = _scene(cams, points)
    top = pv._panels(pv.view_axes(scene.rotations, scene.points, scene.centers))[0]
    lines = pv.frustum_lines(scene.centers, scene.rotations, scene.intrinsics, scene.sizes, 0.1)
    s, _ = pv.panel_fit(top, points, lines)
    assert s > 50  # pixels per unit: the unit cube fills the panel, the two far points are off it
    img = pv.render_preview(scene, ["caption"])
    area = img[26 : pv.PANEL_H, : pv.PANEL_W]
    _, cols = np.nonzero(np.any(area != np.array(pv.BACKGROUND, np.uint8), axis=-1))
    assert np.ptp(cols) > 0.6 * pv.PANEL_W  # what is drawn spans the panel


def test_subsample_keeps_the_bound():
    assert np.array_equal(pv.subsample(5, 10), np.arange(5))
    idx = pv.subsample(1_000_000, pv.MAX_DRAWN_POINTS, seed=3)
    assert len(idx) == pv.MAX_DRAWN_POINTS and len(np.unique(idx)) == len(idx) and np.all(np.diff(idx) > 0)
    assert idx.min() >= 0 and idx.max() < 1_000_000


def test_camera_colours_by_order_or_by_camera():
    by_order = pv.camera_colors(np.ones(5, int))
    assert by_order.shape == (5, 3) and by_order.dtype == np.uint8 and len({tuple(c) for c in by_order}) == 5
    by_camera = pv.camera_colors(np.array([3, 7, 3, 7, 9]))
    assert (by_camera[0] == by_camera[2]).all() and (by_camera[1] == by_camera[3]).all()
    assert len({tuple(c) for c in by_camera}) == 3


def test_caption_names_registered_error_and_auc():
    first = pv.caption_lines(11, 12, 345, 0.4321, auc30=87.25)[0]
    assert "11 / 12 images registered" in first and "0.43 px" in first and "AUC@30 87.2" in first
    assert "AUC" not in pv.caption_lines(11, 12, 345, 0.4321)[0]


def test_glb_counts_find_a_missing_camera():
    trimesh = pytest.importorskip("trimesh")
    rng = np.random.default_rng(2)
    points = rng.uniform(-1, 1, (300, 3))
    colors = rng.integers(0, 256, (300, 3)).astype(np.uint8)
    scene = _scene([_camera([x, -2, 0], LOOK_Y) for x in (-1.0, 0.0, 1.0)], points, colors)
    data = pv.scene_glb(scene)
    assert pv.glb_counts(data) == {"points": 300, "cameras": 3}
    loaded = trimesh.load(trimesh.util.wrap_as_stream(data), file_type="glb", force="scene")
    cloud = loaded.geometry["points"]
    assert np.array_equal(np.asarray(cloud.colors)[:, :3], colors)  # the points keep their colours
    T = loaded.graph["points"][0]
    assert np.allclose(T, pv.glb_transform(scene)) and np.allclose(cloud.vertices, points)
    assert np.allclose(T[:3, :3] @ [0, 0, 1], [0, 1, 0])  # the cameras' up is glTF's +Y
    # Planted: the same glb with one camera node removed is told apart.
    loaded.delete_geometry("camera_im001.png")
    fewer = pv.glb_counts(loaded.export(file_type="glb"))
    assert fewer == {"points": 300, "cameras": 2} and fewer != pv.glb_counts(data)
    # A glb of the arrays with one camera fewer, too; and a path node that is not a camera is not counted.
    two = scene._replace(**{f: getattr(scene, f)[:2] for f in ("names", "centers", "rotations", "intrinsics",
                                                               "sizes", "camera_ids")})  # fmt: skip
    assert pv.glb_counts(pv.scene_glb(two))["cameras"] == 2
    other = trimesh.Scene()
    other.add_geometry(trimesh.load_path(np.zeros((2, 2, 3)) + [[0, 0, 0], [1, 1, 1]]), node_name="axis")
    assert pv.glb_counts(other.export(file_type="glb")) == {"points": 0, "cameras": 0}


def test_many_points_are_subsampled_in_the_glb_and_the_picture():
    pytest.importorskip("trimesh")
    rng = np.random.default_rng(4)
    n = pv.MAX_GLB_POINTS + 1000
    points = rng.normal(size=(n, 3))
    scene = _scene([_camera([0, -3, 0], LOOK_Y), _camera([1, -3, 0], LOOK_Y)], points,
                   np.full((n, 3), 180, np.uint8))  # fmt: skip
    assert pv.glb_counts(pv.scene_glb(scene)) == {"points": pv.MAX_GLB_POINTS, "cameras": 2}
    assert pv.render_preview(scene, ["c"]).shape == (pv.IMAGE_H, pv.IMAGE_W, 3)
