"""calibrate.py and spider_jax.sfm: synthetic multi-view scenes (8 views, 96x128, known K and poses).

The oracle matcher feeds the true dense warp through the same interface as SPIDER's matches; SIFT runs
the same pipeline end to end. Tests that need pycolmap skip when it is absent (``pip install -e .[sfm]``).
"""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from spider_jax.sfm import CalibrationError
from spider_jax.sfm.features import KeypointIndex
from spider_jax.sfm.pairs import (
    SiftVladDescriptor,
    exhaustive_pairs,
    make_pairs,
    parse_pairs_spec,
    retrieval_pairs,
    sequential_pairs,
)
from spider_jax.sfm.scores import score_poses

try:
    import pycolmap
except ImportError:
    pycolmap = None

needs_pycolmap = pytest.mark.skipif(pycolmap is None, reason="pycolmap is not installed (pip install -e '.[sfm]')")


# ---------------------------------------------------------------------------------------------- units
def test_pairs_are_symmetric_and_deduplicated():
    assert exhaustive_pairs(4) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert sequential_pairs(5, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
    assert sequential_pairs(3, 10) == exhaustive_pairs(3)
    # 0~1 and 2~3 are near each other: each direction's top-1 gives the same pair once.
    d = np.array([[1.0, 0.0], [0.99, 0.1], [0.0, 1.0], [0.1, 0.99]])
    assert retrieval_pairs(d, 1) == [(0, 1), (2, 3)]
    assert make_pairs("retrieval:9", 4, d) == exhaustive_pairs(4)
    assert parse_pairs_spec("sequential:3") == ("sequential", 3)
    for bad in ("sequential", "retrieval:0", "exhaustive:2", "nearest:3", "sequential:x"):
        with pytest.raises(ValueError, match="--pairs"):
            parse_pairs_spec(bad)


def test_keypoint_index_shares_keypoints_across_pairs():
    # The same 3-D point seen in images 0, 1, 2 at slightly different sub-pixel positions per pair.
    idx = KeypointIndex([100, 100, 100], cell=4.0)
    idx.add(0, 1, [[10.2, 10.1], [50, 50]], [[20.3, 20.0], [60, 60]], [1.0, 1.0])
    idx.add(1, 2, [[21.0, 21.5], [61, 61]], [[30.0, 30.0], [70, 70]], [1.0, 1.0])
    idx.add(0, 2, [[10.9, 10.4]], [[31.0, 29.5]], [0.5])
    idx.finalize()
    assert [len(k) for k in idx.keypoints] == [2, 2, 2]
    # The keypoint of image 1's first cell is the confidence-weighted mean of both pairs' positions.
    k1 = idx.keypoints[1][0]
    np.testing.assert_allclose(k1, [(20.3 + 21.0) / 2, (20.0 + 21.5) / 2], rtol=1e-6)
    m01 = idx.pair_matches(0, 1, [[10.2, 10.1], [50, 50]], [[20.3, 20.0], [60, 60]], [1.0, 1.0])
    m12 = idx.pair_matches(1, 2, [[21.0, 21.5]], [[30.0, 30.0]], [1.0])
    m02 = idx.pair_matches(0, 2, [[10.9, 10.4]], [[31.0, 29.5]], [0.5])
    # A track 0 -> 1 -> 2 that closes on 0 -> 2: the same keypoint indices in every pair.
    assert m01[0].tolist() == [0, 0] and m12[0].tolist() == [0, 0] and m02[0].tolist() == [0, 0]


def test_keypoint_index_one_to_one_and_filters():
    idx = KeypointIndex([64, 64], cell=4.0, min_conf=0.1)
    k0 = [[1, 1], [2, 2], [1, 2], [30, 30], [40, 40]]
    k1 = [[5, 5], [5, 6], [20, 20], [50, 50], [np.nan, 3]]
    conf = [0.5, 0.5, 0.9, 0.05, 1.0]  # cell (0,0) of image 0 -> cell (1,1) twice (1.0) or (5,5) once (0.9)
    idx.add(0, 1, k0, k1, conf)
    idx.finalize()
    m = idx.pair_matches(0, 1, k0, k1, conf)
    assert len(m) == 1  # one-to-one; the low-confidence and the non-finite matches are gone
    np.testing.assert_allclose(idx.keypoints[1][m[0, 1]], [5, 5.5])
    exact = KeypointIndex([64, 64], cell=0)
    exact.add(0, 1, [[1.25, 2.5], [1.25, 2.5001]], [[3, 3], [4, 4]], [1, 1])
    exact.finalize()
    assert len(exact.keypoints[0]) == 2  # cell 0: exact coordinates, nothing merged


def test_scores():
    rng = np.random.default_rng(0)

    def rot(axis, deg):
        a = np.radians(deg)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K

    gt = {f"{i}.png": (rot(np.array([0, 1.0, 0]), 10 * i), rng.normal(size=3)) for i in range(4)}
    s = score_poses(gt, gt)
    assert s["rra5"] == s["rta5"] == s["auc30"] == 100.0 and s["n_pairs"] == 6
    # A similarity transform of the world changes nothing.
    R, scale, c = rot(np.array([1.0, 0, 0]), 33), 2.5, np.array([1.0, -2, 3])
    sim = {n: (Ri @ R.T, scale * (ti - Ri @ R.T @ c)) for n, (Ri, ti) in gt.items()}
    assert score_poses(gt, sim)["auc30"] == pytest.approx(100.0)
    # One image 10 degrees off: its 3 pairs fail RRA@5, pass RRA@15.
    bad = dict(gt)
    bad["3.png"] = (rot(np.array([0, 0, 1.0]), 10) @ gt["3.png"][0], gt["3.png"][1])
    s = score_poses(gt, bad)
    assert s["rra5"] == pytest.approx(50.0) and s["rra15"] == 100.0
    # An unregistered image fails all its pairs.
    s = score_poses(gt, {n: p for n, p in gt.items() if n != "0.png"})
    assert s["rra30"] == pytest.approx(50.0) and s["auc30"] == pytest.approx(50.0)
    assert s["n_gt_images_registered"] == 3


def test_pair_errors_are_the_per_pair_formula():
    """The vectorised ``pair_errors`` (one row of pairs at a time) against the per-pair formula, on random
    poses with two unregistered images. Tolerance: arccos near 1 turns float64 rounding (~1e-16) into
    ~1e-6 degrees."""
    from spider_jax.sfm.scores import pair_errors, rotation_angle_deg, vector_angle_deg

    rng = np.random.default_rng(1)

    def pose():
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        return q * np.sign(np.linalg.det(q)), rng.normal(size=3)

    gt = {f"{i:02d}.png": pose() for i in range(9)}
    noisy = {
        n: (R @ pose()[0] if i % 3 else R, t + 0.1 * rng.normal(size=3)) for i, (n, (R, t)) in enumerate(gt.items())
    }
    est = {n: p for n, p in noisy.items() if n not in ("02.png", "07.png")}
    pairs, e_r, e_t = pair_errors(gt, est)
    names = sorted(gt)
    assert pairs == [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    for (a, b), r, t in zip(pairs, e_r, e_t, strict=True):
        if a not in est or b not in est:
            assert r == t == 180.0
            continue
        rel = [(P[b][0] @ P[a][0].T, P[b][1] - P[b][0] @ P[a][0].T @ P[a][1]) for P in (gt, est)]
        assert r == pytest.approx(float(rotation_angle_deg(rel[1][0].T @ rel[0][0])), abs=1e-5)
        assert t == pytest.approx(float(vector_angle_deg(rel[1][1], rel[0][1])), abs=1e-5)
    assert (e_r[[i for i, p in enumerate(pairs) if "02.png" not in p and "07.png" not in p]] < 180).all()
    assert pair_errors({}, {})[0] == [] and pair_errors(dict(list(gt.items())[:1]), est)[1].shape == (0,)


# ---------------------------------------------------------------------------------------------- scenes
@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    root = tmp_path_factory.mktemp("scene")
    s = make_multiview_scene(8, H=96, W=128, seed=0)
    write_scene(s, root / "images", root / "gt")
    return s, root


def _model_checks(out_dir, n_images):
    """The written model opens with pycolmap, in both formats, and holds multi-view tracks."""
    model = os.path.join(out_dir, "sparse", "0")
    for ext in ("bin", "txt"):
        for f in ("cameras", "images", "points3D"):
            assert os.path.isfile(os.path.join(model, f"{f}.{ext}"))
    rec = pycolmap.Reconstruction(model)
    assert rec.num_reg_images() <= n_images
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    return rec, lengths


@needs_pycolmap
def test_oracle_calibration_registers_every_view(scene, tmp_path):
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene
    out = tmp_path / "out"
    summary = calibrate(root / "images", out, OracleMatcher(s), camera_model="PINHOLE", single_camera=True,
                        gt_dir=root / "gt", progress=False)  # fmt: skip
    assert summary["registered"] == summary["n_images"] == 8 and summary["unregistered"] == []
    sc = summary["scores"]
    assert sc["max_rotation_error_deg"] < 1.0, sc
    assert sc["median_translation_angle_deg"] < 1.0, sc
    assert sc["rra5"] == sc["rta5"] == 100.0 and sc["auc30"] > 95.0
    assert summary["mean_reprojection_error"] < 1.0
    with open(out / "summary.json") as f:
        on_disk = json.load(f)
    for key in ("registered", "n_images", "points3d", "mean_track_length", "mean_reprojection_error", "seconds"):
        assert key in on_disk
    assert set(on_disk["scores"]) >= {"rra5", "rra15", "rra30", "rta5", "rta15", "rta30", "auc30"}
    rec, lengths = _model_checks(out, 8)
    assert rec.num_reg_images() == 8
    assert (lengths >= 3).sum() > 100 and lengths.max() >= 6  # tracks across many views, not pairs
    assert os.path.isfile(out / "database.db")


@needs_pycolmap
def test_sampled_noisy_dense_matches_form_tracks(scene, tmp_path):
    """SPIDER-like matches: 4 % of the dense warp per pair, 0.5 px noise. Cells merge them into tracks."""
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene
    kw = dict(camera_model="PINHOLE", single_camera=True, gt_dir=root / "gt", progress=False)
    summary = calibrate(root / "images", tmp_path / "a", OracleMatcher(s, noise_px=0.5, keep=0.04), cell=2.0, **kw)
    assert summary["registered"] == 8 and summary["scores"]["max_rotation_error_deg"] < 1.5, summary["scores"]
    assert summary["mean_track_length"] > 3
    # Without merging (exact coordinates) the same matches share almost no keypoint across pairs.
    with pytest.raises(CalibrationError, match="registered|mapper"):
        calibrate(root / "images", tmp_path / "b", OracleMatcher(s, noise_px=0.5, keep=0.04), cell=0, **kw)


@needs_pycolmap
@pytest.mark.parametrize("mapper", ["global"])
def test_oracle_global_mapper_and_resume(scene, tmp_path, mapper):
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene
    out = tmp_path / "out"

    class Interrupted(OracleMatcher):
        calls = 0

        def match_pairs(self, pairs, keys=None):
            Interrupted.calls += 1
            if Interrupted.calls > 3:
                raise KeyboardInterrupt
            return super().match_pairs(pairs, keys)

    kw = dict(cell=2.0, camera_model="PINHOLE", single_camera=True, gt_dir=root / "gt", progress=False, batch=4)
    with pytest.raises(KeyboardInterrupt):
        calibrate(root / "images", out, Interrupted(s, stride=2), mapper=mapper, **kw)
    assert len([f for f in os.listdir(out / "matches") if f.endswith(".npz")]) == 12  # 3 batches of 4
    assert not (out / "summary.json").exists() and not (out / "sparse" / "0").exists()

    summary = calibrate(root / "images", out, OracleMatcher(s, stride=2), mapper=mapper, **kw)
    assert summary["pairs_from_cache"] == 12 and summary["pairs_matched_now"] == 16
    assert summary["registered"] == 8 and summary["scores"]["max_rotation_error_deg"] < 1.5
    kw["overwrite"] = True  # out holds a finished model now: replacing it needs overwrite

    class NeverCalled(OracleMatcher):
        def match_pairs(self, pairs, keys=None):
            raise AssertionError("re-mapping must not re-match")

    again = calibrate(root / "images", out, NeverCalled(s, stride=2), mapper="incremental",
                      mapper_options=("init_min_tri_angle=8",), **kw)  # fmt: skip
    assert again["pairs_from_cache"] == 28 and again["registered"] == 8
    assert again["config"]["mapper_options"] == ["init_min_tri_angle=8"]
    # Mapper settings reach pycolmap (no initial pair has 10^6 inliers, even relaxed): no model, and the
    # matches stay; a bad one fails before the matching.
    with pytest.raises(CalibrationError, match="built no model"):
        calibrate(root / "images", out, NeverCalled(s, stride=2), mapper="incremental",
                  mapper_options=("mapper.init_min_num_inliers=1000000",), **kw)  # fmt: skip
    with pytest.raises(CalibrationError, match="no such option; did you mean mapper.init_min_tri_angle"):
        calibrate(root / "images", out, NeverCalled(s, stride=2), mapper_options=("init_min_tri_angel=8",), **kw)
    assert len([f for f in os.listdir(out / "matches") if f.endswith(".npz")]) == 28
    # Another matcher configuration refuses the cached matches.
    with pytest.raises(CalibrationError, match="another matcher configuration"):
        calibrate(root / "images", out, OracleMatcher(s, stride=1), **kw)


@needs_pycolmap
def test_pair_without_matches_is_skipped(scene, tmp_path):
    from spider_jax.api import Matches
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene

    class OneEmpty(OracleMatcher):
        def match_pairs(self, pairs, keys=None):
            out = super().match_pairs(pairs, keys)
            e = np.zeros((0, 2), np.float32)
            return [Matches(e, e, e, e, np.zeros(0, np.float32), np.zeros(0, np.int8), None, None)
                    if p.image0.endswith("view_000.png") and p.image1.endswith("view_007.png") else m
                    for p, m in zip(pairs, out)]  # fmt: skip

    summary = calibrate(root / "images", tmp_path / "out", OneEmpty(s, stride=2), cell=2.0, camera_model="PINHOLE",
                        single_camera=True, progress=False)  # fmt: skip
    assert summary["pairs_without_matches"] == 1 and summary["pairs_with_matches"] == 27
    assert summary["registered"] == 8


@needs_pycolmap
def test_oracle_retrieval_pairs(scene, tmp_path):
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene
    summary = calibrate(root / "images", tmp_path / "out", OracleMatcher(s, stride=2), pairs="retrieval:2", cell=2.0,
                        camera_model="PINHOLE", single_camera=True, gt_dir=root / "gt", progress=False)  # fmt: skip
    assert 8 <= summary["n_pairs"] < 28  # each image with its 2 nearest (VLAD on SIFT), symmetrised
    assert summary["config"]["retrieval"]["descriptor"] == SiftVladDescriptor.name
    pairs = [line.split() for line in (tmp_path / "out" / "pairs.txt").read_text().splitlines()]
    assert {n for p in pairs for n in p} == set(s.names) and len({tuple(sorted(p)) for p in pairs}) == len(pairs)
    assert summary["registered"] == 8 and summary["scores"]["rra5"] == 100.0


@needs_pycolmap
def test_cli_encode_once_and_cache_flags(tmp_path, monkeypatch, capsys):
    """``--no-encode-once`` / ``--cache-gb`` / ``--bn-mode`` reach the SPIDER matcher; a bound that is not
    positive is refused."""
    import calibrate as cli
    from spider_jax.sfm import matching

    seen = []

    def capture(*args, **kw):
        seen.append(kw)
        raise ValueError("captured")

    monkeypatch.setattr(matching, "make_calibration_matcher", capture)
    base = [str(tmp_path), "--out", str(tmp_path / "out"), "--random-weights", "--config", "tiny"]
    assert cli.main(base) == 2 and cli.main([*base, "--no-encode-once", "--cache-gb", "0.5", "--bn-mode", "eval"]) == 2
    got = [(k["encode_once"], k["cache_bytes"], k["bn_mode"]) for k in seen]
    assert got == [(True, 2**30, "official"), (False, 2**29, "eval")]
    assert cli.main([*base, "--cache-gb", "0"]) == 2 and len(seen) == 2
    assert "--cache-gb must be positive" in capsys.readouterr().err


def test_sift_calibration_via_cli(tmp_path):
    import calibrate as cli
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    # SIFT needs more pixels than the oracle: 8 views at 192x256.
    s = make_multiview_scene(8, H=192, W=256, seed=0)
    write_scene(s, tmp_path / "images", tmp_path / "gt")
    out = tmp_path / "out"
    argv = [str(tmp_path / "images"), "--out", str(out), "--matcher", "sift", "--gt", str(tmp_path / "gt"),
            "--camera-model", "PINHOLE", "--single-camera", "--pairs", "sequential:3", "--no-progress"]  # fmt: skip
    assert cli.main(argv) == 0
    with open(out / "summary.json") as f:
        summary = json.load(f)
    assert summary["n_images"] == 8 and summary["registered"] >= 6, summary
    assert summary["config"]["matcher"] == "sift" and summary["n_pairs"] == 18
    assert summary["scores"]["rra5"] >= 50.0
    rec, lengths = _model_checks(out, 8)
    assert (lengths >= 3).any()


@needs_pycolmap
def test_intrinsics_from_exif_prior_or_given(tmp_path):
    from PIL import Image
    from PIL.ExifTags import IFD

    from spider_jax.sfm.database import create_database
    from spider_jax.sfm.images import list_images

    rng = np.random.default_rng(0)
    exif = Image.Exif()
    exif.get_ifd(IFD.Exif)[0xA405] = 30  # focal length in 35 mm film: COLMAP scales by the image diagonal
    Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(tmp_path / "a.jpg", exif=exif)
    Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(tmp_path / "b.jpg")
    images = list_images(tmp_path)

    def cameras(**kw):
        db_path = tmp_path / "db.db"
        ids = create_database(db_path, tmp_path, images, **kw)
        db = pycolmap.Database.open(str(db_path))
        try:
            return {im.name: db.read_camera(im.camera_id) for im in db.read_all_images() if im.image_id in ids.values()}
        finally:
            db.close()

    cams = cameras(camera_model="SIMPLE_RADIAL")
    assert cams["a.jpg"].has_prior_focal_length and cams["a.jpg"].params[0] == pytest.approx(
        30 * 160 / np.hypot(36, 24), rel=1e-3
    )
    assert not cams["b.jpg"].has_prior_focal_length and cams["b.jpg"].params[0] == pytest.approx(1.2 * 128)
    cams = cameras(camera_model="PINHOLE", camera_mode="single", camera_params="100,101,64,48")
    assert cams["a.jpg"].camera_id == cams["b.jpg"].camera_id
    np.testing.assert_allclose(cams["b.jpg"].params, [100, 101, 64, 48])
    K = np.array([[90.0, 0, 63.5], [0, 91, 47.5], [0, 0, 1]])
    cams = cameras(camera_model="OPENCV", intrinsics={"a.jpg": K})
    np.testing.assert_allclose(cams["a.jpg"].params, [90, 91, 64, 48, 0, 0, 0, 0])
    with pytest.raises(CalibrationError, match="camera-model"):
        cameras(camera_model="FISHEYE")


# ---------------------------------------------------------------------------------------------- bad input
def _write_png(path, image):
    from PIL import Image

    os.makedirs(os.path.dirname(path), exist_ok=True)
    Image.fromarray(image).save(path)


@needs_pycolmap
def test_mapper_options_are_typed_and_checked():
    """``--mapper-option NAME=VALUE``: a pipeline option or a nested group's, by plain or dotted name, parsed
    as the option's type; our own settings are overridable; anything else is a clear error."""
    from spider_jax.sfm.mapping import mapper_options

    o = mapper_options("incremental", 100, settings=("init_min_tri_angle=8", "mapper.abs_pose_min_num_inliers=15",
                                                     "multiple_models=false", "min_num_matches=30"))  # fmt: skip
    assert (o.mapper.init_min_tri_angle, o.mapper.abs_pose_min_num_inliers) == (8.0, 15)
    assert o.multiple_models is False and o.min_num_matches == 30
    ours = mapper_options("incremental", 100, seed=3)
    assert (ours.min_model_size, ours.random_seed, ours.ba_refine_principal_point) == (10, 3, False)
    assert ours.min_num_matches == pycolmap.IncrementalPipelineOptions().min_num_matches  # COLMAP's default
    g = mapper_options("global", 100, settings=("min_model_size=5", "random_seed=7"))
    assert (g.min_model_size, g.random_seed) == (5, 7)
    assert str(mapper_options("incremental", 100, settings=("snapshot_path=/tmp/snaps",)).snapshot_path) == "/tmp/snaps"
    bad = {
        "init_min_tri_angel=8": "no such option; did you mean mapper.init_min_tri_angle",
        "init_min_tri_angle=wide": "'wide' is not a float",
        "multiple_models=maybe": "'maybe' is not a bool",
        "abs_pose_min_num_inliers=1.5": "'1.5' is not an int",
        "mapper=3": "IncrementalMapperOptions options cannot be set",
        "image_names=a.png": "list options cannot be set",
        "ba_local_backend.name=x": "'ba_local_backend' is not an option group",
        "snapshot_path.name=x": "'snapshot_path' is not an option group",  # a path, not a group
        "name=x": "no such option",
        "init_min_tri_angle": "expected NAME=VALUE",
    }
    for setting, message in bad.items():
        with pytest.raises(CalibrationError, match=re.escape(message)):
            mapper_options("incremental", 100, settings=(setting,))


def test_bad_input_folders(tmp_path):
    from spider_jax.sfm.images import list_images

    with pytest.raises(CalibrationError, match="not a directory"):
        list_images(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CalibrationError, match="no images"):
        list_images(tmp_path / "empty")
    rng = np.random.default_rng(0)
    a = rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)
    _write_png(tmp_path / "dup" / "a.png", a)
    _write_png(tmp_path / "dup" / "sub" / "b.png", a)
    with pytest.raises(CalibrationError, match=r"sub/b.png: identical to a.png"):
        list_images(tmp_path / "dup")
    _write_png(tmp_path / "bad" / "a.png", a)
    _write_png(tmp_path / "bad" / "b.png", a[::-1].copy())
    (tmp_path / "bad" / "c.jpg").write_bytes(b"not a jpeg at all")
    with pytest.raises(CalibrationError, match=r"c.jpg: cannot be read as an image"):
        list_images(tmp_path / "bad")
    os.remove(tmp_path / "bad" / "c.jpg")
    assert [im.name for im in list_images(tmp_path / "bad")] == ["a.png", "b.png"]


@needs_pycolmap
def test_scene_that_does_not_register_leaves_no_model(tmp_path):
    import calibrate as cli

    rng = np.random.default_rng(1)
    for k in range(4):  # unrelated noise images: SIFT finds keypoints, no pair verifies
        _write_png(tmp_path / "noise" / f"{k}.png", rng.integers(0, 255, (96, 128, 3), dtype=np.uint8))
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # an earlier run's results: refused, then kept by a failed --overwrite
    argv = [str(tmp_path / "noise"), "--out", str(out), "--matcher", "sift", "--no-progress"]
    assert cli.main(argv) == 2 and not (out / "matches").exists()
    assert cli.main([*argv, "--overwrite"]) == 2
    assert (out / "summary.json").read_text() == "{}" and not (out / "sparse" / "0").exists()
    os.remove(out / "summary.json")
    from spider_jax.sfm.matching import CachedSiftMatcher
    from spider_jax.sfm.pipeline import calibrate

    with pytest.raises(CalibrationError, match="no pair .* passed geometric verification|built no model") as e:
        calibrate(tmp_path / "noise", out, CachedSiftMatcher(), progress=False)
    assert {"images", "matching", "keypoints", "database"} <= set(e.value.seconds)
    (tmp_path / "empty").mkdir()
    assert cli.main([str(tmp_path / "empty"), "--out", str(out), "--matcher", "sift"]) == 2
    with pytest.raises(CalibrationError, match="no images"):
        calibrate(tmp_path / "empty", out, CachedSiftMatcher(), progress=False)


# ---------------------------------------------------------------------------------------------- SPIDER
@needs_pycolmap
def test_spider_matcher_path_tiny_random_weights(scene, tmp_path):
    """The SPIDER path end to end with the tiny random-weight model on 3 views: retrieval descriptors
    from the encoder, one batched forward for the 3 same-size pairs, the cache, and, since random
    weights match nothing consistently, a clear error and no model."""
    from spider_jax.sfm.matching import make_calibration_matcher
    from spider_jax.sfm.pairs import SpiderGlobalDescriptor
    from spider_jax.sfm.pipeline import calibrate

    s, root = scene
    three = tmp_path / "three"
    three.mkdir()
    for name in s.names[:3]:
        os.symlink(root / "images" / name, three / name)
    matcher, extra = make_calibration_matcher("spider", random_weights=True, config="tiny", num=300, coarse_size=64)
    d = np.stack([SpiderGlobalDescriptor(matcher.matcher)(img) for img in s.images[:3]])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    calls = []

    class Counting:
        name, describe = matcher.name, matcher.describe

        def match_pairs(self, pairs, keys):
            calls.append(len(pairs))
            return matcher.match_pairs(pairs, keys)

    out = tmp_path / "out"
    with pytest.raises(CalibrationError, match="verification|mapper|only [0-2] of 3 images registered"):
        calibrate(three, out, Counting(), pairs="retrieval:2", batch=4, config=extra, progress=False)
    assert calls == [3]  # the 3 pairs of 3 images in one batch
    cached = [f for f in os.listdir(out / "matches") if f.endswith(".npz")]
    assert len(cached) == 3
    with np.load(out / "matches" / cached[0]) as f:
        k0, k1, conf = f["kpts0"], f["kpts1"], f["conf"]
    assert len(conf) > 300 and np.isfinite(conf).all()
    assert (k0 >= 0).all() and (k0[:, 0] <= 128).all() and (k0[:, 1] <= 96).all() and (k1 >= 0).all()
    assert not (out / "summary.json").exists() and not (out / "sparse" / "0").exists()
