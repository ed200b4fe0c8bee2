"""spider_jax.geometry.pose / homography: parity with the official functions (tests/data/functions.npz
``pose/*``, made with OpenCV 5.1.0) and closed-form cases on synthetic scenes."""

from __future__ import annotations

import pathlib

import cv2
import numpy as np
import pytest

from spider_jax.geometry import homography as Hg
from spider_jax.geometry import pose as P

FIXTURE = pathlib.Path(__file__).parent / "data" / "functions.npz"


@pytest.fixture(scope="module")
def fx():
    with np.load(FIXTURE) as f:
        return {k[len("pose/") :]: f[k] for k in f.files if k.startswith("pose/")}


def _rotation(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, np.float64) / np.linalg.norm(axis) * np.deg2rad(deg))[0]


def _w2c(R, t):
    """The 4x4 world-to-camera matrix of ``(R, t)``."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _synthetic_scene(n=300, seed=0):
    """Points in front of two cameras with a known world->cam pose each; returns exact pixel matches."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(4, 8, n)]
    K0 = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    K1 = np.array([[450.0, 0, 300], [0, 460, 250], [0, 0, 1]])
    R0, t0 = _rotation([0, 1, 0.2], 3), np.array([0.1, 0.0, 0.2])
    R1, t1 = _rotation([0.3, 1, 0], -8), np.array([-0.6, 0.1, 0.3])

    def project(K, R, t):
        x = (X @ R.T + t) @ K.T
        return x[:, :2] / x[:, 2:]

    R, t = P.relative_pose_c2w(P.rigid_inverse(_w2c(R0, t0)), P.rigid_inverse(_w2c(R1, t1)))
    return project(K0, R0, t0), project(K1, R1, t1), K0, K1, np.c_[R, t]


# ---------------------------------------------------------------- parity with functions.npz
def test_pose_auc_and_maps(fx):
    np.testing.assert_allclose(
        P.pose_auc(fx["pose_auc/errors"], fx["pose_auc/thresholds"]), fx["pose_auc/auc"], rtol=1e-12
    )
    maps = P.benchmark_maps(fx["pose_auc/errors"])
    for k in ("map_5", "map_10", "map_20"):
        assert maps[k] == pytest.approx(float(fx[f"benchmark_maps/{k}"]), abs=1e-12)


def test_relative_pose_and_errors(fx):
    # The official compute_relative_pose takes world->camera (R, t) of cameras 1 and 2 (ours 0 and 1).
    w2c = (_w2c(fx[f"relative/R{k}"], fx[f"relative/t{k}"]) for k in (1, 2))
    R, t = P.relative_pose_c2w(*(P.rigid_inverse(T) for T in w2c))
    np.testing.assert_allclose(R, fx["relative/R"], atol=1e-12)
    np.testing.assert_allclose(t, fx["relative/t"], atol=1e-12)
    T, R_est, t_est = fx["error/T_0to1"], fx["error/R_est"], fx["error/t_est"]
    e_t, e_R = P.compute_pose_error(T, R_est, t_est)
    assert e_t == pytest.approx(float(fx["error/e_t"]), abs=1e-9)
    assert e_R == pytest.approx(float(fx["error/e_R"]), abs=1e-9)
    assert P.angle_error_mat(R_est, T[:3, :3]) == pytest.approx(float(fx["error/angle_error_mat"]), abs=1e-9)
    assert P.angle_error_vec(t_est.ravel(), T[:3, 3]) == pytest.approx(float(fx["error/angle_error_vec"]), abs=1e-9)


def test_relative_pose_c2w_numpy_and_jax_batched():
    """One convention for the benchmarks (numpy, float64) and the GT warp (jax, batched, jitted)."""
    import jax
    import jax.numpy as jnp

    w2c = _w2c(_rotation([0, 1, 0.2], 3), [0.1, 0, 0.2]), _w2c(_rotation([0.3, 1, 0], -8), [-0.6, 0.1, 0.3])
    c2w = np.stack([P.rigid_inverse(T) for T in w2c])
    R, t = P.relative_pose_c2w(c2w[0], c2w[1])
    T_0to1 = np.linalg.inv(c2w[1]) @ c2w[0]
    np.testing.assert_allclose(R, T_0to1[:3, :3], atol=1e-12)
    np.testing.assert_allclose(t, T_0to1[:3, 3], atol=1e-12)
    Rj, tj = jax.jit(P.relative_pose_c2w)(jnp.asarray(c2w[None, :1], jnp.float32), jnp.asarray(c2w[None, 1:]))
    assert Rj.shape == (1, 1, 3, 3) and tj.shape == (1, 1, 3) and isinstance(Rj, jax.Array)
    np.testing.assert_allclose(Rj[0, 0], R, atol=1e-6)
    np.testing.assert_allclose(tj[0, 0], t, atol=1e-6)


def test_estimate_pose_matches_official(fx):
    g = lambda k: fx[f"estimate_pose/{k}"]  # noqa: E731
    K0, K1 = g("K0"), g("K1")
    assert 0.5 / (np.mean(np.abs(K0[:2, :2])) + np.mean(np.abs(K1[:2, :2]))) == pytest.approx(float(g("norm_thresh")))
    est = P.estimate_pose(g("kpts0"), g("kpts1"), K0, K1, norm_thresh=0.5)
    assert est.ok and est.n_opencv_errors == 0
    if P.OPENCV_VERSION.startswith("5.1."):  # the fixture's OpenCV: RANSAC's samples are identical
        np.testing.assert_allclose(est.R, g("R_est"), atol=1e-10)
        np.testing.assert_allclose(est.t, g("t_est"), atol=1e-10)
        np.testing.assert_array_equal(est.inliers, g("inliers"))
    e_t, e_R = P.compute_pose_error(np.c_[g("R_gt"), g("t_gt")], est.R, est.t)
    assert e_t == pytest.approx(float(g("e_t")), abs=1e-6) and e_R == pytest.approx(float(g("e_R")), abs=1e-6)


# ---------------------------------------------------------------- closed form
@pytest.mark.parametrize("method", ["ransac", "usac_magsac"])
def test_exact_matches_recover_pose(method):
    kpts0, kpts1, K0, K1, T = _synthetic_scene()
    est = P.estimate_pose(kpts0, kpts1, K0, K1, method=method)
    e_t, e_R = P.compute_pose_error(T, est.R, est.t)
    assert e_t < 1e-3 and e_R < 1e-3 and est.inliers.mean() > 0.95


def test_repeated_pose_errors_and_auc():
    kpts0, kpts1, K0, K1, T = _synthetic_scene(seed=1)
    res = P.repeated_pose_errors(kpts0, kpts1, K0, K1, T, n_repeats=5, rng=42)
    assert res.e_pose.shape == (5,) and res.n_failed == 0
    assert res.e_pose.max() < 1e-3
    np.testing.assert_allclose(P.pose_auc(res.e_pose, [5, 10, 20]), 1.0, atol=1e-4)
    again = P.repeated_pose_errors(kpts0, kpts1, K0, K1, T, n_repeats=5, rng=42)
    np.testing.assert_array_equal(res.e_pose, again.e_pose)


def test_pose_auc_closed_form():
    assert P.pose_auc(np.zeros(10), [5]) == [1.0]
    assert P.pose_auc(np.full(4, 90.0), [5, 10]) == [0.0, 0.0]
    # errors {0, 10}: the curve (0, 0) (0, .5) (10, 1) (20, 1) -> (7.5 + 10) / 20; at 5 it is cut at (5, .5)
    assert P.pose_auc(np.array([0.0, 10.0]), [20, 5]) == pytest.approx([17.5 / 20, 0.5])


def test_failures_score_90_degrees():
    kpts0, kpts1, K0, K1, T = _synthetic_scene()
    few = P.repeated_pose_errors(kpts0[:4], kpts1[:4], K0, K1, T, n_repeats=3, rng=0)
    np.testing.assert_array_equal(few.e_pose, 90.0)
    assert few.n_failed == 3 and few.n_opencv_errors == 0


def test_opencv_error_retry_then_failure(monkeypatch):
    kpts0, kpts1, K0, K1, T = _synthetic_scene()
    real = cv2.findEssentialMat
    calls = []

    def flaky(*args, **kw):  # the first call raises like OpenCV 5.1's solvePoly assertion
        calls.append(1)
        if len(calls) == 1:
            raise cv2.error("solvePoly: Assertion failed")
        return real(*args, **kw)

    monkeypatch.setattr(cv2, "findEssentialMat", flaky)
    est = P.estimate_pose(kpts0, kpts1, K0, K1)
    assert est.ok and est.n_opencv_errors == 1 and est.inliers.mean() > 0.95
    assert max(P.compute_pose_error(T, est.R, est.t)) < 1e-3
    calls.clear()
    assert not P.estimate_pose(kpts0, kpts1, K0, K1, opencv_retries=0).ok
    monkeypatch.setattr(cv2, "findEssentialMat", lambda *a, **k: (_ for _ in ()).throw(cv2.error("boom")))
    res = P.repeated_pose_errors(kpts0, kpts1, K0, K1, T, n_repeats=2, rng=0)
    assert res.n_failed == 2 and res.n_opencv_errors == 6
    np.testing.assert_array_equal(res.e_pose, 90.0)


def test_real_opencv_degenerate_input_is_a_failure():
    # Zero motion: every minimal sample is degenerate; OpenCV 5.x raises (solvePoly), 4.x returns junk.
    kpts0, _, K0, _, T = _synthetic_scene()
    est = P.estimate_pose(kpts0, kpts0.copy(), K0, K0)
    if P.OPENCV_VERSION.startswith("5."):
        assert not est.ok and est.n_opencv_errors == 3


# ---------------------------------------------------------------- homography
def test_homography_identity_and_exact():
    rng = np.random.default_rng(0)
    w, h = 640, 480
    assert Hg.corner_error(np.eye(3), np.eye(3), w, h) == 0.0
    assert Hg.corner_error(None, np.eye(3), w, h) == float("inf")
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    H = cv2.getPerspectiveTransform(src, src + rng.uniform(-60, 60, (4, 2)).astype(np.float32))
    kpts0 = rng.uniform(0, [w, h], (500, 2))
    kpts1 = Hg.warp_points(kpts0, H)
    H_est, inliers = Hg.estimate_homography(kpts0, kpts1)
    assert inliers.all() and Hg.corner_error(H_est, H, w, h) < 1e-4  # exact matches; OpenCV leaves ~2e-6 px
    assert Hg.mean_matching_accuracy(kpts0, kpts1, H) == {1: 1.0, 3: 1.0, 5: 1.0}


def test_homography_outliers_and_mma():
    rng = np.random.default_rng(1)
    kpts0 = rng.uniform(0, 500, (400, 2))
    H = np.array([[1.1, 0.05, 10], [-0.02, 0.95, -5], [1e-4, 0, 1]])
    kpts1 = Hg.warp_points(kpts0, H)
    kpts1[:100] += rng.uniform(50, 100, (100, 2))  # 25 % outliers
    for method in ("ransac", "usac_magsac"):
        H_est, inliers = Hg.estimate_homography(kpts0, kpts1, method=method)
        assert Hg.corner_error(H_est, H, 500, 500) < 1e-3 and inliers[100:].all() and not inliers[:100].any()
    shifted = Hg.warp_points(kpts0, H) + np.repeat([[0.5, 0], [2, 0], [4, 0], [10, 0]], 100, axis=0)
    assert Hg.mean_matching_accuracy(kpts0, shifted, H) == {1: 0.25, 3: 0.5, 5: 0.75}
    sym = Hg.reprojection_errors(kpts0, Hg.warp_points(kpts0, H), H, symmetric=True)
    assert sym.max() < 1e-9
    assert Hg.estimate_homography(kpts0[:3], kpts1[:3]) == (None, None)
    assert Hg.mean_matching_accuracy(np.zeros((0, 2)), np.zeros((0, 2)), H) == {1: 0.0, 3: 0.0, 5: 0.0}
