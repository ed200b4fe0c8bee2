"""Calibration encodes each image once: the per-image cache of the 512 pass
(:class:`spider_jax.inference.ImageCache`) and the pair schedule of :mod:`spider_jax.sfm.matching`.

The micro fixture model at a 64-pixel coarse size (96x128 views -> 48x64). Tolerances come from the float32
noise of the pass itself: the same pairs run as one batch and one pair at a time (another XLA program, other
summation orders) differ by that much, and the cached pass must stay within a few times it.
"""

from __future__ import annotations

import collections
import dataclasses

import jax
import numpy as np
import pytest
from PIL import Image

from spider_jax.data.synthetic import make_pair
from spider_jax.fixtures import fixture_matcher
from spider_jax.inference import ImageCache
from spider_jax.matchers import SpiderPairMatcher
from spider_jax.sfm.cache import MatchCache
from spider_jax.sfm.images import ImageInfo
from spider_jax.sfm.matching import PairJob, match_pairs_to_cache, schedule_pairs
from spider_jax.sfm.pairs import exhaustive_pairs, sequential_pairs

pytestmark = pytest.mark.xla_level0  # comparisons of programs built alike, noise measured here (tests/conftest.py)

KEYS = ("warp_0to1", "certainty_0to1", "warp_1to0", "certainty_1to0", "desc0", "desc1", "desc_conf0", "desc_conf1")
NOISE_FACTOR = 4  # the cached pass may differ from the batched one by this many times the batch-vs-single noise


@pytest.fixture(scope="module")
def views():
    """Four views: three 96x128 and one 128x96 (a pair of two sizes takes the model's other branch)."""
    out = [make_pair(k, H=96, W=128)["image0"] for k in range(3)]
    return out + [np.ascontiguousarray(make_pair(3, H=96, W=128)["image1"].transpose(1, 0, 2))]


PAIRS = [(0, 1), (1, 2), (0, 2), (0, 3)]  # three same-size pairs (one batch) and one of two sizes


@pytest.fixture(scope="module", params=["official", "eval"])
def runs(request, micro_meta, views):
    """Per BatchNorm mode: the batched pass, the pair-by-pair pass (its noise) and the cached pass."""
    m = fixture_matcher(micro_meta, coarse_size=64, fine_size=128, bn_mode=request.param)
    pairs = PAIRS if request.param == "official" else PAIRS[:3]  # (the two-size branch once: compiles are slow)
    a0, a1 = [views[i] for i, _ in pairs], [views[j] for _, j in pairs]
    cache = ImageCache()
    return {
        "mode": request.param,
        "matcher": m,
        "batched": m.match_batch(a0, a1),
        "single": [m.match(x, y) for x, y in zip(a0, a1)],
        "cached": m.match_batch(a0, a1, cache=cache),
        "cache": cache,
        "pairs": pairs,
        "level0": jax.config.read("jax_disable_most_optimizations"),  # the module's mark reached its fixtures
    }


def _max_diff(rs, qs, key, rel: bool):
    d = [np.abs(np.asarray(getattr(r, key)) - np.asarray(getattr(q, key))) for r, q in zip(rs, qs)]
    if rel:  # descriptor confidences are unbounded (exp): compare relatively
        d = [x / np.maximum(np.abs(np.asarray(getattr(r, key))), 1.0) for x, r in zip(d, rs)]
    return max(float(x.max()) for x in d)


def test_per_image_keys_follow_the_batchnorm_mode(runs):
    assert runs["level0"] and jax.config.read("jax_disable_most_optimizations")  # pytestmark (tests/conftest.py)
    keys = runs["matcher"].model.per_image_keys()
    # 'official' BatchNorm pools a same-size pair's statistics in the VGG trunks: only the ViT is per image
    assert keys == (("enc",) if runs["mode"] == "official" else ("enc", "vgg_warp", "warp_proj", "vgg_desc"))


def test_cached_pass_equals_pair_by_pair(runs):
    batched, single, cached = runs["batched"], runs["single"], runs["cached"]
    for key in KEYS:
        rel = key.startswith("desc_conf")
        noise = _max_diff(batched, single, key, rel)
        scale = max(float(np.abs(np.asarray(getattr(r, key))).max()) for r in batched)
        tol = max(NOISE_FACTOR * noise, 16 * np.finfo(np.float32).eps * (1.0 if rel else scale))
        diff = _max_diff(batched, cached, key, rel)
        assert diff <= tol, f"{runs['mode']} {key}: cached pass differs by {diff:.3g} > {tol:.3g} (noise {noise:.3g})"
    # four images in four pairs (three in three): each encoded once, the other image slots served by the cache
    n = len(runs["pairs"])
    assert (runs["cache"].encodes, runs["cache"].hits) == (n, n)


def test_cache_is_bounded_evicts_and_stays_equal(runs, views):
    m, batched, single = runs["matcher"], runs["batched"], runs["single"]
    entry = ImageCache.entry_bytes(m.model, (48, 64))
    assert entry == sum(x.nbytes for x in jax.tree.leaves(runs["cache"].get(m.model, np.zeros((48, 64, 3)))))
    cache = ImageCache(max_bytes=2 * entry)
    assert cache.capacity(m.model, (48, 64)) == 2
    pairs = runs["pairs"]
    out = m.match_batch([views[i] for i, _ in pairs], [views[j] for _, j in pairs], cache=cache)
    assert len(cache) == 2 and cache.nbytes <= 2 * entry
    # an LRU of two along images 0 1 0 | 1 2 2 (the batch's first images, then its second), then 0 3
    assert (cache.encodes, cache.hits) == ((5, 3) if len(pairs) == 4 else (3, 3))
    for key in KEYS:
        rel = key.startswith("desc_conf")
        noise = _max_diff(batched, single, key, rel)
        scale = max(float(np.abs(np.asarray(getattr(r, key))).max()) for r in batched)
        tol = max(NOISE_FACTOR * noise, 16 * np.finfo(np.float32).eps * (1.0 if rel else scale))
        assert _max_diff(batched, out, key, rel) <= tol, key
    assert ImageCache(max_images=1).capacity(m.model, (48, 64)) == 1


@pytest.mark.parametrize("res", ["low", "high"])
def test_pair_matcher_matches_equal(micro_meta, views, tmp_path, res):
    """The sparse matches (descriptor reciprocity + warp samples) of ``encode_once`` and pair by pair; at
    ``res='high'`` (``calibrate.py --res high``) the warps refined at the fine size and the crop pairs'
    descriptor matches too."""
    paths = []
    for k, v in enumerate(views[:3]):
        paths.append(str(tmp_path / f"v{k}.png"))
        Image.fromarray(v).save(paths[-1])
    jobs = [PairJob(f"{i} {j}", paths[i], paths[j]) for i, j in PAIRS[:3]]
    keys = [jax.random.key(k) for k in range(len(jobs))]
    m = fixture_matcher(micro_meta, coarse_size=64, fine_size=128)
    ref = SpiderPairMatcher(m, res, num=500).match_pairs(jobs, keys)
    if res == "high":  # the case reaches the crop pairs (the same batch: no new compile)
        dense = m.match_batch([j.image0 for j in jobs], [j.image1 for j in jobs], res="high")
        assert all(r.n_crop_pairs > 0 and r.fine_desc_matches is not None for r in dense)
    once = SpiderPairMatcher(m, res, num=500, encode_once=True)
    got = once.match_pairs(jobs, keys)
    assert (once.cache.encodes, once.cache.hits) == (3, 3)
    again = once.match_pairs(jobs, keys)  # a later call finds every image
    assert (once.cache.encodes, once.cache.hits) == (3, 9)
    for r, g in zip(ref + ref, got + again):
        assert len(r) > 0
        assert_same_matches(r, g)
    # the comparison fails where a cached pass would really change a match: one dropped, one moved by a pixel
    r = ref[0]
    dropped = dataclasses.replace(r, **{f: getattr(r, f)[1:] for f in ("kpts0", "kpts1", "conf", "source")})
    shifted = r.kpts1.copy()
    shifted[len(r) // 2, 0] += 1.0
    moved = dataclasses.replace(r, kpts1=shifted)
    for planted in (dropped, moved):
        with pytest.raises(AssertionError):
            assert_same_matches(r, planted)
    reversed_rows = dataclasses.replace(r, **{f: getattr(r, f)[::-1] for f in ("kpts0", "kpts1", "conf", "source")})
    assert_same_matches(r, reversed_rows)  # the order is not compared


# Cached vs uncached, measured on this test's pairs (both resolutions): keypoints within 2e-4 px, confidences
# within 1.5e-6 relative. The bounds are ~50x that, for other CPUs' kernels (vector width, summation order).
PX_ATOL = 1e-2
CONF_RTOL = 1e-4


def assert_same_matches(ref, got, atol: float = PX_ATOL, rtol: float = CONF_RTOL) -> None:
    """``got`` holds the matches of ``ref``, each once, whatever their order: same source, both keypoints
    within ``atol`` pixels, confidences within ``rtol``.

    The order is not part of the contract: the warp samples come in the sampler's draw order (a Gumbel top-k
    over densities that differ by float32 noise between two programs), so near-tied neighbours may swap.
    """
    assert len(ref) == len(got), f"{len(got)} matches, expected {len(ref)}"
    a, b = (np.concatenate([m.kpts0, m.kpts1], axis=1).astype(np.float64) for m in (ref, got))
    order = np.full(len(ref), -1)
    for s in np.unique(np.r_[ref.source, got.source]):
        ia, ib = np.flatnonzero(ref.source == s), np.flatnonzero(got.source == s)
        assert len(ia) == len(ib), f"source {s}: {len(ib)} matches, expected {len(ia)}"
        dist = np.abs(a[ia, None] - b[None, ib]).max(axis=-1)  # [n, n] largest coordinate difference, px
        nearest = dist.argmin(axis=1)
        far = np.flatnonzero(dist[np.arange(len(ia)), nearest] > atol)
        assert not len(far), f"source {s}: match {ia[far[0]]} {a[ia[far[0]]]} has no counterpart within {atol} px"
        assert len(np.unique(nearest)) == len(ia), f"source {s}: two matches pair with the same one"
        order[ia] = ib[nearest]
    np.testing.assert_allclose(got.conf[order], ref.conf, rtol=rtol, err_msg="confidences of the paired matches")


def _lru_encodes(pairs, capacity: int, batch: int = 1) -> int:
    """Images an LRU of ``capacity`` computes along ``pairs`` matched ``batch`` at a time (a batch fetches its
    first images, then its second ones, as ``inference.dense_pass``)."""
    lru, n = collections.OrderedDict(), 0
    for start in range(0, len(pairs), batch):
        chunk = pairs[start : start + batch]
        for x in [i for i, _ in chunk] + [j for _, j in chunk]:
            if x in lru:
                lru.move_to_end(x)
                continue
            n += 1
            lru[x] = None
            if len(lru) > capacity:
                lru.popitem(last=False)
    return n


def test_schedule_encodes_few_times():
    n = 12
    ex = exhaustive_pairs(n)
    for c in (4, 5, 8):
        got = _lru_encodes(schedule_pairs(ex, c), c)
        assert got <= n + n * n / (2 * (c - 2)), (c, got)
        assert got < _lru_encodes(ex, c)  # row-major order thrashes an LRU smaller than the scene
    assert sorted(schedule_pairs(ex, 4)) == sorted(ex)  # a permutation
    for pairs in (ex, sequential_pairs(n, 3), [(5, 1), (2, 9), (1, 2)]):
        assert _lru_encodes(schedule_pairs(pairs, n), n) == len({x for p in pairs for x in p})
        assert _lru_encodes(schedule_pairs(pairs), n) == len({x for p in pairs for x in p})
    # sequential pairs by their later image: a cache of K + 1 images encodes each image once
    assert _lru_encodes(schedule_pairs(sequential_pairs(n, 3), 4), 4) == n


@pytest.mark.parametrize("capacity", [None, 4])
def test_calibration_matching_counts_encodes(micro_meta, tmp_path, capacity):
    """``match_pairs_to_cache`` through an ``encode_once`` matcher: each image encoded once when the cache
    holds the scene, and what the LRU simulation of the schedule says when it holds four images."""
    n = 6
    images = []
    for k in range(n):
        path = tmp_path / f"v{k}.png"
        Image.fromarray(make_pair(k, H=96, W=128)["image0"]).save(path)
        images.append(ImageInfo(path.name, str(path), 128, 96))
    m = fixture_matcher(micro_meta, coarse_size=64, fine_size=128)
    entry = ImageCache.entry_bytes(m.model, (48, 64))
    matcher = SpiderPairMatcher(m, num=200, encode_once=True, cache_bytes=capacity and capacity * entry)
    assert matcher.cache_capacity(96, 128) == (capacity or 1 << 30)
    pairs = exhaustive_pairs(n)
    stats = match_pairs_to_cache(images, pairs, matcher, MatchCache(tmp_path / "out", {}), batch=3)
    assert stats["matched_now"] == len(pairs)
    want = n if capacity is None else _lru_encodes(schedule_pairs(pairs, capacity, 3), capacity, batch=3)
    assert matcher.cache.encodes == want and matcher.cache.hits == 2 * len(pairs) - want
    if capacity:
        assert n < want < _lru_encodes(pairs, capacity, batch=3) < 2 * len(pairs)
