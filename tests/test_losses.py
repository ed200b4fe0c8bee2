"""Parity of spider_jax.train.losses and spider_jax.geometry.gt with the official PyTorch outputs
(tests/data/functions.npz), plus closed-form, gradient and edge-case checks. The fixture's maps are NCHW; ours
are NHWC."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spider_jax.data.synthetic import make_pair
from spider_jax.geometry import gt as G
from spider_jax.geometry.coords import to_pixel_coordinates
from spider_jax.train import losses as L

FIXTURE = pathlib.Path(__file__).parent / "data" / "functions.npz"
SCALES = (16, 8, 4, 2, 1)
RTOL = 1e-5
# Tests jit what they call: on a CPU, compiling one small graph is cheaper than eager op-by-op dispatch.
_infonce = jax.jit(L.infonce, static_argnames=("mode", "reduction"))


@pytest.fixture(scope="module")
def fx():
    with np.load(FIXTURE) as f:
        return {k: f[k] for k in f.files}


def _nhwc(a):
    """NCHW -> NHWC, dropping a singleton channel (certainty maps are [B, h, w] here)."""
    a = np.moveaxis(a, 1, -1)
    return a[..., 0] if a.shape[-1] == 1 else a


def _gt_inputs(fx):
    """``depth0, depth1, T0_c2w, T1_c2w, K0, K1`` of the fixture (which numbers its views 1 and 2)."""
    g = lambda k: fx[f"gt_warp/in/{k}"]  # noqa: E731
    K = g("K")[None]
    return g("depth1"), g("depth2"), g("cam2world1"), g("cam2world2"), K, K


# ---------------------------------------------------------------- descriptor losses


@pytest.mark.parametrize("mode", ["all", "proper", "dual"])
@pytest.mark.parametrize("masked", [True, False])
@pytest.mark.parametrize("reduction", ["mean", "none"])
def test_infonce_parity(fx, mode, masked, reduction):
    valid = fx["infonce/valid"] if masked else None
    out = _infonce(fx["infonce/desc1"], fx["infonce/desc2"], valid, mode=mode, reduction=reduction)
    out = np.asarray(out)
    ref = fx[f"infonce/{mode}/{reduction}/{'valid_mask' if masked else 'no_mask'}"]
    if reduction == "none":  # ours is [B, N] with zeros at invalid rows; the reference is loss[valid]
        out = out[valid] if masked else out.ravel()
    # The reference's exp / sum / log in float32 loses ~4e-6 absolute on its smallest (1e-3) losses.
    np.testing.assert_allclose(out, ref, rtol=RTOL, atol=1e-5)


def _matching_inputs(fx):
    g = lambda k: fx[f"matching_loss/inputs/{k}"]  # noqa: E731
    return g("desc1"), g("desc2"), g("corres1"), g("corres2"), g("valid_corres"), g("conf1"), g("conf2")


def test_matching_loss_parity(fx):
    d0, d1, c0, c1, valid, _, _ = _matching_inputs(fx)
    out = jax.jit(L.matching_loss)(d0, d1, c0, c1, valid)
    np.testing.assert_allclose(out, fx["matching_loss/MatchingLoss_proper_T0.05"], rtol=RTOL)


def test_conf_matching_loss_parity(fx):
    out = jax.jit(L.conf_matching_loss)(*_matching_inputs(fx))
    np.testing.assert_allclose(out, fx["matching_loss/ConfMatchingLoss_alpha10_mean"], rtol=RTOL)


def test_infonce_without_positives_is_zero_and_finite():
    rng = np.random.default_rng(0)
    d0, d1 = rng.normal(size=(2, 1, 8, 4)).astype(np.float32)
    valid = np.zeros((1, 8), bool)
    loss, grad = jax.jit(jax.value_and_grad(lambda a: L.infonce(a, d1, valid)))(d0)
    assert loss == 0 and np.all(np.isfinite(grad))


def test_negatives_act_as_distractors():
    """Adding a negative that resembles a positive's match must raise the loss; it returns none itself."""
    eye = np.eye(4, dtype=np.float32)[None]
    valid = np.array([[True, True, True, False]])
    clean = _infonce(eye, eye, valid)
    confusing = eye.copy()
    confusing[0, 3] = eye[0, 0]  # negative column 3 looks like row 0's true match
    assert _infonce(eye, confusing, valid) > clean


# ---------------------------------------------------------------- warp losses


@pytest.mark.parametrize("config_name", ["roma", "defaults"])
def test_gm_cls_loss_parity(fx, config_name):
    p = f"warp_loss/{config_name}/gm_cls_loss/"
    out = jax.jit(L.gm_cls_loss)(
        fx[p + "in/x2"], fx[p + "in/prob"], _nhwc(fx[p + "in/gm_cls"]), _nhwc(fx[p + "in/gm_certainty"])
    )
    for key, val in out.items():
        np.testing.assert_allclose(val, fx[p + "out/" + key], rtol=RTOL, err_msg=key)


@pytest.mark.parametrize("config_name", ["roma", "defaults"])
@pytest.mark.parametrize("scale", [8, 1])
def test_regression_loss_parity(fx, config_name, scale):
    cfg = {"roma": L.ROMA_CONFIG, "defaults": L.DEFAULTS_CONFIG}[config_name]
    p = f"warp_loss/{config_name}/regression_loss_s{scale}/"
    out = jax.jit(L.regression_loss, static_argnums=(4, 5, 6))(
        fx[p + "in/x2"],
        fx[p + "in/prob"],
        _nhwc(fx[p + "in/flow"]),
        _nhwc(fx[p + "in/certainty"]),
        scale,
        cfg.alpha,
        cfg.c,
    )
    for key, val in out.items():
        np.testing.assert_allclose(val, fx[p + "out/" + key], rtol=RTOL, err_msg=key)


@pytest.mark.parametrize("scale", SCALES)
def test_gt_warp_parity(fx, scale):
    """Float32 against the reference's float64: ~3e-7 normalized (1e-5 px here); identical masks."""
    H, W = fx["gt_warp/in/depth1"].shape[1:]
    x1, prob = G.get_gt_warp(*_gt_inputs(fx), H // scale, W // scale)
    np.testing.assert_allclose(np.asarray(x1, np.float64), fx[f"gt_warp/s{scale}/warp"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(prob, fx[f"gt_warp/s{scale}/prob"])


def _fixture_corresps(fx):
    corresps = {}
    for s in SCALES:
        p = f"robust_losses_forward/corresps/s{s}/"
        keys = [k for k in ("flow", "certainty", "gm_cls", "gm_certainty") if p + k in fx]
        corresps[s] = {k: _nhwc(fx[p + k]) for k in keys}
    return corresps


# One compiled function for the parity and portrait tests (same shapes, portrait1 given as an array).
_robust_losses = jax.jit(L.robust_losses)


def test_robust_losses_forward_parity(fx):
    total, details = _robust_losses(_fixture_corresps(fx), *_gt_inputs(fx), portrait1=np.array([False]))
    np.testing.assert_allclose(total, fx["robust_losses_forward/total"], rtol=RTOL)
    names = [k.rsplit("/", 1)[1] for k in fx if k.startswith("robust_losses_forward/details/")]
    assert sorted(details) == sorted(names)
    for name in names:
        ref = fx[f"robust_losses_forward/details/{name}"]
        np.testing.assert_allclose(details[name], ref, rtol=RTOL, err_msg=name)


def test_nearest_anchor_matches_bruteforce():
    res = 8
    x1 = np.random.default_rng(0).uniform(-1.2, 1.2, (1000, 2)).astype(np.float32)
    c = np.linspace(-1 + 1 / res, 1 - 1 / res, res)
    anchors = np.stack(np.meshgrid(c, c, indexing="ij")[::-1], -1).reshape(-1, 2)  # (x, y), row-major
    brute = np.argmin(np.linalg.norm(anchors[None] - x1[:, None], axis=-1), axis=1)
    np.testing.assert_array_equal(L.nearest_anchor(x1, res), brute)


def _random_corresps(rng, B=1, h16=2, w16=3, n_cls=64, noise=0.05, x1=None):
    corresps = {}
    for s in SCALES:
        h, w = h16 * 16 // s, w16 * 16 // s
        base = x1[s] if x1 is not None else rng.uniform(-1, 1, (B, h, w, 2))
        corresps[s] = {
            "flow": jnp.asarray(base + noise * rng.normal(size=(B, h, w, 2)), jnp.float32),
            "certainty": jnp.asarray(rng.normal(size=(B, h, w)), jnp.float32),
        }
    corresps[16]["gm_cls"] = jnp.asarray(rng.normal(size=(B, h16, w16, n_cls)), jnp.float32)
    corresps[16]["gm_certainty"] = jnp.asarray(rng.normal(size=(B, h16, w16)), jnp.float32)
    return corresps


def test_perfect_flow_gives_minimal_regression_and_finite_grad():
    rng = np.random.default_rng(0)
    x1 = jnp.asarray(rng.uniform(-1, 1, (2, 6, 8, 2)), jnp.float32)
    prob, cert = jnp.ones((2, 6, 8)), jnp.zeros((2, 6, 8))
    reg = lambda flow: L.regression_loss(x1, prob, flow, cert, 1)["delta_regression_loss_1"]  # noqa: E731
    loss, grad = jax.jit(jax.value_and_grad(reg))(x1)
    np.testing.assert_allclose(loss, (1e-4) ** 0.5, rtol=1e-5)  # the Charbonnier floor (c s)^alpha
    assert np.all(np.isfinite(grad)) and np.allclose(grad, 0)


def test_regression_loss_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    x1 = jnp.asarray(rng.uniform(-0.8, 0.8, (1, 12, 16, 2)), jnp.float32)
    prob = jnp.asarray(rng.random((1, 12, 16)) > 0.3, jnp.float32)
    cert = jnp.asarray(rng.normal(size=(1, 12, 16)), jnp.float32)
    flow = x1 + 0.05 * jnp.asarray(rng.normal(size=x1.shape), jnp.float32)

    def term(name):
        return jax.jit(lambda flow, cert: L.regression_loss(x1, prob, flow, cert, 4)[name])

    # One term per input, so the finite difference is not drowned by the other term's float32 rounding.
    for i, name in ((0, "delta_regression_loss_4"), (1, "delta_certainty_loss_4")):
        args = [flow, cert]
        grad = jax.jit(jax.grad(term(name), argnums=i))(*args)
        direction = jnp.asarray(rng.normal(size=args[i].shape), jnp.float32)
        h = 1e-2 if i else 1e-3
        plus, minus = list(args), list(args)
        plus[i], minus[i] = args[i] + h * direction, args[i] - h * direction
        fd = (term(name)(*plus) - term(name)(*minus)) / (2 * h)
        np.testing.assert_allclose(fd, jnp.sum(grad * direction), rtol=1e-2, err_msg=name)


# One compiled value-and-grad of the whole warp loss, shared by the two tests below (same shapes).
_warp_value_and_grad = jax.jit(jax.value_and_grad(L.warp_loss_from_gt, has_aux=True))


def test_warp_loss_is_differentiable_end_to_end():
    rng = np.random.default_rng(3)
    corresps = _random_corresps(rng, noise=0.0)
    # GT near the predicted flow, so that the local masks keep pixels at every scale.
    gt = {s: (v["flow"] + 0.01, jnp.ones(v["certainty"].shape)) for s, v in corresps.items()}
    (total, details), grads = _warp_value_and_grad(corresps, gt)
    assert np.isfinite(total)
    for s in SCALES:
        assert np.all(np.isfinite(grads[s]["flow"])) and np.any(grads[s]["flow"] != 0), s
    assert np.any(grads[16]["gm_cls"] != 0) and np.any(grads[16]["gm_certainty"] != 0)


def test_no_valid_pixel_gives_finite_loss():
    rng = np.random.default_rng(2)
    corresps = _random_corresps(rng)
    gt = {s: (jnp.zeros(v["flow"].shape), jnp.zeros(v["certainty"].shape)) for s, v in corresps.items()}
    (total, details), grads = _warp_value_and_grad(corresps, gt)
    assert np.isfinite(total)
    for s in SCALES:
        assert details[f"delta_regression_loss_{s}"] == 0
    assert details["gm_cls_loss_16"] == 0
    assert all(np.all(np.isfinite(g)) for g in jax.tree_util.tree_leaves(grads))


def test_portrait1_swaps_gt_xy(fx):
    """Swapping x/y of both the flow and the GT leaves every epe, hence every regression term, unchanged."""
    corresps = _fixture_corresps(fx)
    swapped = {s: {**v, "flow": v["flow"][..., ::-1]} for s, v in corresps.items()}
    _, ref = _robust_losses(corresps, *_gt_inputs(fx), portrait1=np.array([False]))
    _, out = _robust_losses(swapped, *_gt_inputs(fx), portrait1=np.array([True]))
    for s in SCALES:
        for name in (f"delta_regression_loss_{s}", f"delta_certainty_loss_{s}"):
            np.testing.assert_allclose(out[name], ref[name], rtol=1e-6, err_msg=name)


# ---------------------------------------------------------------- GT correspondences


@pytest.fixture(scope="module")
def pair():
    return make_pair(0, H=72, W=96)


def test_gt_correspondences_follow_the_gt_warp(pair):
    H, W = pair["depth0"].shape
    args = [pair[k] for k in ("depth0", "depth1", "cam2world0", "cam2world1", "K0", "K1")]
    c0, c1, valid = G.gt_correspondences(*args, rng=np.random.default_rng(0), n=1024, nneg=0.5)
    assert c0.shape == c1.shape == (1024, 2) and c0.dtype == np.int32 and valid.dtype == bool
    assert valid.sum() == 512 and np.all(valid[:512])
    x1, prob = G.get_gt_warp(*[a[None] for a in args], H, W)
    # GT warp is in centres-at-i+0.5 pixels; corres are OpenCV integer pixels (centre at i).
    x1_cv = np.asarray(to_pixel_coordinates(x1[0], H, W)) - 0.5
    p0, p1 = c0[valid], c1[valid]
    ok = np.asarray(prob[0])[p0[:, 1], p0[:, 0]] > 0
    assert ok.mean() > 0.9
    assert np.abs(x1_cv[p0[:, 1], p0[:, 0]] - p1)[ok].max() <= 0.5 + 1e-3
    # Negatives are non-reciprocal pixels: none of them is a positive of the same image.
    assert not set(map(tuple, c0[~valid])) & set(map(tuple, p0))
    again = G.gt_correspondences(*args, rng=np.random.default_rng(0), n=1024, nneg=0.5)
    np.testing.assert_array_equal(again[0], c0)


def test_gt_correspondences_fill_with_positives_when_negatives_run_out(pair):
    args = [pair[k] for k in ("depth0", "depth1", "cam2world0", "cam2world1", "K0", "K1")]
    c0, _, valid = G.gt_correspondences(*args, rng=np.random.default_rng(0), n=64, nneg=0.0)
    assert len(c0) == 64 and valid.all()
