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
import json
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import NamedSharding, PartitionSpec

from spider_jax.config import SpiderConfig
from spider_jax.geometry import coords
from spider_jax.matching.crops import cut, select_crop_pairs
from spider_jax.matching.dense import match_single, sample_threshold_balanced
from spider_jax.matching.ensemble import ENSEMBLES, EnsembleMatches
from spider_jax.matching.reciprocal import extract_correspondences, fast_reciprocal_nns
from spider_jax.models.params import random_model
from spider_jax.models.policy import set_precision, store_weights_in_compute_dtype
from spider_jax.models.spider import SPIDER
from spider_jax.preprocess import load_image, resize_image_with_intrinsics

COARSE_SIZE, FINE_SIZE = 512, 1600
RESOLUTIONS = ("low", "high")
DATA_AXIS = "data"


def data_mesh(devices: Sequence[jax.Device] | None = None) -> jax.sharding.Mesh:
    """A 1-D ``'data'`` mesh over ``devices`` (default: this process's devices) for batched inference.

    Inference is data parallel only: SPIDER's weights (1.3 GB in float32) fit every accelerator, so they
    are replicated and no collective runs inside a forward pass. Across hosts every process takes its own
    share of the pairs (``spider_jax.eval.common.evaluate``) with a mesh over its local devices.
    """
    devices = list(devices if devices is not None else jax.local_devices())
    return jax.sharding.Mesh(np.array(devices), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,))


@dataclasses.dataclass(frozen=True)
class MatchResult:
    """Dense output of :meth:`SpiderMatcher.match` for one pair (no batch axis; jax arrays).

    warp_0to1: ``[h0, w0, 4]`` normalized ``[x0, y0, x1, y1]``: every pixel centre of image 0 and where it
      lands in image 1 (``match_single``, clamped to ``[-1, 1]``).
    certainty_0to1: ``[h0, w0]`` in ``[0, 1]`` (sigmoid of the attenuated logit, 0 where the flow left image 1).
    warp_1to0, certainty_1to0: ``[h1, w1, 4]``, ``[h1, w1]``: the direction 1 -> 0, also written image 0 first.
    desc0, desc1: ``[2, hd, wd, D]`` descriptors of image 0 / image 1 at the 512 resolution; index 0 is the
      order (0, 1), index 1 the order (1, 0) (:class:`~spider_jax.models.spider.Symmetric`'s ``desc0_0to1``,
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


def _dense(c: dict, cert16, inverse: bool):
    return match_single(c[1]["flow"], c[1]["certainty"], cert16, inverse=inverse)


def _low_pass(model: SPIDER, img0, img1) -> dict:
    """Symmetric 512 pass reduced to what matching needs (jitted by :class:`SpiderMatcher`)."""
    sym = model.symmetric(img0, img1)
    c01, c10 = sym.warp_0to1, sym.warp_1to0
    out = {"cert16_0to1": c01[16]["certainty"], "cert16_1to0": c10[16]["certainty"]}
    out["warp_0to1"], out["certainty_0to1"] = _dense(c01, out["cert16_0to1"], False)
    out["warp_1to0"], out["certainty_1to0"] = _dense(c10, out["cert16_1to0"], True)
    out["low_0to1"] = {k: c01[1][k] for k in ("flow", "certainty")}
    out["low_1to0"] = {k: c10[1][k] for k in ("flow", "certainty")}
    for side, (a, b) in (("0", (sym.desc0_0to1, sym.desc0_1to0)), ("1", (sym.desc1_0to1, sym.desc1_1to0))):
        out["desc" + side] = jnp.stack([a["desc"], b["desc"]], axis=1)
        out["desc_conf" + side] = jnp.stack([a["desc_conf"], b["desc_conf"]], axis=1)
    return out


def _high_pass(model: SPIDER, img0, img1, low: dict) -> dict:
    """1600 warp refinement seeded by the 512 pass; ``match_single`` with the 512 scale-16 certainty."""
    c01, c10 = model.refine_highres(img0, img1, low["low_0to1"], low["low_1to0"])
    out = {}
    out["warp_0to1"], out["certainty_0to1"] = _dense(c01, low["cert16_0to1"], False)
    out["warp_1to0"], out["certainty_1to0"] = _dense(c10, low["cert16_1to0"], True)
    return out


def _desc_to_warp_scales(result: MatchResult):
    """Per-axis ``(x, y)`` factors from descriptor pixels (512) to warp pixels, for image 0 and image 1."""
    (hw0, ww0), (hw1, ww1), (hd0, wd0), (hd1, wd1) = (
        result.warp_shape0,
        result.warp_shape1,
        result.desc_shape0,
        result.desc_shape1,
    )
    return np.array([ww0 / wd0, hw0 / hd0], np.float32), np.array([ww1 / wd1, hw1 / hd1], np.float32)


def _crop_pass(model: SPIDER, crops0, crops1):
    """Descriptor heads on crop pairs, one order: ``(desc0, conf0, desc1, conf1)``."""
    r0, r1 = model.descriptors(crops0, crops1)
    return r0["desc"], r0["desc_conf"], r1["desc"], r1["desc_conf"]


# Module-level, so every matcher of the same architecture and BatchNorm mode shares the compiled passes.
_low_pass_jit = nnx.jit(_low_pass)
_high_pass_jit = nnx.jit(_high_pass)
_crop_pass_jit = nnx.jit(_crop_pass)


class SpiderMatcher:
    """SPIDER as a two-view matcher. Construct with :meth:`from_pretrained`, :meth:`from_config` (random
    weights: a smoke test, not a matcher) or :meth:`from_fixture_rule` (the reference fixtures' weights).

    Args:
      model: a :class:`~spider_jax.models.spider.SPIDER`.
      bn_mode: ``'official'`` (default, see the module docstring) or ``'eval'``.
      coarse_size, fine_size: long-side targets of the low-resolution pass and of ``res='high'``.
      mesh: optional 1-D :class:`jax.sharding.Mesh` with axis ``'data'`` (:func:`data_mesh`): the weights
        are replicated on its devices and every batch of :meth:`match_batch` is split over them (padded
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
        :meth:`from_config`, :meth:`from_fixture_rule`).
    """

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
        if mesh is not None:
            if mesh.axis_names != (DATA_AXIS,):
                raise ValueError(f"the matcher's mesh must have the single axis {DATA_AXIS!r}, got {mesh.axis_names}")
            replicated = NamedSharding(mesh, PartitionSpec())
            nnx.update(model, jax.device_put(nnx.state(model), replicated))
            model.head_group = mesh.size  # the descriptor heads step through each device's own pairs

    @classmethod
    def from_pretrained(cls, path, **kwargs) -> SpiderMatcher:
        """Load a converted checkpoint directory (``spider_jax.checkpoint.load``)."""
        from spider_jax import checkpoint  # orbax: imported only when a checkpoint is loaded

        return cls(checkpoint.load(path), **{"compact_weights": True, **kwargs})

    @classmethod
    def from_config(cls, cfg: SpiderConfig | None = None, seed: int = 0, **kwargs) -> SpiderMatcher:
        """Random initialisation of ``cfg`` (default: the released architecture): flax's default
        initialisers drawn with numpy (``models.params.init_leaves``), which needs no XLA compilation."""
        return cls(random_model(cfg or SpiderConfig(), seed=seed), **{"compact_weights": True, **kwargs})

    @classmethod
    def from_fixture_rule(cls, meta: dict | str | Path, **kwargs) -> SpiderMatcher:
        """The deterministic weights of a reference fixture; ``meta`` is its JSON (dict or path)."""
        from spider_jax.fixtures import fixture_model

        if not isinstance(meta, dict):
            meta = json.loads(Path(meta).read_text())
        return cls(fixture_model(meta), **{"compact_weights": True, **kwargs})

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

    def _run(self, batch: list, res: str) -> list[dict]:
        """Run the jitted passes on same-shape pairs; returns per-pair dicts of MatchResult's arrays."""
        stacked = self._to_device([np.stack(a) for a in zip(*batch)])
        out = _low_pass_jit(self.model, stacked[0], stacked[1])
        dense = _high_pass_jit(self.model, stacked[2], stacked[3], out) if res == "high" else out
        keys = ("warp_0to1", "certainty_0to1", "warp_1to0", "certainty_1to0")
        fields = {k: dense[k] for k in keys} | {k: out[k] for k in ("desc0", "desc1", "desc_conf0", "desc_conf1")}
        return [{k: v[i] for k, v in fields.items()} for i in range(len(batch))]

    def _to_device(self, arrays: list[np.ndarray], size: int | None = None) -> list[jax.Array]:
        """Batches on the default device, or padded to ``size`` (default: the batch) rounded up to the mesh
        size and split over the mesh. Padding repeats the last element (per-pair statistics: harmless)."""
        n = len(arrays[0])
        size = max(size or n, n)
        if self.mesh is not None:
            size += -size % self.mesh.size
        padded = [np.concatenate([a, np.repeat(a[-1:], size - n, 0)]) if size > n else a for a in arrays]
        if self.mesh is None:
            return [jnp.asarray(a) for a in padded]
        split = NamedSharding(self.mesh, PartitionSpec(DATA_AXIS))
        return [jax.device_put(a, split) for a in padded]

    def _with_crop_matches(self, result: MatchResult, big0: np.ndarray, big1: np.ndarray) -> MatchResult:
        """``result`` with the crop-pair descriptor matches of ``coarse_to_fine`` (module docstring)."""
        xy0, xy1, _ = self.descriptor_matches(result, subsample=8)
        s0, s1 = _desc_to_warp_scales(result)  # the warp lives on the fine images at high resolution
        shapes, p = (big0.shape[:2], big1.shape[:2]), self.model.cfg.patch_size
        cells0, cells1 = select_crop_pairs(*shapes, xy0 * s0, xy1 * s1, self.coarse_size, patch=p)
        if not len(cells0):
            return result
        n, outs = len(cells0), []
        for start in range(0, n, self.crop_batch):
            chunk = slice(start, min(start + self.crop_batch, n))
            crops = [np.stack([cut(big, c) for c in cells[chunk]]) for big, cells in ((big0, cells0), (big1, cells1))]
            m = len(crops[0])
            out = _crop_pass_jit(self.model, *self._to_device(crops, min(self.crop_batch, 1 << (m - 1).bit_length())))
            outs.append([np.asarray(v[:m]) for v in out])
        d0, q0, d1, q1 = (np.concatenate([o[k] for o in outs]) for k in range(4))
        m0, m1, conf = [], [], []
        for k in range(n):
            # Seeds in image 1's window, as the official ``fast_reciprocal_NNs(desc2, desc1, 8)``.
            x1, x0 = fast_reciprocal_nns(d1[k], d0[k], subsample=8)
            conf.append(np.minimum(q1[k][x1[:, 1], x1[:, 0]], q0[k][x0[:, 1], x0[:, 0]]))
            m0.append(x0 + cells0[k][:2])
            m1.append(x1 + cells1[k][:2])
        matches = tuple(np.concatenate(v).astype(np.float32) for v in (m0, m1, conf))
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
