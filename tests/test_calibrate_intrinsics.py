"""Known intrinsics (``calibrate.py --camera-params``, ``CalibrationOptions.intrinsics``): checked against the
camera model before any matching, held fixed by bundle adjustment unless ``--refine-intrinsics``, recorded in
``summary.json``; and no temporary database is left behind when a later stage fails."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest

from spider_jax.sfm import CalibrationError

try:
    import pycolmap
except ImportError:
    pycolmap = None

pytestmark = pytest.mark.skipif(pycolmap is None, reason="pycolmap is not installed (pip install -e '.[sfm]')")


class NoMatching:
    """A matcher that fails the test if the pipeline gets as far as matching."""

    name = "oracle"

    def describe(self) -> dict:
        return {"matcher": "none"}

    def match_pairs(self, pairs, keys=None):
        raise AssertionError("matching ran: the options should have been refused before it")


def _noise_folder(root, n=3, H=96, W=128):
    from PIL import Image

    rng = np.random.default_rng(0)
    os.makedirs(root, exist_ok=True)
    for k in range(n):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), dtype=np.uint8)).save(os.path.join(root, f"{k}.png"))
    return root


def _leftovers(out) -> list[str]:
    return [f for f in os.listdir(out) if ".tmp" in f] if os.path.isdir(out) else []


BAD = [  # (camera_model, camera_params, the error) on 128x96 images
    ("PINHOLE", "700,320,240", "--camera-params for PINHOLE are fx,fy,cx,cy (4 numbers), got 3: 700,320,240"),
    ("PINHOLE", "abc", "--camera-params for PINHOLE are fx,fy,cx,cy (4 numbers), got 1: abc"),
    ("PINHOLE", "100,100,abc,48", "--camera-params for PINHOLE are fx,fy,cx,cy (4 numbers), got 'abc', not a number"),
    ("PINHOLE", "100,nan,64,48", "got a value that is not finite"),
    ("PINHOLE", "0,100,64,48", "the focal length fx=0 must be > 0"),
    ("PINHOLE", "100,100,200,48", "principal point cx,cy = 200,48 is outside the 128x96 image"),
    ("PINHOLE", "100,100,64,-1", "principal point cx,cy = 64,-1 is outside the 128x96 image"),
    # PINHOLE's fx,fy,cx,cy given to the default SIMPLE_RADIAL (f,cx,cy,k): cx would be 150
    ("SIMPLE_RADIAL", "150,150,64,48", "cx,cy = 150,64 is outside the 128x96 image (--camera-params for SIMPLE_RADIAL"),
    ("OPENCV", "100,100,64,48", "--camera-params for OPENCV are fx,fy,cx,cy,k1,k2,p1,p2 (8 numbers), got 4"),
]


@pytest.mark.parametrize("model,params,message", BAD)
def test_bad_camera_params_fail_before_matching(tmp_path, model, params, message):
    from spider_jax.sfm.pipeline import calibrate

    images, out = _noise_folder(tmp_path / "images"), tmp_path / "out"
    with pytest.raises(CalibrationError, match=re.escape(message)) as e:
        calibrate(images, out, NoMatching(), camera_model=model, camera_params=params, progress=False)
    assert set(e.value.seconds) <= {"images"}  # no later stage started
    assert _leftovers(out) == [] and not os.path.exists(out / "database.db")


def test_bad_per_image_intrinsics_and_refine_without_intrinsics(tmp_path):
    from spider_jax.sfm.pipeline import calibrate

    images, out = _noise_folder(tmp_path / "images"), tmp_path / "out"
    K = np.array([[100.0, 0, 63.5], [0, 100, 47.5], [0, 0, 1]])
    cases = {
        "principal point cx,cy = 64,148 is outside the 128x96 image": {"1.png": K + [[0, 0, 0], [0, 0, 100], [0] * 3]},
        "focal lengths > 0": {"1.png": K * [[-1], [1], [1]]},
        "'9.png' is not an image of the folder": {"9.png": K},
    }
    for message, intrinsics in cases.items():
        with pytest.raises(CalibrationError, match=re.escape(message)):
            calibrate(images, out, NoMatching(), camera_model="PINHOLE", intrinsics=intrinsics, progress=False)
    with pytest.raises(CalibrationError, match="--refine-intrinsics refines given intrinsics"):
        calibrate(images, out, NoMatching(), refine_intrinsics=True, progress=False)
    assert _leftovers(out) == []


def test_cli_refuses_bad_params_and_help_gives_the_order(tmp_path, monkeypatch, capsys):
    """The CLI's message names the order; ``--help`` lists each model's order as pycolmap has it."""
    import calibrate as cli
    from spider_jax.sfm import matching

    monkeypatch.setattr(matching, "make_calibration_matcher", lambda *a, **kw: (NoMatching(), {}))
    images, out = _noise_folder(tmp_path / "images"), tmp_path / "out"
    argv = [str(images), "--out", str(out), "--camera-model", "PINHOLE", "--camera-params", "700,320,240"]
    assert cli.main([*argv, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "error: --camera-params for PINHOLE are fx,fy,cx,cy (4 numbers), got 3: 700,320,240" in err, err
    assert _leftovers(out) == []
    for model, order in cli.CAMERA_PARAMS_ORDER.items():
        cam = pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1)
        assert order == cam.params_info.replace(" ", "")
    with pytest.raises(SystemExit):
        cli.parse_args(["--help"])
    help_text = capsys.readouterr().out
    for model, order in cli.CAMERA_PARAMS_ORDER.items():
        assert f"{model}: {order}" in help_text
    assert "--refine-intrinsics" in help_text


def test_mapper_options_hold_known_intrinsics_fixed():
    """Both mappers' bundle adjustments hold known intrinsics fixed; an explicit ``--mapper-option`` wins."""
    from spider_jax.sfm.intrinsics import intrinsics_mode, refine_flags
    from spider_jax.sfm.mapping import mapper_options
    from spider_jax.sfm.pipeline import CalibrationOptions

    off = dict.fromkeys(("focal_length", "principal_point", "extra_params"), False)
    known = CalibrationOptions(camera_params="1,1,1,1")
    for mapper, flag in (("incremental", "ba_refine_focal_length"),
                         ("global", "mapper.bundle_adjustment.refine_focal_length")):  # fmt: skip
        fixed = mapper_options(mapper, 10, fixed_intrinsics=True)
        assert refine_flags(fixed) == off and intrinsics_mode(known, fixed) == "fixed"
        free = mapper_options(mapper, 10)
        assert refine_flags(free)["focal_length"] and intrinsics_mode(known, free) == "refined"
        assert intrinsics_mode(CalibrationOptions(), free) == "self-calibrated"
        user = mapper_options(mapper, 10, settings=(f"{flag}=true",), fixed_intrinsics=True)
        assert refine_flags(user) == off | {"focal_length": True} and intrinsics_mode(known, user) == "refined"


def _calibrate_known_K(scene12, out, **kw):
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher, colmap_params

    s, root = scene12
    params = colmap_params(s.K)
    matcher = OracleMatcher(s, noise_px=0.5, keep=0.04)  # SPIDER-like: sampled, noisy
    summary = calibrate(root / "images", out, matcher, camera_model="PINHOLE", single_camera=True, cell=2.0,
                        camera_params=",".join(repr(p) for p in params), progress=False, **kw)  # fmt: skip
    (cam,) = pycolmap.Reconstruction(str(out / "sparse" / "0")).cameras.values()
    return summary, np.asarray(params), np.asarray(cam.params)


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_known_K_is_held_fixed(scene12, tmp_path, mapper):
    """The true pinhole K as ``camera_params``: the written model has exactly those parameters (today's
    bundle adjustment moved fx 115.2 -> 117.3 on this scene), every view registers, the summary says so."""
    summary, want, got = _calibrate_known_K(scene12, tmp_path / "out", mapper=mapper)
    assert summary["registered"] >= 11, summary
    np.testing.assert_array_equal(got, want)
    assert summary["config"]["intrinsics"] == "fixed" and summary["config"]["camera_params"] == want.tolist()
    with open(tmp_path / "out" / "summary.json") as f:
        assert json.load(f)["config"]["intrinsics"] == "fixed"
    db = pycolmap.Database.open(str(tmp_path / "out" / "database.db"))
    try:  # a prior focal length: verification estimates essential matrices with the known K
        assert [c.has_prior_focal_length for c in db.read_all_cameras()] == [True]
    finally:
        db.close()


def test_refine_intrinsics_lets_them_move(scene12, tmp_path):
    summary, want, got = _calibrate_known_K(scene12, tmp_path / "out", refine_intrinsics=True)
    assert summary["registered"] >= 11 and summary["config"]["intrinsics"] == "refined"
    assert not np.array_equal(got, want) and np.allclose(got, want, rtol=0.05)


def test_failing_later_stage_leaves_no_temporary_database(scene12, tmp_path, monkeypatch):
    """A database write or the verification that raises (an error, an interrupt) removes ``database.db.tmp*``."""
    from spider_jax.sfm import database as dbm
    from spider_jax.sfm.pipeline import calibrate
    from spider_jax.testing.scenes import OracleMatcher

    s, root = scene12

    def fail(*args, **kw):
        raise KeyboardInterrupt

    out = tmp_path / "out"
    for stage in ("write_features", "verify"):
        with monkeypatch.context() as m:
            m.setattr(dbm, stage, fail)
            with pytest.raises(KeyboardInterrupt):
                calibrate(root / "images", out, OracleMatcher(s, keep=0.01), camera_model="PINHOLE",
                          pairs="sequential:1", progress=False)  # fmt: skip
        assert _leftovers(out) == [], stage
