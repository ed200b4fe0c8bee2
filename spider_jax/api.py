"""The user-facing matcher (RoMa / LightGlue style): two images in, dense warps, descriptors and matches out.

    matcher = SpiderMatcher.from_pretrained("weights/spider_jax")
    result = matcher.match("a.jpg", "b.jpg", K0, K1)            # dense, both directions
    matches, certainty = matcher.sample(result, jax.random.key(0))
    kpts0, kpts1 = matcher.to_pixel_coordinates(matches, *result.warp_shape0, *result.warp_shape1)
    m = matcher.match_keypoints(result, jax.random.key(0))        # ensemble, pixels of the original images

Conventions (see :mod:`spider_jax.geometry.coords`): normalized coordinates in ``[-1, 1]`` with pixel
centres at ``-1 + (2 i + 1) / N``, ``(x, y)`` order; pixel coordinates with centres at ``i + 0.5``. A dense
warp is ``[h, w, 4]`` ordered ``[x0, y0, x1, y1]`` (image 0 first in both directions).

Resolutions (``spider_two_match_path``): every image is resized as the official code does (long side to 512,
each side floored to a multiple of 16, Pillow bicubic, anisotropic, K scaled per axis). ``res='high'``
also resizes to 1600, runs the full 512 pass, then refines the warp at 1600 (``refine_highres``); the
descriptor matches come from **crop pairs** (``spider/inference.py: coarse_to_fine``): the 512 descriptor
matches (seed stride 8) scaled to 1600 choose native-resolution window pairs
(:mod:`spider_jax.matching.crops`), the descriptor heads run on each pair in one order
(:meth:`~spider_jax.models.spider.SPIDER.descriptors`), one reciprocal-NN pass per pair (stride 8, seeds in
image 1's window, ``conf = min`` of the two confidences), and the matches of all windows are concatenated.
With no window pair (fewer than 10 coarse matches in every window) the scaled coarse matches are used,
as the official code does; ``crops=False`` always uses them.

BatchNorm mode: ``'official'`` by default (per-pair statistics, see
:class:`spider_jax.models.layers.BatchNorm`). The released evaluation never calls ``model.eval()``, so the
checkpoint was only ever evaluated, and the paper's numbers only ever produced, with per-call statistics;
the modes differ by pixels in the fine flow. Our 'official' statistics are per pair, so batching pairs
does not change results. ``bn_mode='eval'`` gives textbook running-statistics inference.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import numpy as np

from spider_jax import inference
from spider_jax.config import SpiderConfig
from spider_jax.geometry import coords
from spider_jax.matching.dense import sample_threshold_balanced
from spider_jax.matching.ensemble import ENSEMBLES, EnsembleMatches
from spider_jax.matching.reciprocal import extract_correspondences
from spider_jax.models.params import inference_dtypes, random_model
from spider_jax.models.policy import set_precision, store_weights_in_compute_dtype
from spider_jax.models.spider import SPIDER
from spider_jax.preprocess import load_image, resize_image_with_intrinsics

COARSE_SIZE, FINE_SIZE = 512, 1600
RESOLUTIONS = ("low", "high")


@dataclasses.dataclass(frozen=True)
class MatchResult:
    """Dense output of :meth:`SpiderMatcher.match` for one pair (no batch axis; jax arrays).

    warp_0to1: ``[h0, w0, 4]`` normalized ``[x0, y0, x1, y1]``: every pixel centre of image 0 and where it
      lands in image 1 (``match_single``, clamped to ``[-1, 1]``).
    certainty_0to1: ``[h0, w0]`` in ``[0, 1]`` (sigmoid of the attenuated logit, 0 where the flow left image 1).
    warp_1to0, certainty_1to0: ``[h1, w1, 4]``, ``[h1, w1]``: the direction 1 -> 0, also written image 0 first.
    desc0, desc1: ``[2, hd, wd, D]`` descriptors of image 0 / image 1 at the 512 resolution; index 0 is the
      order (0, 1), index 1 the order (1, 0) (:class:`~spider_jax.models.spider.BothOrders`'s ``desc0_0to1``,
      ``desc0_1to0`` and ``desc1_0to1``, ``desc1_1to0``).
    desc_conf0, desc_conf1: ``[2, hd, wd]`` descriptor confidences (positive, unbounded).
    shape0, shape1: ``(H, W)`` of the original images.
    K0, K1: ``[3, 3]`` intrinsics scaled to the warp resolution (what the official protocol passes to
      RANSAC), or ``None`` when none were given.
    res: ``'low'`` (warp at 512) or ``'high'`` (warp at 1600).
    fine_desc_matches: ``res='high'`` with crops: ``(xy0 [M, 2], xy1 [M, 2], conf [M])`` float32 descriptor
      matches from the crop pairs, pixel indices of the 1600 images (``None``: no crops, or low res).
    n_crop_pairs: how many window pairs produced them.
    """

    warp_0to1: jax.Array
    certainty_0to1: jax.Array
    warp_1to0: jax.Array
    certainty_1to0: jax.Array
    desc0: jax.Array
    desc1: jax.Array
    desc_conf0: jax.Array
    desc_conf1: jax.Array
    shape0: tuple[int, int]
    shape1: tuple[int, int]
    K0: np.ndarray | None
    K1: np.ndarray | None
    res: str
    fine_desc_matches: tuple | None = None
    n_crop_pairs: int = 0

    @property
    def warp_shape0(self) -> tuple[int, int]:
        return tuple(self.warp_0to1.shape[:2])

    @property
    def warp_shape1(self) -> tuple[int, int]:
        return tuple(self.warp_1to0.shape[:2])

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


def _compact_precision(kwargs: dict) -> str | None:
    """The precision whose bfloat16 kernels a matcher built with ``kwargs`` stores in bfloat16 (``None``: none)."""
    return kwargs.get("precision", "float32") if kwargs["compact_weights"] else None


def _desc_to_warp_scales(result: MatchResult):
    shapes = (result.warp_shape0, result.warp_shape1, result.desc_shape0, result.desc_shape1)
    return inference.desc_to_warp_scales(*shapes)


class SpiderMatcher:
    """SPIDER as a two-view matcher. Construct with :meth:`from_pretrained`, :meth:`from_config` (random
    weights: a smoke test, not a matcher) or ``spider_jax.fixtures.fixture_matcher`` (the reference
    fixtures' weights). The passes, their padding and mesh placement are :mod:`spider_jax.inference`'s.

    Args:
      model: a :class:`~spider_jax.models.spider.SPIDER`.
      bn_mode: ``'official'`` (default, see the module docstring) or ``'eval'``.
      coarse_size, fine_size: long-side targets of the low-resolution pass and of ``res='high'``.
      mesh: optional 1-D :class:`jax.sharding.Mesh` with axis ``'data'`` (:func:`spider_jax.mesh.data_mesh`):
        the weights are replicated on its devices and every batch of :meth:`match_batch` is split over them (padded
        to a multiple of the device count by repeating its last pair; per-pair BatchNorm statistics keep
        the padding from touching real pairs). ``None``: the default device.
      crops: ``res='high'`` descriptor matches from crop pairs (module docstring); ``False``: the scaled
        512 matches. crop_batch: crop pairs per forward pass (padded to a power of two, at most this).
      precision: ``'float32'`` (default), ``'official'`` (heads in bfloat16, as the released CUDA inference)
        or ``'bfloat16'`` (:mod:`spider_jax.models.policy`).
      compact_weights: keep the kernels that ``precision`` computes in bfloat16 stored in bfloat16
        (``policy.store_weights_in_compute_dtype``: half the weight memory under ``'bfloat16'``, outputs
        within the policy's measured deviation). It rounds ``model``'s own weights, so it is off for a model
        you pass in and on for the ones the matcher loads itself (:meth:`from_pretrained`,
        :meth:`from_config`, ``fixture_matcher``).
    """

    # size: the matcher's documented keyword options (class docstring), one per setting a caller may change
    def __init__(
        self,
        model: SPIDER,
        *,
        bn_mode: str = "official",
        coarse_size=COARSE_SIZE,
        fine_size=FINE_SIZE,
        mesh: jax.sharding.Mesh | None = None,
        crops: bool = True,
        crop_batch: int = 16,
        precision: str = "float32",
        compact_weights: bool = False,
    ):
        model.set_bn_mode(bn_mode)
        set_precision(model, precision)
        if compact_weights:
            store_weights_in_compute_dtype(model)
        self.model, self.bn_mode, self.mesh, self.precision = model, bn_mode, mesh, precision
        self.coarse_size, self.fine_size = coarse_size, fine_size
        self.crops, self.crop_batch = crops, crop_batch
        inference.place_model(model, mesh)

    @classmethod
    def from_pretrained(cls, path, **kwargs) -> SpiderMatcher:
        """Load a converted checkpoint directory (``spider_jax.checkpoint.load``); with ``compact_weights``
        (the default here) the kernels the precision computes in bfloat16 are restored straight into it."""
        from spider_jax import checkpoint  # orbax: imported only when a checkpoint is loaded

        kwargs = {"compact_weights": True, **kwargs}
        return cls(checkpoint.load(path, precision=_compact_precision(kwargs)), **kwargs)

    @classmethod
    def from_config(cls, cfg: SpiderConfig | None = None, seed: int = 0, **kwargs) -> SpiderMatcher:
        """Random initialisation of ``cfg`` (default: the released architecture): flax's default
        initialisers drawn with numpy (``models.params.init_leaf``), which needs no XLA compilation; with
        ``compact_weights`` (the default here) each kernel the precision computes in bfloat16 is drawn
        straight into it (``models.params.inference_dtypes``), never as a float32 copy."""
        cfg, kwargs = cfg or SpiderConfig(), {"compact_weights": True, **kwargs}
        precision = _compact_precision(kwargs)
        dtype = inference_dtypes(cfg, precision) if precision else None
        return cls(random_model(cfg, seed=seed, dtype=dtype), **kwargs)

    # -- dense matching ---------------------------------------------------------------------------
    def match(self, image0, image1, K0=None, K1=None, res: str = "low") -> MatchResult:
        """Dense matching of one pair; see :meth:`match_batch` for the arguments."""
        return self.match_batch([image0], [image1], [K0], [K1], res)[0]

    # size: the pairs, their intrinsics, the resolution and the optional per-image cache
    def match_batch(
        self, images0: Sequence, images1: Sequence, K0s=None, K1s=None, res="low", cache=None
    ) -> list[MatchResult]:
        """Dense matching of several pairs; pairs whose resized shapes agree run as one batch.

        Args:
          images0, images1: per pair, a path, a uint8 ``[H, W, 3]`` RGB or ``[H, W]`` grayscale array.
          K0s, K1s: per pair an optional ``[3, 3]`` intrinsics of the original image (pixels).
          res: ``'low'`` or ``'high'`` (module docstring).
          cache: an optional :class:`spider_jax.inference.ImageCache`: the per-image work of the 512 pass
            comes from it, so an image shared by several pairs (in this call or an earlier one) is encoded
            once while the cache holds it; the results are those without it, to float32 rounding.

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
            for i, out in zip(idx, self._run([prepared[i]["arrays"] for i in idx], res, cache)):
                p = prepared[i]
                r = MatchResult(**out, shape0=p["shape0"], shape1=p["shape1"], K0=p["K0"], K1=p["K1"], res=res)
                if res == "high" and self.crops:
                    r = self._with_crop_matches(r, *p["arrays"][2:])
                results[i] = r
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

    def _run(self, batch: list, res: str, cache=None) -> list[dict]:
        """:func:`spider_jax.inference.dense_pass` on same-shape pairs; per-pair dicts of MatchResult's arrays."""
        out = inference.dense_pass(self.model, [np.stack(a) for a in zip(*batch)], self.mesh, cache)
        return [{k: v[i] for k, v in out.items()} for i in range(len(batch))]

    def _with_crop_matches(self, result: MatchResult, big0: np.ndarray, big1: np.ndarray) -> MatchResult:
        """``result`` with the crop-pair descriptor matches of ``coarse_to_fine`` (module docstring)."""
        xy0, xy1, _ = self.descriptor_matches(result, subsample=8)
        s0, s1 = _desc_to_warp_scales(result)  # the warp lives on the fine images at high resolution
        args = (self.model, big0, big1, xy0 * s0, xy1 * s1, self.coarse_size, self.mesh, self.crop_batch)
        matches, n = inference.crop_pair_matches(*args)
        if matches is None:
            return result
        return dataclasses.replace(result, fine_desc_matches=matches, n_crop_pairs=n)

    # -- sparse matches ---------------------------------------------------------------------------
    @staticmethod
    def sample(result: MatchResult, key, num: int = 5000):
        """Balanced warp samples of both directions (``threshold_balanced``, thr 0.05).

        Returns:
          matches ``[num, 4]`` normalized ``[x0, y0, x1, y1]`` and their thresholded certainty ``[num]``.
        """
        args = (result.warp_0to1, result.certainty_0to1, result.warp_1to0, result.certainty_1to0)
        return sample_threshold_balanced(key, *args, num=num)

    @staticmethod
    def descriptor_matches(result: MatchResult, subsample: int | None = None):
        """Reciprocal-NN descriptor matches of both orders (MASt3R ``extract_correspondences``) at the 512
        descriptor resolution.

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
          subsample: descriptor seed stride (:meth:`descriptor_matches`); given explicitly, the 512 matches
            (scaled at high resolution) are used even where ``result`` holds crop-pair matches.
        """
        (hw0, ww0), (hw1, ww1) = result.warp_shape0, result.warp_shape1
        if result.fine_desc_matches is not None and subsample is None:  # high resolution, crop pairs
            desc = result.fine_desc_matches
        else:  # 512 descriptor indices, scaled to the 1600 images at high resolution (official fallback)
            xy0, xy1, fm_conf = self.descriptor_matches(result, subsample)
            s0, s1 = _desc_to_warp_scales(result)
            desc = (xy0 * s0, xy1 * s1, fm_conf)
        samples, warp_conf = self.sample(result, key, num)
        warp_kpts = self.to_pixel_coordinates(samples, hw0, ww0, hw1, ww1)
        m: EnsembleMatches = ENSEMBLES[ensemble](desc, (*warp_kpts, warp_conf), **kw)
        back0 = np.array([result.shape0[1] / ww0, result.shape0[0] / hw0], np.float32)
        back1 = np.array([result.shape1[1] / ww1, result.shape1[0] / hw1], np.float32)
        return Matches(m.kpts0 * back0, m.kpts1 * back1, m.kpts0, m.kpts1, m.conf, m.source, result.K0, result.K1)

    def match_pair(self, image0, image1, key, K0=None, K1=None, res="low", num=5000, ensemble="concat", **kw):
        """One call: :meth:`match` then :meth:`match_keypoints`. Returns :class:`Matches`."""
        return self.match_keypoints(self.match(image0, image1, K0, K1, res), key, num, ensemble, **kw)
