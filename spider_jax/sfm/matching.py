"""Matching stage: pairs through a pair matcher, a batch at a time, into the on-disk cache.

A pair matcher (:mod:`spider_jax.matchers`) has ``match_pairs(pairs, keys) -> list[Matches]`` and
``describe()``: SPIDER (:class:`~spider_jax.matchers.SpiderPairMatcher`, whose ``match_batch`` runs same-size
pairs as one forward, split over the data mesh of all local devices), SIFT (:class:`CachedSiftMatcher`) or the
synthetic oracle. Pairs are sorted by image sizes before batching so that same-size pairs share a forward, and
within a size by :func:`schedule_pairs`, so that consecutive batches share images: SPIDER's calibration
matcher encodes each image once while its per-image cache holds it (``encode_once``,
:class:`spider_jax.inference.ImageCache`). Each batch's dense outputs are reduced to sparse matches and
written to disk before the next batch runs, so memory stays flat in the number of images and pairs. Under
``jax.distributed`` every process lists the missing pairs (before a barrier, so that all see the same cache),
matches its contiguous ``1 / process_count`` share of the scheduled list into the same cache (``OUT`` must be
on a file system all hosts share), then all wait at a barrier. A resumed run (any number of processes) matches
only what is missing, so a run whose process was killed resumes where it stopped.
"""

from __future__ import annotations

import collections
import time
from typing import NamedTuple

import numpy as np

from spider_jax.inference import DEFAULT_CACHE_BYTES
from spider_jax.matchers import SiftPairMatcher, make_matcher
from spider_jax.sfm import CalibrationError
from spider_jax.sfm.images import file_digest


class PairJob(NamedTuple):
    """What a pair matcher reads: ``image0``/``image1`` paths, optional ``K0``/``K1``, and a ``name``;
    ``digest0``/``digest1``: the files' content digests (``""``: not known)."""

    name: str
    image0: str
    image1: str
    K0: np.ndarray | None = None
    K1: np.ndarray | None = None
    digest0: str = ""
    digest1: str = ""


class CachedSiftMatcher(SiftPairMatcher):
    """:class:`~spider_jax.matchers.SiftPairMatcher` (OpenCV SIFT + ratio test) with each image's
    features computed once and kept in a small LRU cache, instead of once per pair. Keypoints are
    identical across pairs, so the keypoint index merges them exactly (``cell = 0``). The cache is keyed
    by the file's contents: the jobs' digests (:class:`PairJob`, hashed once per run), else
    :func:`~spider_jax.sfm.images.file_digest` of the file, so a file replaced under the same path is never
    served stale features."""

    def __init__(self, ratio: float = 0.8, max_features: int = 8192, cache_size: int = 64):
        super().__init__(ratio=ratio, max_features=max_features)
        self._lru: collections.OrderedDict = collections.OrderedDict()
        self.cache_size = cache_size
        self._digests: dict = {}  # path -> the digest of the latest jobs that named it

    def match_pairs(self, pairs, keys) -> list:
        for p in pairs:
            self._digests.update({p.image0: getattr(p, "digest0", ""), p.image1: getattr(p, "digest1", "")})
        return super().match_pairs(pairs, keys)

    def _features(self, path):
        key = self._digests.get(path) or file_digest(path)
        if key in self._lru:
            self._lru.move_to_end(key)
            return self._lru[key]
        feats = super()._features(path)
        self._lru[key] = feats
        if len(self._lru) > self.cache_size:
            self._lru.popitem(last=False)
        return feats


# size: the matcher's choice (name, weights, architecture) and its calibration settings
def make_calibration_matcher(name="spider", weights=None, random_weights=False, config=None, *, res="low",
                             num=5000, coarse_size=512, n_devices=1, encode_once=True,
                             cache_bytes=DEFAULT_CACHE_BYTES, bn_mode="official"):  # fmt: skip
    """The matcher of ``calibrate.py`` and its cache-key entries: SIFT, or SPIDER with its batches split
    over the first ``n_devices`` local devices (:func:`spider_jax.mesh.data_mesh`). ``config`` (a name or
    JSON path of :func:`spider_jax.config.config_from_name`, e.g. ``'micro'``) is the architecture of
    ``random_weights`` runs.
    ``encode_once`` (default): each image's per-image work is computed once while a cache of
    ``cache_bytes`` (default 1 GiB) holds it (:class:`~spider_jax.matchers.SpiderPairMatcher`); ``False``
    encodes both images of every pair (the pair-by-pair pass; the same matches to float32 rounding).
    ``bn_mode``: ``'official'`` (default: per-pair statistics, as the released evaluation) or ``'eval'``
    (running statistics: the VGG trunks become per-image work too, so encode once saves more; the matches
    differ from ``'official'``'s by pixels in the fine flow)."""
    if name == "sift":
        return CachedSiftMatcher(), {}
    import json
    import os

    import jax

    from spider_jax.mesh import data_mesh

    mesh = data_mesh(jax.local_devices()[:n_devices]) if n_devices > 1 else None
    kw = {"num": num, "coarse_size": coarse_size, "mesh": mesh, "encode_once": encode_once, "cache_bytes": cache_bytes}
    kw["bn_mode"] = bn_mode
    matcher = make_matcher(name, weights, random_weights, config, res, **kw)
    extra = {"weights": os.path.abspath(weights) if weights else "random", "config_arg": json.dumps(config)}
    return matcher, extra


def schedule_pairs(pairs, capacity: int | None = None, batch: int = 1) -> list:
    """``pairs`` ``(i, j)`` ordered so that an LRU cache of ``capacity`` images (``None``: unbounded), fed
    ``batch`` pairs at a time, computes each image few times. Two orders are simulated and the one with
    fewer computed images kept: by the later image (sequential pairs then keep a working set of ``K + 1``
    images), and in blocks of ``b = capacity - 2`` images by the earlier index, within a block by the
    later image, so that each later image's pairs are contiguous while the block stays cached (room is
    left for the later image in use and the one before it; exhaustive pairs of ``N`` images then cost
    ``N + N^2 / (2 b)`` images or fewer one pair at a time). Every image is computed once when the cache
    holds them all."""
    orders = [sorted(pairs, key=lambda p: (max(p), min(p)))]
    if capacity:
        b = max(capacity - 2, 1)
        orders.append(sorted(pairs, key=lambda p: (min(p) // b, max(p), min(p))))
    return min(orders, key=lambda o: _lru_encodes(o, capacity, batch))


def _lru_encodes(pairs, capacity: int | None, batch: int) -> int:
    """Images an LRU of ``capacity`` computes along ``pairs`` in batches (first images, then second ones,
    as :func:`spider_jax.inference.dense_pass` fetches them)."""
    lru, n = collections.OrderedDict(), 0
    for start in range(0, len(pairs), batch):
        chunk = pairs[start : start + batch]
        for x in [p[0] for p in chunk] + [p[1] for p in chunk]:
            if x in lru:
                lru.move_to_end(x)
                continue
            n += 1
            lru[x] = None
            if capacity and len(lru) > capacity:
                lru.popitem(last=False)
    return n


def _schedule(images, todo, matcher, batch: int) -> list:
    """``todo`` ``(k, i, j)`` sorted by image sizes (same-size pairs share forwards) and within one pair of
    sizes by :func:`schedule_pairs` with the matcher's per-image cache capacity (``cache_capacity``)."""
    groups: dict = {}
    for t in todo:
        groups.setdefault(tuple((images[x].height, images[x].width) for x in t[1:]), []).append(t)
    out = []
    for sizes in sorted(groups):
        capacity = getattr(matcher, "cache_capacity", lambda h, w: None)(*sizes[0])
        by_pair = {(i, j): (k, i, j) for k, i, j in groups[sizes]}
        out += [by_pair[p] for p in schedule_pairs(list(by_pair), capacity, batch)]
    return out


def _digests(images, i: int, j: int) -> tuple[str, str] | None:
    """The two images' content digests (:class:`~spider_jax.sfm.images.ImageInfo`), ``None`` if unknown."""
    d = (getattr(images[i], "digest", ""), getattr(images[j], "digest", ""))
    return d if all(d) else None


def cached(cache, images, i: int, j: int) -> bool:
    """Whether ``cache`` holds the pair's matches, made from the images' present contents."""
    return cache.has(images[i].name, images[j].name, _digests(images, i, j))


def cached_matches(cache, images, i: int, j: int):
    """``(kpts0, kpts1, conf)`` of the pair from ``cache`` (checked against the images' contents)."""
    return cache.get(images[i].name, images[j].name, _digests(images, i, j))


def match_pairs_to_cache(images, pairs, matcher, cache, *, batch: int = 1, seed: int = 0, progress=None,
                         announce=None) -> dict:  # fmt: skip
    """Match every pair ``(i, j)`` of ``pairs`` missing from ``cache`` (or cached from other contents of
    one of its images). ``announce(n_cached, n_to_match)``, if given, is called once the cache is read.
    Returns counts (``matched_now``: by all processes; ``matched_here``: by this one) and timings."""
    import jax

    from spider_jax import distributed

    rank, count = jax.process_index(), jax.process_count()
    todo = [(k, i, j) for k, (i, j) in enumerate(pairs) if not cached(cache, images, i, j)]
    if announce:
        announce(len(pairs) - len(todo), len(todo))
    distributed.barrier()  # every process lists the missing pairs before any writes one: one list, split once
    todo = _schedule(images, todo, matcher, max(batch, 1))
    mine = todo[rank * len(todo) // count : (rank + 1) * len(todo) // count]
    bar = progress(len(mine), "match") if progress and mine else None
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    n_matches = 0
    for start in range(0, len(mine), max(batch, 1)):
        chunk = mine[start : start + max(batch, 1)]
        jobs = [PairJob(f"{images[i].name} {images[j].name}", images[i].path, images[j].path,
                        digest0=getattr(images[i], "digest", ""), digest1=getattr(images[j], "digest", ""))
                for _, i, j in chunk]  # fmt: skip
        try:
            results = matcher.match_pairs(jobs, [jax.random.fold_in(key, k) for k, _, _ in chunk])
        except ValueError as e:  # an image that the matcher cannot read
            raise CalibrationError(f"matching {jobs[0].name}: {e}") from e
        for (_, i, j), m in zip(chunk, results):
            cache.put(images[i].name, images[j].name, m.kpts0, m.kpts1, m.conf, _digests(images, i, j))
            n_matches += len(m.conf)
        if bar:
            bar.update(len(chunk))
    seconds = time.perf_counter() - t0
    if count > 1:
        distributed.barrier()
        missing = [(i, j) for i, j in pairs if not cached(cache, images, i, j)]
        if missing:
            raise CalibrationError(
                f"{len(missing)} pairs are missing from {cache.dir} after matching on {count} processes: "
                "--out must be on a file system that every host shares"
            )
    # matched_now: by every process together (this one: matched_here)
    return {"matched_now": len(todo), "matched_here": len(mine), "cached_before": len(pairs) - len(todo),
            "seconds": seconds, "raw_matches_now": n_matches}  # fmt: skip
