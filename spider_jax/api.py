"""The user-facing matcher (RoMa / LightGlue style): two images in, dense warps, descriptors and matches out.

    matcher = SpiderMatcher.from_pretrained("weights/spider_jax")
    result = matcher.match("a.jpg", "b.jpg", K0, K1)            # dense, both directions
    matches, certainty = matcher.sample(result, jax.random.key(0))
    kpts0, kpts1 = matcher.to_pixel_coordinates(matches, *result.warp_shape0, *result.warp_shape1)
    m = matcher.match_keypoints(result, jax.random.key(0))        # ensemble, pixels of the original images

Conventions (see :mod:`spider_jax.geometry.coords`): normalized coordinates in ``[-1, 1]`` with pixel
centres at ``-1 + (2 i + 1) / N``, ``(x, y)`` order; pixel coordinates with centres at ``i + 0.5``. A dense
warp is ``[h, w, 4]`` ordered ``[x0, y0, x1, y1]`` (image 0 first in both directions).

Resolutions (spec §1.2, §7.5-7.6): every image is resized as the official code does (long side to 512,
each side floored to a multiple of 16, Pillow bicubic, anisotropic, K scaled per axis). ``res='high'``
also resizes to 1600, runs the full 512 pass, then refines the warp at 1600 (``refine_highres``). The
descriptor crop pairs of the official high-resolution path (spec §7.6.3, MASt3R's coarse-to-fine crops)
are **not implemented**: the 512 descriptor matches (seed stride 8) scaled to 1600 are used instead, which
is the official code's own fallback when it finds no crops. High-resolution numbers will therefore differ
somewhat from the paper's.

BatchNorm mode: ``'official'`` by default (per-pair statistics, see
:class:`spider_jax.models.layers.BatchNorm`). The released evaluation never calls ``model.eval()``, so the
checkpoint was only ever evaluated, and the paper's numbers only ever produced, with per-call statistics;
the modes differ by pixels in the fine flow. Our 'official' statistics are per pair, so batching pairs
does not change results. ``bn_mode='eval'`` gives textbook running-statistics inference.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.convert.load import model_from_pure_dict
from spider_jax.geometry import coords
from spider_jax.matching.dense import match_single, sample_threshold_balanced
from spider_jax.matching.ensemble import ENSEMBLES, EnsembleMatches
from spider_jax.matching.reciprocal import extract_correspondences
from spider_jax.models.spider import SPIDER
from spider_jax.preprocess import load_image, resize_image_with_intrinsics

COARSE_SIZE, FINE_SIZE = 512, 1600
RESOLUTIONS = ("low", "high")


@dataclasses.dataclass(frozen=True)
class MatchResult:
    """Dense output of :meth:`SpiderMatcher.match` for one pair (no batch axis; jax arrays).

    warp12: ``[h0, w0, 4]`` normalized ``[x0, y0, x1, y1]``: every pixel centre of image 0 and where it
      lands in image 1 (``match_single``, clamped to ``[-1, 1]``).
    certainty12: ``[h0, w0]`` in ``[0, 1]`` (sigmoid of the attenuated logit, 0 where the flow left image 1).
    warp21, certainty21: ``[h1, w1, 4]``, ``[h1, w1]``: the 1->0 direction, also written image 0 first.
    desc0, desc1: ``[2, hd, wd, D]`` descriptors of image 0 / image 1 at the 512 resolution; index 0 is the
      order (0, 1) (``res11``, ``res21``), index 1 the order (1, 0) (``res12``, ``res22``).
    desc_conf0, desc_conf1: ``[2, hd, wd]`` descriptor confidences (positive, unbounded).
    shape0, shape1: ``(H, W)`` of the original images.
    K0, K1: ``[3, 3]`` intrinsics scaled to the warp resolution (what the official protocol passes to
      RANSAC), or ``None`` when none were given.
    res: ``'low'`` (warp at 512) or ``'high'`` (warp at 1600).
    """

    warp12: jax.Array
    certainty12: jax.Array
    warp21: jax.Array
    certainty21: jax.Array
    desc0: jax.Array
    desc1: jax.Array
    desc_conf0: jax.Array
    desc_conf1: jax.Array
    shape0: tuple[int, int]
    shape1: tuple[int, int]
    K0: np.ndarray | None
    K1: np.ndarray | None
    res: str

    @property
    def warp_shape0(self) -> tuple[int, int]:
        return tuple(self.warp12.shape[:2])

    @property
    def warp_shape1(self) -> tuple[int, int]:
        return tuple(self.warp21.shape[:2])

    @property
    def desc_shape0(self) -> tuple[int, int]:
        return tuple(self.desc0.shape[1:3])

    @property
    def desc_shape1(self) -> tuple[int, int]:
        return tuple(self.desc1.shape[1:3])


@dataclasses.dataclass(frozen=True)
class Matches:
    """Sparse matches of :meth:`SpiderMatcher.match_keypoints`.

    kpts0, kpts1: ``[N, 2]`` float32 pixels ``(x, y)`` of the **original** images.
    kpts0_res, kpts1_res: the same matches in pixels of the warp-resolution images, which ``K0``/``K1``
      belong to (the official pose protocol runs RANSAC on these: its 0.5 px threshold is in them).
    conf: ``[N]`` float32 per-head confidence; source: ``[N]`` int8 (0 descriptor, 1 warp); see
      :class:`spider_jax.matching.ensemble.EnsembleMatches`.
    K0, K1: as :class:`MatchResult`.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    kpts0_res: np.ndarray
    kpts1_res: np.ndarray
    conf: np.ndarray
    source: np.ndarray
    K0: np.ndarray | None
    K1: np.ndarray | None

    def __len__(self) -> int:
        return len(self.conf)


def _dense(c: dict, cert16, inverse: bool):
    return match_single(c[1]["flow"], c[1]["certainty"], cert16, inverse=inverse)


def _low_pass(model: SPIDER, img0, img1) -> dict:
    """Symmetric 512 pass reduced to what matching needs (jitted by :class:`SpiderMatcher`)."""
    sym = model.symmetric(img0, img1)
    c12, c21 = sym["corresps12"], sym["corresps21"]
    out = {"cert16_12": c12[16]["certainty"], "cert16_21": c21[16]["certainty"]}
    out["warp12"], out["certainty12"] = _dense(c12, out["cert16_12"], False)
    out["warp21"], out["certainty21"] = _dense(c21, out["cert16_21"], True)
    out["low12"] = {k: c12[1][k] for k in ("flow", "certainty")}
    out["low21"] = {k: c21[1][k] for k in ("flow", "certainty")}
    for side, (a, b) in (("0", ("res11", "res12")), ("1", ("res21", "res22"))):
        out["desc" + side] = jnp.stack([sym[a]["desc"], sym[b]["desc"]], axis=1)
        out["desc_conf" + side] = jnp.stack([sym[a]["desc_conf"], sym[b]["desc_conf"]], axis=1)
    return out


def _high_pass(model: SPIDER, img0, img1, low: dict) -> dict:
    """1600 warp refinement seeded by the 512 pass; ``match_single`` with the 512 scale-16 certainty."""
    c12, c21 = model.refine_highres(img0, img1, low["low12"], low["low21"])
    out = {}
    out["warp12"], out["certainty12"] = _dense(c12, low["cert16_12"], False)
    out["warp21"], out["certainty21"] = _dense(c21, low["cert16_21"], True)
    return out


# Module-level, so every matcher of the same architecture and BatchNorm mode shares the compiled passes.
_low_pass_jit = nnx.jit(_low_pass)
_high_pass_jit = nnx.jit(_high_pass)


class SpiderMatcher:
    """SPIDER as a two-view matcher. Construct with :meth:`from_pretrained`, :meth:`from_config` (random
    weights: a smoke test, not a matcher) or :meth:`from_fixture_rule` (the reference fixtures' weights).

    Args:
      model: a :class:`~spider_jax.models.spider.SPIDER`.
      bn_mode: ``'official'`` (default, see the module docstring) or ``'eval'``.
      coarse_size, fine_size: long-side targets of the low-resolution pass and of ``res='high'``.
    """

    def __init__(self, model: SPIDER, *, bn_mode: str = "official", coarse_size=COARSE_SIZE, fine_size=FINE_SIZE):
        model.set_bn_mode(bn_mode)
        self.model, self.bn_mode = model, bn_mode
        self.coarse_size, self.fine_size = coarse_size, fine_size

    @classmethod
    def from_pretrained(cls, path, **kwargs) -> SpiderMatcher:
        """Load a converted checkpoint directory (``spider_jax.checkpoint.load``)."""
        from spider_jax import checkpoint  # orbax: imported only when a checkpoint is loaded

        return cls(checkpoint.load(path), **kwargs)

    @classmethod
    def from_config(cls, cfg: SpiderConfig | None = None, seed: int = 0, **kwargs) -> SpiderMatcher:
        """Random initialisation of ``cfg`` (default: the released architecture): flax's default
        initialisers drawn with numpy (``convert.load.init_leaves``), which needs no XLA compilation."""
        return cls(model_from_pure_dict(cfg or SpiderConfig(), {}, seed=seed), **kwargs)

    @classmethod
    def from_fixture_rule(cls, meta: dict | str | Path, **kwargs) -> SpiderMatcher:
        """The deterministic weights of a reference fixture; ``meta`` is its JSON (dict or path)."""
        from spider_jax.parity import build_model

        if not isinstance(meta, dict):
            meta = json.loads(Path(meta).read_text())
        return cls(build_model(meta), **kwargs)

    # -- dense matching ---------------------------------------------------------------------------
    def match(self, image0, image1, K0=None, K1=None, res: str = "low") -> MatchResult:
        """Dense matching of one pair; see :meth:`match_batch` for the arguments."""
        return self.match_batch([image0], [image1], [K0], [K1], res)[0]

    def match_batch(self, images0: Sequence, images1: Sequence, K0s=None, K1s=None, res="low") -> list[MatchResult]:
        """Dense matching of several pairs; pairs whose resized shapes agree run as one batch.

        Args:
          images0, images1: per pair, a path, a uint8 ``[H, W, 3]`` RGB or ``[H, W]`` grayscale array.
          K0s, K1s: per pair an optional ``[3, 3]`` intrinsics of the original image (pixels).
          res: ``'low'`` or ``'high'`` (module docstring).

        Returns:
          one :class:`MatchResult` per pair, in order.
        """
        if res not in RESOLUTIONS:
            raise ValueError(f"res must be one of {RESOLUTIONS}, got {res!r}")
        n = len(images0)
        if len(images1) != n:
            raise ValueError(f"{n} images0 but {len(images1)} images1")
        K0s, K1s = K0s or [None] * n, K1s or [None] * n
        prepared = [self._prepare(*args, res) for args in zip(images0, images1, K0s, K1s)]
        groups: dict = {}
        for i, p in enumerate(prepared):
            groups.setdefault(tuple(a.shape for a in p["arrays"]), []).append(i)
        results: list = [None] * n
        for idx in groups.values():
            for i, out in zip(idx, self._run([prepared[i]["arrays"] for i in idx], res)):
                p = prepared[i]
                results[i] = MatchResult(**out, shape0=p["shape0"], shape1=p["shape1"], K0=p["K0"], K1=p["K1"], res=res)
        return results

    def _prepare(self, image0, image1, K0, K1, res: str) -> dict:
        """Load, resize and normalize a pair; ``arrays`` = (img0_512, img1_512[, img0_1600, img1_1600])."""
        img0, img1 = load_image(image0), load_image(image1)
        r = [resize_image_with_intrinsics(im, self.coarse_size, K) for im, K in ((img0, K0), (img1, K1))]
        arrays = [r[0].img, r[1].img]
        if res == "high":  # K is then scaled to the fine images, where the warp lives
            r = [resize_image_with_intrinsics(im, self.fine_size, K) for im, K in ((img0, K0), (img1, K1))]
            arrays += [r[0].img, r[1].img]
        return {"arrays": arrays, "shape0": img0.shape[:2], "shape1": img1.shape[:2], "K0": r[0].K, "K1": r[1].K}

    def _run(self, batch: list, res: str) -> list[dict]:
        """Run the jitted passes on same-shape pairs; returns per-pair dicts of MatchResult's arrays."""
        stacked = [jnp.asarray(np.stack(a)) for a in zip(*batch)]
        out = _low_pass_jit(self.model, stacked[0], stacked[1])
        dense = _high_pass_jit(self.model, stacked[2], stacked[3], out) if res == "high" else out
        keys = ("warp12", "certainty12", "warp21", "certainty21")
        fields = {k: dense[k] for k in keys} | {k: out[k] for k in ("desc0", "desc1", "desc_conf0", "desc_conf1")}
        return [{k: v[i] for k, v in fields.items()} for i in range(len(batch))]

    # -- sparse matches ---------------------------------------------------------------------------
    @staticmethod
    def sample(result: MatchResult, key, num: int = 5000):
        """Balanced warp samples of both directions (spec §7.3, ``threshold_balanced``, thr 0.05).

        Returns:
          matches ``[num, 4]`` normalized ``[x0, y0, x1, y1]`` and their thresholded certainty ``[num]``.
        """
        args = (result.warp12, result.certainty12, result.warp21, result.certainty21)
        return sample_threshold_balanced(key, *args, num=num)

    @staticmethod
    def descriptor_matches(result: MatchResult, subsample: int | None = None):
        """Reciprocal-NN descriptor matches of both orders (spec §7.4) at the 512 descriptor resolution.

        Args:
          subsample: seed stride; default 16 at ``res='low'`` and 8 at ``'high'`` (the official values).

        Returns:
          ``xy0 [M, 2]``, ``xy1 [M, 2]`` int64 pixel **indices** (not +0.5-centred) and ``conf [M]``.
        """
        s = subsample or (16 if result.res == "low" else 8)
        d0, d1, q0, q1 = result.desc0, result.desc1, result.desc_conf0, result.desc_conf1
        return extract_correspondences(d0[0], d1[0], d0[1], d1[1], q0[0], q1[0], q0[1], q1[1], subsample=s)

    @staticmethod
    def to_pixel_coordinates(matches, h0: int, w0: int, h1: int, w1: int):
        """Normalized ``[N, 4]`` ``[x0, y0, x1, y1]`` -> ``(kpts0 [N, 2], kpts1 [N, 2])`` pixels (centres at
        ``i + 0.5``) of ``h0 x w0`` / ``h1 x w1`` images."""
        matches = np.asarray(matches)
        return coords.to_pixel_coordinates(matches[:, :2], h0, w0), coords.to_pixel_coordinates(matches[:, 2:], h1, w1)

    @staticmethod
    def to_normalized_coordinates(kpts0, kpts1, h0: int, w0: int, h1: int, w1: int):
        """Inverse of :meth:`to_pixel_coordinates`: ``[N, 4]`` normalized ``[x0, y0, x1, y1]``."""
        n0 = coords.to_normalized_coordinates(np.asarray(kpts0), h0, w0)
        return np.concatenate([n0, coords.to_normalized_coordinates(np.asarray(kpts1), h1, w1)], axis=-1)

    def match_keypoints(self, result: MatchResult, key, num=5000, ensemble="concat", subsample=None, **kw) -> Matches:
        """Sparse matches: descriptor matches and ``num`` warp samples, combined by ``ensemble``.

        Args:
          result: from :meth:`match`. key: ``jax.random`` key of the warp sampling.
          ensemble: ``'concat'`` (official: all descriptor matches then the warp samples) or ``'balanced'``
            (the paper's filtered, count-balanced variant); ``kw`` go to it (thresholds, ``fm_offset``).
          subsample: descriptor seed stride (:meth:`descriptor_matches`).
        """
        (hw0, ww0), (hw1, ww1) = result.warp_shape0, result.warp_shape1
        xy0, xy1, fm_conf = self.descriptor_matches(result, subsample)
        # High resolution: 512 descriptor indices scaled to the 1600 images, as the official code does.
        s0 = np.array([ww0 / result.desc_shape0[1], hw0 / result.desc_shape0[0]], np.float32)
        s1 = np.array([ww1 / result.desc_shape1[1], hw1 / result.desc_shape1[0]], np.float32)
        samples, warp_conf = self.sample(result, key, num)
        warp_kpts = self.to_pixel_coordinates(samples, hw0, ww0, hw1, ww1)
        m: EnsembleMatches = ENSEMBLES[ensemble]((xy0 * s0, xy1 * s1, fm_conf), (*warp_kpts, warp_conf), **kw)
        back0 = np.array([result.shape0[1] / ww0, result.shape0[0] / hw0], np.float32)
        back1 = np.array([result.shape1[1] / ww1, result.shape1[0] / hw1], np.float32)
        return Matches(m.kpts0 * back0, m.kpts1 * back1, m.kpts0, m.kpts1, m.conf, m.source, result.K0, result.K1)

    def match_pair(self, image0, image1, key, K0=None, K1=None, res="low", num=5000, ensemble="concat", **kw):
        """One call: :meth:`match` then :meth:`match_keypoints`. Returns :class:`Matches`."""
        return self.match_keypoints(self.match(image0, image1, K0, K1, res), key, num, ensemble, **kw)
