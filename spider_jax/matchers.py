"""Pair matchers behind one interface, for the benchmarks (:mod:`spider_jax.eval`) and calibration
(:mod:`spider_jax.sfm`), and the progress line they draw.

A pair matcher has ``name``, ``describe() -> dict`` (recorded with every result) and
``match_pairs(pairs, keys) -> list[Matches]``: ``pairs`` have ``image0``/``image1`` paths and optional
``K0``/``K1``; keypoints come back in pixels, centres at ``i + 0.5`` (:mod:`spider_jax.geometry.coords`).
:func:`make_matcher` builds one from command-line style arguments.
"""

from __future__ import annotations

import json
import sys
import time

import cv2
import numpy as np

from spider_jax import inference
from spider_jax.api import Matches, SpiderMatcher
from spider_jax.config import config_from_name
from spider_jax.preprocess import load_image, resized_shape


class SpiderPairMatcher:
    """SPIDER for pairs: :meth:`SpiderMatcher.match_batch` then ``match_keypoints`` per pair.

    ``encode_once``: keep the per-image work of the 512 pass (:class:`spider_jax.inference.ImageCache`,
    bounded by ``cache_bytes``, default 1 GiB) across calls, so an image shared by several pairs is encoded
    once while the cache holds it (calibration, where each image is in many pairs); the matches are those
    of the pair-by-pair pass to float32 rounding. :meth:`cache_capacity` tells a pair schedule
    (:func:`spider_jax.sfm.matching.schedule_pairs`) how many images it holds.
    """

    name = "spider"

    # size: the matcher, its sparse-match settings and the encode-once cache's two settings
    def __init__(self, matcher: SpiderMatcher, res="low", num=5000, ensemble="concat", encode_once=False,
                 cache_bytes=inference.DEFAULT_CACHE_BYTES):  # fmt: skip
        self.matcher, self.res, self.num, self.ensemble = matcher, res, num, ensemble
        self.cache = inference.ImageCache(cache_bytes) if encode_once else None

    def cache_capacity(self, height: int, width: int) -> int | None:
        """Images of an original ``height x width`` the encode-once cache holds (``None``: no cache)."""
        if self.cache is None:
            return None
        hw = resized_shape(height, width, self.matcher.coarse_size, self.matcher.model.cfg.patch_size)
        return self.cache.capacity(self.matcher.model, hw)

    def describe(self) -> dict:
        m = self.matcher
        return {
            "matcher": "spider",
            "res": self.res,
            "num_warp_samples": self.num,
            "ensemble": self.ensemble,
            "bn_mode": m.bn_mode,
            "coarse_size": m.coarse_size,
            "fine_size": m.fine_size,
            "crops": m.crops,
            "devices": 1 if m.mesh is None else m.mesh.size,
            "model_config": json.loads(m.model.cfg.to_json()),
        }

    def match_pairs(self, pairs, keys) -> list[Matches]:
        K0s = [getattr(p, "K0", None) for p in pairs]
        K1s = [getattr(p, "K1", None) for p in pairs]
        images0, images1 = [p.image0 for p in pairs], [p.image1 for p in pairs]
        results = self.matcher.match_batch(images0, images1, K0s, K1s, self.res, cache=self.cache)
        return [self.matcher.match_keypoints(r, k, self.num, self.ensemble) for r, k in zip(results, keys)]


class SiftPairMatcher:
    """OpenCV SIFT at the stored resolution + brute-force L2 kNN + Lowe's ratio test. Needs no weights.

    Keypoints are shifted by +0.5 from OpenCV's integer-centred pixels to this project's convention; the
    confidence is ``1 - d1 / d2``.
    """

    name = "sift"

    def __init__(self, ratio: float = 0.8, max_features: int = 0):
        self.ratio, self.max_features = ratio, max_features
        self._sift = cv2.SIFT_create(nfeatures=max_features)

    def describe(self) -> dict:
        return {"matcher": "sift", "ratio": self.ratio, "max_features": self.max_features}

    def _features(self, path):
        gray = cv2.cvtColor(load_image(path), cv2.COLOR_RGB2GRAY)
        kpts, desc = self._sift.detectAndCompute(gray, None)
        return np.array([k.pt for k in kpts], np.float32).reshape(-1, 2), desc

    def match_one(self, pair) -> Matches:
        (k0, d0), (k1, d1) = self._features(pair.image0), self._features(pair.image1)
        i0, i1, conf = [], [], []
        if d0 is not None and d1 is not None and len(d1) >= 2:
            for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2):
                if len(m) == 2 and m[0].distance < self.ratio * m[1].distance:
                    i0.append(m[0].queryIdx)
                    i1.append(m[0].trainIdx)
                    conf.append(1 - m[0].distance / max(m[1].distance, 1e-12))
        kp0, kp1 = k0[np.array(i0, int)] + 0.5, k1[np.array(i1, int)] + 0.5
        conf, source = np.array(conf, np.float32), np.zeros(len(i0), np.int8)
        return Matches(kp0, kp1, kp0, kp1, conf, source, getattr(pair, "K0", None), getattr(pair, "K1", None))

    def match_pairs(self, pairs, keys) -> list[Matches]:
        return [self.match_one(p) for p in pairs]


class PairProgress:
    """A dependency-free progress bar on stderr (one redrawn line on a terminal, ~20 lines otherwise)."""

    def __init__(self, total: int, label: str, stream=None):
        stream = sys.stderr if stream is None else stream  # the one of now (a test's capture replaces it)
        self.total, self.label, self.stream, self.done = total, label, stream, 0
        self.start = time.perf_counter()
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, n: int = 1) -> None:
        self.done += n
        if not self.tty and self.done % max(1, self.total // 20) and self.done != self.total:
            return
        elapsed = time.perf_counter() - self.start
        rate = elapsed / max(self.done, 1)
        bar = "#" * int(30 * self.done / max(self.total, 1))
        eta = rate * (self.total - self.done)
        line = f"{self.label} {self.done}/{self.total} [{bar:<30}] {rate:.2f} s/pair, eta {eta:.0f} s"
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def make_matcher(name="spider", weights=None, random_weights=False, config=None, res="low", **spider_kw):
    """The pair matcher of ``eval.py``, ``calibrate.py`` and the demo. SPIDER needs ``weights`` (a converted
    checkpoint) unless ``random_weights`` is set explicitly (smoke tests only; ``config`` then picks the
    architecture, a name or JSON path of :func:`~spider_jax.config.config_from_name`; default the released one).

    Args:
      spider_kw: ``bn_mode``, ``coarse_size``, ``fine_size``, ``mesh``, ``crops``, ``precision``
        (:class:`SpiderMatcher`), ``num``, ``ensemble``, ``encode_once``, ``cache_bytes``
        (:class:`SpiderPairMatcher`).
    Raises:
      ValueError: a refused or contradictory combination, with the reason.
    """
    if name == "sift":
        return SiftPairMatcher()
    if name != "spider":
        raise ValueError(f"unknown matcher {name!r}; use 'spider' or 'sift'")
    if weights and random_weights:
        raise ValueError("--weights and --random-weights exclude each other")
    if config and not random_weights:
        raise ValueError("--config only applies with --random-weights (a checkpoint defines its own architecture)")
    if not weights and not random_weights:
        raise ValueError(
            "--matcher spider needs --weights DIR (a converted checkpoint): random weights are not a matcher. "
            "Use --matcher sift for a baseline without weights, or --random-weights for a smoke test."
        )
    num, ensemble = spider_kw.pop("num", 5000), spider_kw.pop("ensemble", "concat")
    once = {k: spider_kw.pop(k) for k in ("encode_once", "cache_bytes") if k in spider_kw}
    if weights:
        matcher = SpiderMatcher.from_pretrained(weights, **spider_kw)
    else:
        matcher = SpiderMatcher.from_config(config_from_name(config), seed=0, **spider_kw)
    return SpiderPairMatcher(matcher, res=res, num=num, ensemble=ensemble, **once)
