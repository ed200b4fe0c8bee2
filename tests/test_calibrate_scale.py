"""Calibration at scale (bench/calibrate_scale.py): what keeps memory flat in the number of views.

Retrieval pairs in row blocks (never the N x N similarity matrix), keypoint merging with a bound on the
match ends it holds, and the corridor scene: a long capture whose views overlap only their neighbours.
"""

from __future__ import annotations

import numpy as np
import pytest

from spider_jax.sfm.features import KeypointIndex
from spider_jax.sfm.pairs import retrieval_pairs


def _full_matrix_retrieval(d, k):
    """The former implementation: the whole similarity matrix at once."""
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    sim = d @ d.T
    np.fill_diagonal(sim, -np.inf)
    top = np.argsort(-sim, axis=1, kind="stable")[:, : min(k, len(d) - 1)]
    return sorted({(min(i, int(j)), max(i, int(j))) for i in range(len(d)) for j in top[i]})


@pytest.mark.parametrize("max_block", [1, 7 * 60, 60 * 60, 1 << 24])  # 1 row, 7 rows, all rows in one block
def test_retrieval_in_row_blocks_equals_the_full_matrix(max_block):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(60, 16))
    d[10] = d[11]  # a tie: the lower index wins in every block size
    want = _full_matrix_retrieval(d, 3)
    assert retrieval_pairs(d, 3, max_block=max_block) == want
    assert len(want) >= 60 * 3 // 2


def test_retrieval_memory_is_a_block_not_the_matrix():
    import tracemalloc

    d = np.random.default_rng(1).normal(size=(1500, 8))
    tracemalloc.start()
    retrieval_pairs(d, 2, max_block=1500 * 16)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # The full matrix is 1500^2 * 8 = 18 MB; a 16-row block is 192 kB (plus the pair set and sort buffers).
    assert peak < 4e6, peak


def _pairs_of_a_long_capture(n=40, per_pair=300, seed=0):
    rng = np.random.default_rng(seed)
    pairs = []
    for i in range(n):
        for j in range(i + 1, min(n, i + 4)):
            k0 = rng.uniform(0, 64, (per_pair, 2)).astype(np.float32)
            k1 = (k0 + rng.normal(0, 0.3, k0.shape) + 3.0 * (j - i)).astype(np.float32) % 64
            pairs.append((i, j, k0, k1, rng.uniform(0.1, 1.0, per_pair).astype(np.float32)))
    return n, pairs


def _index(n, pairs, **kw):
    idx = KeypointIndex([64] * n, cell=2.0, **kw)
    for p in pairs:
        idx.add(*p)
    idx.finalize()
    return idx


def test_keypoint_merging_holds_a_bounded_number_of_match_ends():
    n, pairs = _pairs_of_a_long_capture()
    unbounded = _index(n, pairs, max_pending=1 << 40)
    bounded = _index(n, pairs, max_pending=2000)
    # Without the bound, every pair's ends wait until finalize (each image's own threshold is 2^18 ends).
    assert unbounded.peak_pending == 2 * 300 * len(pairs)
    assert bounded.peak_pending <= 2000 + 2 * 300
    # Same keypoints, same matches: compacting early only changes the order of the float64 sums.
    for a, b in zip(unbounded.keypoints, bounded.keypoints):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-5)
    for a, b in zip(unbounded.scores, bounded.scores):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    for p in pairs:
        np.testing.assert_array_equal(unbounded.pair_matches(*p), bounded.pair_matches(*p))


def test_corridor_views_overlap_only_their_neighbours():
    from spider_jax.geometry.gt import get_gt_warp
    from spider_jax.testing.scenes import corridor_K, corridor_poses, corridor_view

    H, W = 36, 48
    K, poses = corridor_K(H, W), corridor_poses(41)
    views = {i: corridor_view(0, poses[i], K, H, W) for i in (0, 1, 5, 40)}
    assert all((d > 0).all() for _, d in views.values())  # walls, floor and ceiling: no ray escapes
    overlap = {}
    for j in (1, 5, 40):
        _, prob = get_gt_warp(
            views[0][1][None], views[j][1][None], poses[None, 0], poses[None, j], K[None], K[None], H, W
        )
        overlap[j] = float(np.asarray(prob).mean())
    assert overlap[1] > 0.6 and 0.05 < overlap[5] < overlap[1] and overlap[40] == 0.0, overlap


def test_oracle_reads_a_written_corridor_lazily(tmp_path):
    from spider_jax.sfm.matching import PairJob
    from spider_jax.testing.scenes import (
        LazyStack,
        MultiViewScene,
        OracleMatcher,
        corridor_view,
        read_corridor_scene,
        write_corridor_scene,
    )

    lazy = write_corridor_scene(tmp_path, 3, H=36, W=48)
    assert isinstance(lazy.depths, LazyStack) and lazy.depths.shape == (3, 36, 48)
    assert read_corridor_scene(tmp_path, 2).names == lazy.names[:2]
    views = [corridor_view(0, T, lazy.K, 36, 48) for T in lazy.cam2world]
    eager = MultiViewScene(
        np.stack([v[0] for v in views]), np.stack([v[1] for v in views]), lazy.K, lazy.cam2world, lazy.names
    )
    np.testing.assert_array_equal(lazy.depths[[0, 2]], eager.depths[[0, 2]])
    np.testing.assert_array_equal(lazy.images[1], eager.images[1])  # PNG: lossless
    job = [PairJob("a b", str(tmp_path / "images" / lazy.names[0]), str(tmp_path / "images" / lazy.names[1]))]
    a, b = OracleMatcher(lazy, stride=2).match_pairs(job)[0], OracleMatcher(eager, stride=2).match_pairs(job)[0]
    assert len(a.conf) > 100
    np.testing.assert_array_equal(a.kpts1, b.kpts1)


@pytest.fixture(scope="module")
def small_corridor():
    """40 views of the corridor scene at 72x96 (each overlaps only its ~8 neighbours on either side)."""
    from spider_jax.testing.scenes import corridor_K, corridor_poses, corridor_view

    H, W = 72, 96
    K, segments = corridor_K(H, W), {}
    return [corridor_view(0, T, K, H, W, 1, segments)[0] for T in corridor_poses(40, 0.5, 0)]


def _near_fraction(descriptors, k=5, max_gap=8) -> float:
    pairs = retrieval_pairs(np.stack(descriptors), k)
    return float(np.mean([j - i <= max_gap for i, j in pairs]))


def test_sift_vlad_retrieves_the_neighbours_the_thumbnail_misses(small_corridor):
    from spider_jax.sfm.pairs import SiftVladDescriptor, thumbnail_descriptor

    vlad = SiftVladDescriptor(seed=0).fit(small_corridor)
    near = _near_fraction([vlad(im) for im in small_corridor])
    thumb = _near_fraction([thumbnail_descriptor(im) for im in small_corridor])
    # Measured on this scene's seeds 0, 1, 2 (retrieval:5, pairs within 8 views): VLAD 0.912, 0.991, 0.904;
    # the colour thumbnail 0.515, 0.758, 0.664 (not shift invariant). Chance is ~0.4 at 40 views.
    assert near >= 0.85, near
    assert thumb < 0.85, thumb  # the threshold separates them: the thumbnail fails this test


def test_sift_vlad_is_deterministic_and_its_sample_is_bounded(small_corridor):
    import tracemalloc

    from spider_jax.sfm.pairs import SiftVladDescriptor

    few = small_corridor[:12]
    a, b = SiftVladDescriptor(seed=3).fit(few), SiftVladDescriptor(seed=3).fit(iter(few))
    np.testing.assert_array_equal(a.words, b.words)
    np.testing.assert_array_equal(a(few[0]), b(few[0]))
    assert a(few[0]).dtype == np.float32 and a(few[0]).shape == (64 * 128,)
    assert not np.array_equal(SiftVladDescriptor(seed=4).fit(few).words, a.words)  # the seed is used
    # Memory does not grow with the number of images: the reservoir holds at most max_sample features.
    peaks = []
    for repeat in (1, 4):
        vlad = SiftVladDescriptor(n_words=16, per_image=64, max_sample=500, seed=0)
        tracemalloc.start()
        vlad.fit(im for _ in range(repeat) for im in few)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert vlad.sample_rows == 500  # 12 images x 64 features fill it once
    assert peaks[1] < 1.2 * peaks[0], peaks


def test_sift_vlad_refuses_images_without_features():
    from spider_jax.sfm.pairs import SiftVladDescriptor

    with pytest.raises(ValueError, match="textureless"):
        SiftVladDescriptor(n_words=8).fit([np.full((64, 64, 3), 127, np.uint8)] * 3)
    with pytest.raises(RuntimeError, match="fit"):
        SiftVladDescriptor()(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="n_words"):
        SiftVladDescriptor(n_words=0)


def test_sift_vlad_fit_describes_a_bounded_subset_when_the_count_is_known(small_corridor, monkeypatch):
    from spider_jax.sfm import pairs

    described = []
    rootsift = pairs._rootsift
    monkeypatch.setattr(pairs, "_rootsift", lambda im, sift: described.append(1) or rootsift(im, sift))
    few = small_corridor[:12]
    pairs.SiftVladDescriptor(n_words=8, per_image=64, max_sample=256, seed=0).fit(iter(few), n=len(few))
    assert len(described) == 4  # ceil(256 / 64) of the 12 images: pass 1 costs O(1) SIFT extractions
    described.clear()
    whole = pairs.SiftVladDescriptor(n_words=8, per_image=64, max_sample=1000, seed=0)
    assert np.array_equal(
        whole.fit(few, n=len(few)).words, pairs.SiftVladDescriptor(n_words=8, max_sample=1000).fit(few).words
    )
    assert len(described) == 24  # 12 * 64 <= 1000: every image, the same words as without n
