"""Matching stage: pairs through a pair matcher, a batch at a time, into the on-disk cache.

A pair matcher (:mod:`spider_jax.matchers`) has ``match_pairs(pairs, keys) -> list[Matches]`` and
``describe()``: SPIDER (:class:`~spider_jax.matchers.SpiderPairMatcher`,
whose ``match_batch`` runs same-size pairs as one forward, split over the data mesh of all local
devices), SIFT (:class:`CachedSiftMatcher`) or the synthetic oracle. Pairs are sorted by image sizes
before batching so that same-size pairs share a forward. Each batch's dense outputs are reduced to
sparse matches and written to disk before the next batch runs, so memory stays flat in the number of
images and pairs. Under ``jax.distributed`` every process lists the missing pairs (before a barrier, so
that all see the same cache), matches every ``process_count``-th of them into the same cache (``OUT``
must be on a file system all hosts share), then all wait at a barrier. A resumed run (any number of
processes) matches only what is missing, so a run whose process was killed resumes where it stopped.
"""

from __future__ import annotations

import collections
import time
from typing import NamedTuple

import numpy as np

from spider_jax.matchers import SiftPairMatcher, make_matcher
from spider_jax.sfm import CalibrationError


class PairJob(NamedTuple):
    """What a pair matcher reads: ``image0``/``image1`` paths, optional ``K0``/``K1``, and a ``name``."""

    name: str
    image0: str
    image1: str
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None


class CachedSiftMatcher(SiftPairMatcher):
    """:class:`~spider_jax.matchers.SiftPairMatcher` (OpenCV SIFT + ratio test) with each image's
    features computed once and kept in a small LRU cache, instead of once per pair. Keypoints are
    identical across pairs, so the keypoint index merges them exactly (``cell = 0``)."""

    def __init__(self, ratio: float = 0.8, max_features: int = 8192, cache_size: int = 64):
        super().__init__(ratio=ratio, max_features=max_features)
        self._lru: collections.OrderedDict = collections.OrderedDict()
        self.cache_size = cache_size

    def _features(self, path):
        if path in self._lru:
            self._lru.move_to_end(path)
            return self._lru[path]
        feats = super()._features(path)
        self._lru[path] = feats
        if len(self._lru) > self.cache_size:
            self._lru.popitem(last=False)
        return feats


def make_calibration_matcher(name="spider", weights=None, random_weights=False, config=None, *, res="low",
                             num=5000, coarse_size=512, n_devices=1):  # fmt: skip
    """The matcher of ``calibrate.py`` and its cache-key entries: SIFT, or SPIDER with its batches split
    over the first ``n_devices`` local devices (:func:`spider_jax.mesh.data_mesh`). ``config='tiny'`` is
    the tiny CPU architecture (:data:`spider_jax.config.TINY_MODEL`) for ``random_weights`` runs."""
    if name == "sift":
        return CachedSiftMatcher(), {}
    import json
    import os

    import jax

    from spider_jax.mesh import data_mesh

    mesh = data_mesh(jax.local_devices()[:n_devices]) if n_devices > 1 else None
    matcher = make_matcher(name, weights, random_weights, config, res, num=num, coarse_size=coarse_size, mesh=mesh)
    extra = {"weights": os.path.abspath(weights) if weights else "random", "config_arg": json.dumps(config)}
    return matcher, extra


def match_pairs_to_cache(images, pairs, matcher, cache, *, batch: int = 1, seed: int = 0, progress=None) -> dict:
    """Match every pair ``(i, j)`` of ``pairs`` missing from ``cache``. Returns counts (``matched_now``: by
    all processes; ``matched_here``: by this one) and timings."""
    import jax

    from spider_jax import distributed

    rank, count = jax.process_index(), jax.process_count()
    todo = [(k, i, j) for k, (i, j) in enumerate(pairs) if not cache.has(images[i].name, images[j].name)]
    distributed.barrier()  # every process lists the missing pairs before any writes one: one list, split once
    todo.sort(key=lambda t: ((images[t[1]].height, images[t[1]].width), (images[t[2]].height, images[t[2]].width)))
    mine = todo[rank::count]
    bar = progress(len(mine), "match") if progress and mine else None
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    n_matches = 0
    for start in range(0, len(mine), max(batch, 1)):
        chunk = mine[start : start + max(batch, 1)]
        jobs = [PairJob(f"{images[i].name} {images[j].name}", images[i].path, images[j].path) for _, i, j in chunk]
        try:
            results = matcher.match_pairs(jobs, [jax.random.fold_in(key, k) for k, _, _ in chunk])
        except ValueError as e:  # an image that the matcher cannot read
            raise CalibrationError(f"matching {jobs[0].name}: {e}") from e
        for (_, i, j), m in zip(chunk, results):
            cache.put(images[i].name, images[j].name, m.kpts0, m.kpts1, m.conf)
            n_matches += len(m.conf)
        if bar:
            bar.update(len(chunk))
    seconds = time.perf_counter() - t0
    if count > 1:
        distributed.barrier()
        missing = [(i, j) for i, j in pairs if not cache.has(images[i].name, images[j].name)]
        if missing:
            raise CalibrationError(
                f"{len(missing)} pairs are missing from {cache.dir} after matching on {count} processes: "
                "--out must be on a file system that every host shares"
            )
    # matched_now: by every process together (this one: matched_here)
    return {"matched_now": len(todo), "matched_here": len(mine), "cached_before": len(pairs) - len(todo),
            "seconds": seconds, "raw_matches_now": n_matches}  # fmt: skip
