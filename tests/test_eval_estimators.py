"""The robust estimators of ``eval.py --estimator`` (spider_jax.geometry.estimators): OpenCV (the paper's
protocol, unchanged), PoseLib and pycolmap on exact correspondences, the SIFT baseline on a mini
MegaDepth-1500 with each, and what every results file records. PoseLib / pycolmap tests skip when the
``estimators`` extra is not installed."""

from __future__ import annotations

import importlib
import json
import sys

import numpy as np
import pytest

from spider_jax.geometry import estimators as E
from spider_jax.geometry import pose as P
from spider_jax.testing import layouts as S

eval_cli = importlib.import_module("eval")
H, W = 96, 128


def _scene(n=300, noise=0.0, seed=0):
    """Points seen by two pinhole cameras (different K), matches in pixels, and T_0to1."""
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n, 3))
    K0 = np.array([[520.0, 0, 318], [0, 515, 243], [0, 0, 1]])
    K1 = np.array([[610.0, 0, 330], [0, 612, 236], [0, 0, 1]])
    a = 0.15
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([-0.6, 0.05, 0.2])
    proj = lambda K, P3: (K @ P3.T).T[:, :2] / P3[:, 2:]  # noqa: E731
    k0, k1 = proj(K0, X), proj(K1, X @ R.T + t)
    return k0 + rng.normal(0, noise, k0.shape), k1 + rng.normal(0, noise, k1.shape), K0, K1, np.c_[R, t]


def _installed(name):
    return pytest.importorskip(name, reason=f"{name} not installed (pip install -e '.[estimators]')")


def test_opencv_is_the_official_protocol():
    """``opencv`` (and its old name ``ransac``) in the protocol loop is exactly the loop around
    geometry.pose.estimate_pose's official settings (its default), bit for bit."""
    k0, k1, K0, K1, T = _scene(noise=0.3)
    ref = P.repeated_pose_errors(k0, k1, K0, K1, T, rng=np.random.default_rng(7))
    for name in ("opencv", "ransac"):
        est = E.make_estimator(name)
        assert est.name == "opencv" and (est.threshold, est.confidence, est.max_iterations) == (0.5, 0.99999, 1000)
        got = P.repeated_pose_errors(k0, k1, K0, K1, T, est, rng=np.random.default_rng(7))
        assert np.array_equal(got.e_pose, ref.e_pose)
    assert ref.e_pose.max() < 2 and E.opencv_method("ransac") == "ransac" and E.opencv_method("poselib") is None
    magsac = P.repeated_pose_errors(k0, k1, K0, K1, T, E.make_estimator("usac_magsac"), rng=0)
    assert magsac.n_failed == 0 and magsac.e_pose.max() < 2


@pytest.mark.parametrize("name", ["poselib", "pycolmap"])
def test_lo_ransac_estimators_on_exact_matches(name):
    _installed(name)
    k0, k1, K0, K1, T = _scene(noise=0.0)
    k0[:60] = np.random.default_rng(1).uniform(0, 640, (60, 2))  # 20% outliers
    est = E.make_estimator(name)
    pose = est(k0, k1, K0, K1)
    assert pose.ok and pose.inliers[60:].mean() > 0.99 and pose.inliers[:60].mean() < 0.2
    e_t, e_R = P.compute_pose_error(T, pose.R, pose.t)
    assert max(e_t, e_R) < 0.5, (e_t, e_R)  # one outlier lands within 1 px of its epipolar line
    errors = P.repeated_pose_errors(k0, k1, K0, K1, T, est, rng=0)
    assert errors.n_failed == 0 and errors.e_pose.max() < 0.5
    few = P.repeated_pose_errors(k0[:4], k1[:4], K0, K1, T, est, rng=0)
    assert few.n_failed == 5 and np.all(few.e_pose == 90)
    d = est.describe()
    assert d["name"] == name and d["library_version"] != "unknown" and d["threshold_px"] == 1.0


def test_make_estimator_refusals(monkeypatch):
    with pytest.raises(ValueError, match="unknown estimator"):
        E.make_estimator("magic")
    with pytest.raises(ValueError, match="threshold"):
        E.make_estimator("opencv", threshold=0)
    monkeypatch.setitem(sys.modules, "poselib", None)  # as if not installed
    with pytest.raises(ImportError, match=r"\.\[estimators\]"):
        E.make_estimator("poselib")


@pytest.fixture(scope="module")
def md(tmp_path_factory):
    root = tmp_path_factory.mktemp("md_est")
    S.write_megadepth1500_layout(str(root), 5, H=H, W=W, seed=0)
    return root


def test_sift_baseline_per_estimator(md, tmp_path, capsys):
    """The SIFT baseline with each estimator; every results file records the estimator's settings."""
    results = {}
    for name in ("opencv", "poselib", "pycolmap"):
        if name != "opencv" and importlib.util.find_spec(name) is None:
            continue
        out = tmp_path / f"{name}.json"
        args = ["--bench", "megadepth1500", "--data-root", str(md), "--matcher", "sift", "--estimator", name]
        assert eval_cli.main([*args, "--out", str(out)]) == 0
        res = json.loads(out.read_text())
        est = res["estimator"]
        assert est["name"] == name and est["threshold_px"] > 0 and est["confidence"] == 0.99999
        assert res["config"]["estimator"] == name and res["n_pairs"] == 5
        results[name] = res["auc5"], res["auc10"], res["auc20"]
    print("SIFT on the 5-pair mini MegaDepth-1500 (auc5/10/20):", results)
    assert all(r[2] > 30 for r in results.values()), results
    args = ["--bench", "megadepth1500", "--data-root", str(md), "--matcher", "sift", "--ransac-thresh", "1.0"]
    assert eval_cli.main([*args, "--out", str(tmp_path / "t.json")]) == 0
    assert json.loads((tmp_path / "t.json").read_text())["estimator"]["threshold_px"] == 1.0


def test_hpatches_refuses_pose_estimators(tmp_path, capsys):
    args = ["--bench", "hpatches", "--data-root", str(tmp_path), "--matcher", "sift", "--estimator", "poselib"]
    assert eval_cli.main(args) == 2
    assert "hpatches uses OpenCV" in capsys.readouterr().err
