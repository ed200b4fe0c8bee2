"""spider_jax.api (SpiderMatcher) and spider_jax.matching.ensemble: shapes, conventions, inputs, parity of
the whole matching chain with the official post-processing, batching; the demo's drawings.

The matcher is the micro fixture-rule model at a 64-pixel coarse size (96x128 inputs -> 48x64, the
fixture's size) so that every test shares two compiled passes (low, high)."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx
from PIL import Image

from spider_jax.api import Matches, SpiderMatcher
from spider_jax.data.synthetic import make_pair
from spider_jax.fixtures import fixture_matcher
from spider_jax.geometry.coords import normalized_grid
from spider_jax.matching import ensemble as E

from .conftest import DATA

pytestmark = pytest.mark.compat  # the API tests are part of the compatibility subset (.ci/compat)


@pytest.fixture(scope="module")
def matcher(micro_meta):
    return fixture_matcher(micro_meta, coarse_size=64, fine_size=128)


@pytest.fixture(scope="module")
def pair():
    return make_pair(0, H=96, W=128)


@pytest.fixture(scope="module")
def low(matcher, pair):
    return matcher.match(pair["image0"], pair["image1"], pair["K0"], pair["K1"])


@pytest.fixture(scope="module")
def high(matcher, pair):
    return matcher.match(pair["image0"], pair["image1"], pair["K0"], pair["K1"], res="high")


def test_dense_shapes_and_conventions(low, pair):
    assert low.shape0 == (96, 128) and low.warp_shape0 == (48, 64) and low.desc_shape1 == (48, 64)
    assert low.warp_0to1.shape == (48, 64, 4) and low.certainty_1to0.shape == (48, 64)
    assert low.desc0.shape == (2, 48, 64, 24) and low.desc_conf1.shape == (2, 48, 64)
    grid = np.asarray(normalized_grid(48, 64))
    np.testing.assert_allclose(low.warp_0to1[..., :2], grid, atol=1e-6)  # 0->1: image-0 grid first
    np.testing.assert_allclose(low.warp_1to0[..., 2:], grid, atol=1e-6)  # 1->0: image 0 first too, grid of 1 last
    for c in (low.certainty_0to1, low.certainty_1to0):
        assert 0 <= float(c.min()) and float(c.max()) <= 1
    assert np.abs(np.asarray(low.warp_0to1)).max() <= 1
    K = pair["K0"].copy()
    K[0] *= 0.5
    K[1, 1:] *= 0.5  # per axis: fx, cx by 64/128; fy, cy by 48/96
    np.testing.assert_allclose(low.K0, K)


def test_matches_official_post_processing(matcher, micro_meta):
    """uint8 fixture images -> our whole chain -> the official post/* arrays (official BatchNorm mode)."""
    with np.load(DATA / "micro.npz") as f:
        ref = {k: f[k] for k in f.files if k.startswith(("input/", "official/post/"))}
    r = matcher.match(ref["input/img1_uint8"], ref["input/img2_uint8"])  # 48x64 stays 48x64 at size 64
    p = "official/post/"
    np.testing.assert_allclose(r.warp_0to1, ref[p + "match12/warp"], atol=1e-5)
    np.testing.assert_allclose(r.certainty_1to0, ref[p + "match21_inverse/certainty"], atol=1e-3)
    xy0, xy1, conf = matcher.descriptor_matches(r, subsample=8)
    np.testing.assert_array_equal(xy0, ref[p + "extract_correspondences_sub8/xy1"])
    np.testing.assert_array_equal(xy1, ref[p + "extract_correspondences_sub8/xy2"])
    np.testing.assert_allclose(conf, ref[p + "extract_correspondences_sub8/conf"], rtol=1e-4)


def test_inputs_path_and_grayscale(matcher, pair, low, tmp_path):
    path = tmp_path / "a.png"
    Image.fromarray(pair["image0"]).save(path)
    from_path = matcher.match(path, pair["image1"], pair["K0"], pair["K1"])
    np.testing.assert_array_equal(from_path.warp_0to1, low.warp_0to1)
    gray = pair["image0"].mean(-1).astype(np.uint8)
    r_gray = matcher.match(gray, pair["image1"])
    r_rgb = matcher.match(np.repeat(gray[..., None], 3, -1), pair["image1"])
    np.testing.assert_array_equal(r_gray.certainty_0to1, r_rgb.certainty_0to1)
    assert r_gray.K0 is None
    with pytest.raises(ValueError, match="res must be"):
        matcher.match(gray, gray, res="medium")


def test_from_pretrained_and_from_config(matcher, pair, low, tmp_path):
    from spider_jax import checkpoint

    checkpoint.save(tmp_path / "ckpt", matcher.model, matcher.model.cfg)
    loaded = SpiderMatcher.from_pretrained(tmp_path / "ckpt", bn_mode="eval")
    # Same parameters (matching with them would compile again: restored arrays are committed to a device).
    jax.tree.map(np.testing.assert_array_equal, nnx.state(loaded.model), nnx.state(matcher.model))
    assert loaded.bn_mode == "eval" and loaded.model.cnn1.bns[0].mode == "eval"
    random = SpiderMatcher.from_config(matcher.model.cfg, seed=1, coarse_size=64)
    assert not np.allclose(random.match(pair["image0"], pair["image1"]).warp_0to1, low.warp_0to1)


@pytest.mark.slow  # compiles the batch-2 pass
def test_batch_equals_single(matcher, pair, low):
    """Official-mode BatchNorm statistics are per pair, so a pair's result does not depend on its batch."""
    other = make_pair(1, H=96, W=128)
    both = matcher.match_batch([pair["image0"], other["image0"]], [pair["image1"], other["image1"]])
    np.testing.assert_allclose(both[0].warp_0to1, low.warp_0to1, atol=1e-5)
    np.testing.assert_allclose(both[0].desc1, low.desc1, atol=1e-5)
    assert not np.allclose(both[1].warp_0to1, low.warp_0to1)


def test_sample_and_coordinates(matcher, low):
    m, c = matcher.sample(low, jax.random.key(0), num=300)
    assert m.shape == (300, 4) and c.shape == (300,)
    np.testing.assert_array_equal(m, matcher.sample(low, jax.random.key(0), num=300)[0])
    k0, k1 = matcher.to_pixel_coordinates(m, 48, 64, 48, 64)
    assert (k0 >= 0).all() and (k0[:, 0] <= 64).all() and (k1[:, 1] <= 48).all()
    np.testing.assert_allclose(matcher.to_normalized_coordinates(k0, k1, 48, 64, 48, 64), m, atol=1e-6)
    np.testing.assert_allclose(
        matcher.to_pixel_coordinates(np.array([[-1, -1, 1, 1.0]]), 48, 64, 48, 64)[1], [[64, 48]]
    )


def test_match_keypoints_concat_and_balanced(matcher, low):
    m = matcher.match_keypoints(low, jax.random.key(0), num=400)
    n_fm = len(matcher.descriptor_matches(low)[0])
    assert len(m) == n_fm + 400 and (m.source[:n_fm] == E.FM).all() and (m.source[n_fm:] == E.WARP).all()
    np.testing.assert_allclose(m.kpts0, m.kpts0_res * 2)  # original 128x96 vs warp 64x48
    assert m.kpts1[:, 0].max() <= 128 and m.kpts1[:, 1].max() <= 96
    b = matcher.match_keypoints(low, jax.random.key(0), num=400, ensemble="balanced", fm_min_conf=0.0)
    assert (b.source == E.FM).sum() == (b.source == E.WARP).sum() == min(n_fm, 400)


def test_high_resolution(matcher, high, pair):
    assert high.warp_shape0 == (96, 128) and high.desc_shape0 == (48, 64) and high.res == "high"
    np.testing.assert_allclose(high.K0, pair["K0"])  # 96x128 at fine size 128: scale 1
    m = matcher.match_keypoints(high, jax.random.key(1), num=200)
    assert high.n_crop_pairs > 0  # crop pairs of 48x64 windows of the 96x128 images
    fine0, fine1, fine_conf = high.fine_desc_matches
    np.testing.assert_allclose(m.kpts0_res[: len(fine0)], fine0)  # the crop matches come first
    assert (fine0 >= 0).all() and (fine0 < [128, 96]).all() and (fine1 < [128, 96]).all()
    assert (fine_conf > 0).all()
    xy0 = matcher.descriptor_matches(high)[0]  # seed stride 8 at high resolution
    scaled = matcher.match_keypoints(high, jax.random.key(1), num=200, subsample=8)  # the official fallback
    np.testing.assert_allclose(scaled.kpts0_res[: len(xy0)], xy0 * 2)  # 512-pass indices scaled to the fine image


def test_crop_pairs_recomputed_by_hand(matcher, high, pair):
    """The first crop pair's matches = descriptor heads on the two windows + one reciprocal-NN pass (seeds
    in image 1's window) + the windows' offsets; conf = min of the two confidences."""
    from spider_jax.matching.crops import cut, select_crop_pairs
    from spider_jax.matching.reciprocal import fast_reciprocal_nns

    big0, big1 = matcher._prepare(pair["image0"], pair["image1"], None, None, "high")["arrays"][2:]
    xy0, xy1, _ = matcher.descriptor_matches(high, subsample=8)
    c0, c1 = select_crop_pairs((96, 128), (96, 128), xy0 * 2, xy1 * 2, maxdim=64)
    assert len(c0) == high.n_crop_pairs and (c0[:, 2] - c0[:, 0] == 64).all() and (c0[:, 3] - c0[:, 1] == 48).all()
    r0, r1 = matcher.model.descriptors(cut(big0, c0[0])[None], cut(big1, c1[0])[None])
    x1, x0 = fast_reciprocal_nns(np.asarray(r1["desc"][0]), np.asarray(r0["desc"][0]), subsample=8)
    n = len(x0)
    fine0, fine1, conf = high.fine_desc_matches
    np.testing.assert_array_equal(fine0[:n], x0 + c0[0][:2])
    np.testing.assert_array_equal(fine1[:n], x1 + c1[0][:2])
    q0, q1 = np.asarray(r0["desc_conf"][0]), np.asarray(r1["desc_conf"][0])
    q = np.minimum(q1[x1[:, 1], x1[:, 0]], q0[x0[:, 1], x0[:, 0]])
    np.testing.assert_allclose(conf[:n], q, rtol=1e-5)


def test_no_crops_option_uses_scaled_matches(micro_meta, pair):
    m = fixture_matcher(micro_meta, coarse_size=64, fine_size=128, crops=False)
    r = m.match(pair["image0"], pair["image1"], res="high")
    assert r.fine_desc_matches is None and r.n_crop_pairs == 0


def test_ensemble_functions():
    fm = (np.array([[1, 2], [3, 4], [5, 6]]), np.array([[0, 0], [1, 1], [2, 2]]), np.array([0.5, 3.0, 2.0]))
    warp = (np.full((4, 2), 10.5), np.full((4, 2), 20.5), np.array([1.0, 1.0, 0.01, 1.0]))
    c = E.concat(fm, warp, fm_offset=0.5)
    assert c.kpts0.dtype == np.float32 and list(c.source) == [0, 0, 0, 1, 1, 1, 1]
    np.testing.assert_allclose(c.kpts0[0], [1.5, 2.5])
    b = E.balanced(fm, warp)  # FM conf >= 1 keeps 2 (order kept), warp >= 0.5 keeps 3 -> 2 of each
    np.testing.assert_allclose(b.kpts0[:2], [[3, 4], [5, 6]])
    assert list(b.source) == [0, 0, 1, 1] and (b.conf[2:] == 1).all()
    alone = E.balanced(fm, warp, fm_min_conf=10.0)  # no FM survives: the warp head alone
    assert list(alone.source) == [1, 1, 1]


def test_demo_drawings(matcher, low, pair):
    from spider_jax import demo
    from spider_jax.cli import match as match_cli

    m = matcher.match_keypoints(low, jax.random.key(0), num=100)
    canvas = demo.draw_matches(pair["image0"], pair["image1"], m, max_draw=50)
    assert canvas.shape == (96, 256, 3) and canvas.dtype == np.uint8
    assert (canvas != demo.side_by_side(pair["image0"], pair["image1"])).any()
    assert demo.draw_warp(pair["image0"], pair["image1"], low).shape == (48, 128, 3)
    assert match_cli.main(["--synthetic"]) == 2  # refuses random weights unless asked


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--out", "{a}"], "--out {a} is an input image; refusing to overwrite it"),
        (["--warp-out", "{b}"], "--warp-out {b} is an input image"),
        (["--out", "{tmp}"], "--out {tmp} is a folder"),
        (["--out", "{tmp}/m.png", "--warp-out", "{tmp}/m.png"], "--warp-out and --out are the same file"),
        (["--out", "{tmp}/m.txt"], "no image format"),
    ],
    ids=["out_is_input", "warp_out_is_input", "folder", "same_file", "no_format"],
)
def test_demo_refuses_outputs_over_its_inputs(tmp_path, capsys, flags, message):
    """``--out`` onto an input picture (``--out A.jpg``) is refused before the model is built."""
    from spider_jax.cli import match as match_cli

    names = {"a": str(tmp_path / "a.png"), "b": str(tmp_path / "b.png"), "tmp": str(tmp_path)}
    for key in ("a", "b"):
        Image.fromarray(np.full((32, 48, 3), 7 if key == "a" else 9, np.uint8)).save(names[key])
    before = {key: Path(names[key]).read_bytes() for key in ("a", "b")}
    argv = [names["a"], names["b"], "--random-weights", "--config", str(DATA / "micro.json")]
    argv += [f.format(**names) for f in flags]
    assert match_cli.main(argv) == 2
    assert message.format(**names) in capsys.readouterr().err
    assert {key: Path(names[key]).read_bytes() for key in ("a", "b")} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png"]


def test_demo_draws_a_spread_subset_and_writes_every_match(tmp_path, capsys):
    from spider_jax import demo
    from spider_jax.cli import match as match_cli

    rng = np.random.default_rng(0)
    n = 2000
    kpts0 = np.c_[rng.uniform(0, 128, n), rng.uniform(0, 96, n)].astype(np.float32)
    kpts0[: n // 2] *= 0.1  # half the matches in one corner
    conf, source = rng.random(n).astype(np.float32), (np.arange(n) % 2).astype(np.int8)
    m = Matches(kpts0, kpts0, kpts0, kpts0, conf, source, None, None)
    pick = demo.spread_subset(m.kpts0, demo.confidence_percentile(m), 100, (96, 128))
    assert len(set(pick.tolist())) == 100 and (pick < n // 2).mean() < 0.1  # not drawn from the cluster
    for colour_by in ("conf", "head"):
        assert demo.draw_matches(np.zeros((96, 128, 3), np.uint8), np.zeros((96, 128, 3), np.uint8), m, 100,
                                 colour_by=colour_by).shape == (96, 256, 3)  # fmt: skip
    out = tmp_path / "m.png"
    args = ["--synthetic", "--random-weights", "--config", str(DATA / "micro.json"), "--out", str(out)]
    assert match_cli.main([*args, "--max-draw", "50"]) == 0
    printed = capsys.readouterr().out
    saved = np.load(tmp_path / "m_matches.npz")
    assert str(tmp_path / "m_matches.npz") in printed and "drew 50" in printed
    assert len(saved["kpts0"]) == len(saved["conf"]) > 50 and out.is_file()
