"""spider_jax.matching against the official post-processing: functions.npz (``match_single/*``, ``kde/*``,
``fast_nn/*``) and the micro model's symmetric outputs (micro.npz ``eval/sym/*`` -> ``eval/post/*``).
The fixtures' maps are NCHW; ours are NHWC."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spider_jax.api import SpiderMatcher
from spider_jax.matching.dense import kde, match_single, sample_threshold_balanced
from spider_jax.matching.reciprocal import extract_correspondences, fast_reciprocal_nns, grid_seeds
from spider_jax.parity import BOTH_ORDERS_FIXTURE_NAMES

DATA = pathlib.Path(__file__).parent / "data"


def _load(name, prefixes):
    with np.load(DATA / name) as f:
        return {k: f[k] for k in f.files if k.startswith(prefixes)}


@pytest.fixture(scope="module")
def fx():
    return _load("functions.npz", ("match_single/", "kde/", "fast_nn/"))


@pytest.fixture(scope="module")
def micro():
    return _load("micro.npz", ("eval/sym/", "eval/post/"))


def _nhwc(a):
    """NCHW -> NHWC, dropping a singleton channel (certainty maps are [B, h, w] here)."""
    a = np.moveaxis(a, 1, -1)
    return a[..., 0] if a.shape[-1] == 1 else a


def _micro_match(micro, field, inverse):
    """``match_single`` of the fixture's symmetric warp ``field`` (``'warp_0to1'`` or ``'warp_1to0'``)."""
    g = lambda k: _nhwc(micro[f"eval/sym/{BOTH_ORDERS_FIXTURE_NAMES[field]}/{k}"])  # noqa: E731
    return match_single(g("s1/flow"), g("s1/certainty"), g("s16/certainty"), inverse=inverse)


def _micro_res(micro, field):
    """``(desc, desc_conf)`` of batch item 0 of the fixture's symmetric descriptor result ``field``."""
    name = BOTH_ORDERS_FIXTURE_NAMES[field]
    return micro[f"eval/sym/{name}/desc"][0], micro[f"eval/sym/{name}/desc_conf"][0]


# ---------------------------------------------------------------- match_single
@pytest.mark.parametrize("inverse", [0, 1])
def test_match_single_functions(fx, inverse):
    warp, cert = match_single(
        _nhwc(fx["match_single/in/flow"]),
        _nhwc(fx["match_single/in/certainty"]),
        _nhwc(fx["match_single/s16_3x4/in/certainty_s16"]),
        inverse=bool(inverse),
    )
    ref = f"match_single/s16_3x4/inverse{inverse}/"
    np.testing.assert_allclose(warp[0], fx[ref + "warp"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cert[0], fx[ref + "certainty"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "name, field, inverse", [("match12", "warp_0to1", False), ("match21_inverse", "warp_1to0", True)]
)
def test_match_single_micro(micro, name, field, inverse):
    warp, cert = _micro_match(micro, field, inverse)
    assert warp.shape == (1, 48, 64, 4) and cert.shape == (1, 48, 64)
    np.testing.assert_allclose(warp[0], micro[f"eval/post/{name}/warp"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cert[0], micro[f"eval/post/{name}/certainty"], rtol=1e-5, atol=1e-6)


def test_match_single_out_of_range_and_grid():
    flow = jnp.array([[[[0.0, 0.0], [1.5, 0.0]], [[0.0, -1.2], [0.5, 0.5]]]])  # [1, 2, 2, 2]
    warp, cert = match_single(flow, jnp.zeros((1, 2, 2)), jnp.ones((1, 1, 1)))
    np.testing.assert_allclose(cert[0], [[0.5, 0.0], [0.0, 0.5]])
    np.testing.assert_allclose(warp[0, ..., :2], [[[-0.5, -0.5], [0.5, -0.5]], [[-0.5, 0.5], [0.5, 0.5]]])
    np.testing.assert_allclose(warp[0, 0, 1, 2:], [1.0, 0.0])  # clamped
    _, cert_neg = match_single(flow, jnp.zeros((1, 2, 2)), -2 * jnp.ones((1, 1, 1)))
    np.testing.assert_allclose(cert_neg[0, 0, 0], jax.nn.sigmoid(1.0), rtol=1e-6)  # 0 - 0.5 * (-2)


# ---------------------------------------------------------------- kde and sampling
def test_kde_matches_official_fp32(fx):
    # Both sides expand d2 = |a|^2 + |b|^2 - 2 a.b in float32 (torch's cdist beyond 25 points), so each
    # squared distance carries ~3 ulps of its terms (<= 2 max|x|^2), and exp(-d2 / (2 std^2)) turns that
    # into a relative error of d2_err / (2 std^2) (self-terms of 0.99998 instead of 1). rtol: both sides'
    # bound (2.3e-4 here). Measured: 1e-5 to 2.4e-5, depending on the matmul's blocking (2e-5 failed once).
    x, std = fx["kde/in"], 0.1
    d2_err = 3 * np.finfo(np.float32).eps * 2 * float(np.max(np.sum(x.astype(np.float64) ** 2, -1)))
    np.testing.assert_allclose(kde(x, std=std), fx["kde/utils_std0.1"], rtol=2 * d2_err / (2 * std**2))
    np.testing.assert_allclose(kde(fx["kde/in"], std=0.1, chunk=7), kde(fx["kde/in"], std=0.1), rtol=1e-6)


def test_kde_closed_form():
    x = jnp.array([[0.0, 0, 0, 0], [0.1, 0, 0, 0], [5, 5, 5, 5]])
    e = np.exp(-0.5)
    np.testing.assert_allclose(kde(x, std=0.1), [1 + e, 1 + e, 1], rtol=1e-5)


def test_sample_threshold_balanced(micro):
    warp_0to1, cert_0to1 = _micro_match(micro, "warp_0to1", False)
    warp_1to0, cert_1to0 = _micro_match(micro, "warp_1to0", True)
    args = (warp_0to1[0], cert_0to1[0], warp_1to0[0], cert_1to0[0])
    # 2935 of the 6144 pixels have a positive certainty (eval-mode flows often leave the image), so up
    # to 4 num = 2800 candidates are drawn from positive weights only, as torch requires.
    matches, cert = sample_threshold_balanced(jax.random.key(0), *args, num=700)
    assert matches.shape == (700, 4) and cert.shape == (700,)
    pool = np.concatenate([np.asarray(warp_0to1[0]).reshape(-1, 4), np.asarray(warp_1to0[0]).reshape(-1, 4)])
    pool_cert = np.concatenate([np.asarray(cert_0to1[0]).ravel(), np.asarray(cert_1to0[0]).ravel()])
    assert (pool_cert > 0).sum() == 2935
    pool_cert = np.where(pool_cert > 0.05, 1.0, pool_cert)
    rows = {tuple(r): i for i, r in enumerate(pool)}
    idx = np.array([rows[tuple(r)] for r in np.asarray(matches)])
    assert len(np.unique(idx)) == 700  # without replacement
    np.testing.assert_array_equal(np.asarray(cert), pool_cert[idx])  # thresholded certainty is returned
    assert (pool_cert[idx] > 0).all()
    again, _ = sample_threshold_balanced(jax.random.key(0), *args, num=700)
    other, _ = sample_threshold_balanced(jax.random.key(1), *args, num=700)
    np.testing.assert_array_equal(matches, again)
    assert not np.array_equal(np.asarray(matches), np.asarray(other))
    kpts0, kpts1 = SpiderMatcher.to_pixel_coordinates(matches, 48, 64, 48, 64)
    assert (kpts0 >= 0).all() and (kpts0[:, 0] <= 64).all() and (kpts1[:, 1] <= 48).all()


def test_sampling_avoids_isolated_and_zero_weight():
    rng = np.random.default_rng(0)
    cluster = rng.normal(0, 0.01, (2000, 4))
    isolated = rng.uniform(-1, 1, (200, 4)) + 3  # far from everything: density < 10 -> weight 1e-7
    warp = jnp.asarray(np.concatenate([cluster, isolated]).astype(np.float32))
    cert = jnp.ones(len(warp)).at[:100].set(0.0)
    matches, _ = sample_threshold_balanced(jax.random.key(3), warp, cert, warp[:0], cert[:0], num=500)
    m = np.asarray(matches)
    assert (np.abs(m).max(1) < 1).all()  # none of the isolated ones
    assert not np.isin(m, np.asarray(warp[:100])).all(axis=1).any()  # nor the zero-certainty ones


# ---------------------------------------------------------------- reciprocal NN
@pytest.mark.parametrize("case, S", [("dot_sub2", 2), ("dot_sub4", 4), ("dot_sub8", 8), ("dot_sub4_block37", 4)])
def test_fast_nn_functions(fx, case, S):
    xy1, xy2 = fast_reciprocal_nns(fx["fast_nn/pts1"], fx["fast_nn/pts2"], subsample=S)
    np.testing.assert_array_equal(xy1, fx[f"fast_nn/{case}/xy1"])
    np.testing.assert_array_equal(xy2, fx[f"fast_nn/{case}/xy2"])
    if f"fast_nn/{case}/idx1" in fx:
        idx1, idx2 = fast_reciprocal_nns(fx["fast_nn/pts1"], fx["fast_nn/pts2"], subsample=S, ret_xy=False)
        np.testing.assert_array_equal(idx1, fx[f"fast_nn/{case}/idx1"])
        np.testing.assert_array_equal(idx2, fx[f"fast_nn/{case}/idx2"])


def test_fast_nn_l2_matches_kdtree(fx):
    xy1, xy2 = fast_reciprocal_nns(fx["fast_nn/pts1"], fx["fast_nn/pts2"], subsample=4, dist="l2")
    np.testing.assert_array_equal(xy1, fx["fast_nn/kdtree_l2_sub4/xy1"])
    np.testing.assert_array_equal(xy2, fx["fast_nn/kdtree_l2_sub4/xy2"])


@pytest.mark.parametrize("S", [8, 4])
def test_fast_nn_micro_order_0to1(micro, S):
    # The fixture's pair is image 0 against image 1, both from the order (0, 1); its xy1 / xy2 are ours 0 / 1.
    xy0, xy1 = fast_reciprocal_nns(_micro_res(micro, "desc0_0to1")[0], _micro_res(micro, "desc1_0to1")[0], subsample=S)
    np.testing.assert_array_equal(xy0, micro[f"eval/post/fast_reciprocal_NNs_sub{S}/xy1"])
    np.testing.assert_array_equal(xy1, micro[f"eval/post/fast_reciprocal_NNs_sub{S}/xy2"])


@pytest.mark.parametrize("S", [8, 16])
def test_extract_correspondences_micro(micro, S):
    fields = ("desc0_0to1", "desc1_0to1", "desc0_1to0", "desc1_1to0")
    desc, conf = zip(*(_micro_res(micro, k) for k in fields))
    xy0, xy1, conf = extract_correspondences(*desc, *conf, subsample=S)
    ref = f"eval/post/extract_correspondences_sub{S}/"
    np.testing.assert_array_equal(xy0, micro[ref + "xy1"])
    np.testing.assert_array_equal(xy1, micro[ref + "xy2"])
    np.testing.assert_allclose(conf, micro[ref + "conf"], rtol=1e-6)
    assert conf.dtype == np.float32


def test_fast_nn_returns_mutual_nearest_neighbours():
    rng = np.random.default_rng(0)
    d0 = rng.standard_normal((20, 30, 8)).astype(np.float32)
    d1 = rng.standard_normal((25, 17, 8)).astype(np.float32)
    idx0, idx1 = fast_reciprocal_nns(d0, d1, subsample=3, ret_xy=False)
    sim = d0.reshape(-1, 8) @ d1.reshape(-1, 8).T
    assert len(idx0) > 0
    np.testing.assert_array_equal(sim[idx0].argmax(1), idx1)
    np.testing.assert_array_equal(sim[:, idx1].argmax(0), idx0)
    keys = idx0 * sim.shape[1] + idx1
    assert (np.diff(keys) > 0).all()  # unique, sorted by idx0 then idx1
    np.testing.assert_array_equal(grid_seeds(5, 7, 4), [2 * 7 + 2, 2 * 7 + 6])
