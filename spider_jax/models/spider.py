"""The assembled SPIDER model: backbone + two VGG19-BN trunks + warp head + two descriptor heads.

``model(img0, img1)`` runs one order; ``model.both_orders(img0, img1)`` is the official inference in both
orders (``two_symmetric_inference``, ``spider/inference.py``) done with less work: each image is
encoded once (ViT encoder, both VGG trunks, and the warp-head projections of the VGG levels), and when
both images have the same size the two orders run as one batch through the decoders and heads.

Images are ``[B, H, W, 3]`` float arrays in ``[-1, 1]`` (``(x / 255 - 0.5) / 0.5``), ``H`` and ``W``
multiples of 16. Outputs are NHWC; flows are normalized ``(x, y)`` coordinates in the other image.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.models.backbone import Backbone, features16
from spider_jax.models.desc_head import DescriptorHead
from spider_jax.models.layers import BatchNorm, set_bn_mode
from spider_jax.models.vgg import VGG19BN
from spider_jax.models.warp_head import WarpHead

FINE_SCALES = (1, 2, 4, 8)
HEADS = ("warp", "desc")  # the warp head (on cnn1) and the descriptor heads (on cnn2)


def check_images(img0, img1, patch: int = 16) -> None:
    """Validate a pair of image batches before any tracing; raises ``ValueError`` naming the problem."""
    for name, img in (("image0", img0), ("image1", img1)):
        shape = getattr(img, "shape", None)
        if shape is None or len(shape) != 4:
            raise ValueError(f"{name} must be a [B, H, W, 3] array, got shape {shape}")
        if shape[-1] != 3:
            raise ValueError(f"{name} must have 3 channels (RGB, channels last), got shape {tuple(shape)}")
        if not jnp.issubdtype(img.dtype, jnp.floating):
            raise ValueError(
                f"{name} must be floating point in [-1, 1] (got {img.dtype}); "
                "use spider_jax.preprocess to load and normalise uint8 images"
            )
        if shape[1] % patch or shape[2] % patch:
            raise ValueError(f"{name}: H and W must be multiples of {patch}, got {shape[1]}x{shape[2]}")
    if img0.shape[0] != img1.shape[0]:
        raise ValueError(f"batch sizes differ: image0 has {img0.shape[0]}, image1 has {img1.shape[0]}")


class BothOrders(NamedTuple):
    """Both orders of a pair (:meth:`SPIDER.both_orders`); a pytree, so it passes through ``jax.jit``.

    ``warp_*`` are per-scale dicts ``{s: {'flow', 'certainty', ...}}`` of the warp head; the ``desc*`` fields
    are ``{'desc', 'desc_conf', ...}`` of a descriptor head, named by image and order. In an ordered pair
    ``head1`` describes its first image and ``head2`` its second, so ``desc0_0to1`` and ``desc1_1to0`` are
    ``head1``'s, ``desc1_0to1`` and ``desc0_1to0`` ``head2``'s.
    """

    warp_0to1: dict  # order (0, 1): where image 0's pixels land in image 1
    warp_1to0: dict  # order (1, 0): where image 1's pixels land in image 0
    desc0_0to1: dict  # head1 on image 0, order (0, 1)
    desc1_0to1: dict  # head2 on image 1, order (0, 1)
    desc1_1to0: dict  # head1 on image 1, order (1, 0)
    desc0_1to0: dict  # head2 on image 0, order (1, 0)
    encodings: tuple  # (e0, e1): :meth:`SPIDER.encode` of image 0 and image 1
    orders: tuple  # the :meth:`SPIDER._order` dicts: one batched [order (0, 1); order (1, 0)], or one per order


def swap_halves(x):
    """``[x_0; x_1] -> [x_1; x_0]`` along the batch axis (pytree-wise)."""
    return jax.tree.map(lambda v: jnp.concatenate(jnp.split(v, 2)[::-1]), x)


def _half(x, i: int):
    """Half ``i`` of ``[x_0; x_1]`` along the batch axis (pytree-wise)."""
    return jax.tree.map(lambda v: jnp.split(v, 2)[i], x)


def micro_batches(batch, n: int):
    """``batch`` (leading axis ``B``) as ``n`` micro-batches stacked on a new leading axis: micro-batch ``k``
    holds rows ``k, k + n, k + 2n, ...``. With the rows split over ``D`` devices in ``D`` contiguous blocks
    (``sharding.batch_sharding``) and ``B`` a multiple of ``n * D``, every device keeps its own rows: the split
    moves no data between devices. Training splits its batch with it (``grad_accum``), the descriptor heads
    their images (:func:`_run_head`); :func:`merge_micro_batches` is its inverse."""

    def split(x):
        if x.shape[0] % n:
            raise ValueError(f"a batch of {x.shape[0]} pairs cannot be split into {n} equal micro-batches")
        return jnp.swapaxes(x.reshape(x.shape[0] // n, n, *x.shape[1:]), 0, 1)

    return jax.tree.map(split, batch)


def merge_micro_batches(stacked):
    """Inverse of :func:`micro_batches`: ``[n, B / n, ...]`` back to ``[B, ...]`` in the original row order."""
    return jax.tree.map(lambda y: jnp.swapaxes(y, 0, 1).reshape(-1, *y.shape[2:]), stacked)


def _run_head(head: DescriptorHead, pyramid: dict, collect: bool, group: int = 1) -> dict:
    """``head(pyramid)``; outside training, ``group`` images at a time (``lax.map``) with only ``desc``
    and ``desc_conf`` kept, unless ``collect`` asks for every stage's map.

    The head's full-resolution stages dominate inference memory (docs/SCALING.md, "Configs"): run image by
    image, the both-orders pass holds one image's instead of four.
    Outside ``'train'`` BatchNorm the result is the same (``'eval'`` uses running statistics,
    ``'official'`` statistics per image); training batches keep batch statistics and run batched.

    ``group`` is :attr:`SPIDER.head_group`: with the batch split over ``D`` devices in contiguous blocks,
    ``group = D`` makes step ``k`` take row ``k`` of every device's block (rows ``k, k + n/D, ...``), so
    every device works on its own images and nothing is gathered; with ``group = 1`` on a mesh every step
    would gather one image to all devices.
    """
    n = jax.tree.leaves(pyramid)[0].shape[0]
    training = any(isinstance(m, BatchNorm) and m.mode == "train" for _, m in nnx.iter_graph(head))
    if collect or training or n <= group or n % group:
        return head(pyramid)
    graphdef, state = nnx.split(head)
    steps = n // group

    def chunk(p):
        # copy: a merge without it reuses the caller's Variable objects, which belong to the trace outside
        # ``lax.map``; a remat unit of the head (``nnx.remat`` writes its state back) may not mutate them
        res = nnx.merge(graphdef, state, copy=True)(p)
        return {k: res[k] for k in ("desc", "desc_conf")}

    # step k: rows k, k + steps, ... (row k of every device's block of ``steps`` rows)
    return merge_micro_batches(jax.lax.map(chunk, micro_batches(pyramid, steps)))


class SPIDER(nnx.Module):
    def __init__(self, cfg: SpiderConfig | None = None, *, rngs: nnx.Rngs):
        self.cfg = cfg = cfg or SpiderConfig()
        self.backbone = Backbone(cfg, rngs=rngs)
        self.cnn1 = VGG19BN(cfg.vgg_widths, rngs=rngs)
        self.cnn2 = VGG19BN(cfg.vgg_widths, rngs=rngs)
        self.warp_head = WarpHead(cfg, rngs=rngs)
        self.head1 = DescriptorHead(cfg, rngs=rngs)
        self.head2 = DescriptorHead(cfg, rngs=rngs)
        # Images per step of the descriptor heads outside training (``_run_head``): 1 on one device; the
        # device count when the batch is split over a data mesh (``SpiderMatcher(mesh=...)`` sets it).
        self.head_group = 1

    def set_bn_mode(self, mode: str) -> None:
        """``'official'`` (default: per-call statistics, as the released evaluation), ``'eval'``
        (running statistics) or ``'train'`` (see :class:`spider_jax.models.layers.BatchNorm`)."""
        set_bn_mode(self, mode)

    # -- per-image work -------------------------------------------------------------------------
    def per_image_keys(self) -> tuple[str, ...]:
        """The :meth:`encode` entries that depend on their own image only, whatever image it is paired with
        (what :meth:`encode`'s ``cached`` may hold): the ViT encoder's ``'enc'`` always; the VGG trunks
        (``'vgg_warp'``, ``'warp_proj'``, ``'vgg_desc'``) only when their BatchNorms use running statistics
        (``'eval'``): in ``'official'`` mode a same-size pair pools their statistics over both images."""
        bns = [m for trunk in (self.cnn1, self.cnn2) for _, m in nnx.iter_graph(trunk) if isinstance(m, BatchNorm)]
        vgg = ("vgg_warp", "warp_proj", "vgg_desc") if all(m.mode == "eval" for m in bns) else ()
        return ("enc", *vgg)

    # size: the pass's own options plus ``cached`` (per-image entries computed once, :meth:`per_image_keys`)
    def encode(
        self, img, *, groups: int = 1, collect: bool = False, heads: tuple[str, ...] = HEADS, cached: dict | None = None
    ) -> dict:
        """Everything that depends on one image only: the ViT encoder, and for each of ``heads`` its VGG
        trunk (``'warp'``: ``cnn1`` and the warp head's per-level projections; ``'desc'``: ``cnn2``).

        ``groups = 2`` when ``img`` stacks ``[images0; images1]`` of the same size, so that official-mode
        BatchNorm in the VGG trunks pools each pair, as the released code does.
        ``cached``: entries of an earlier ``encode`` of the same images (a subset of :meth:`per_image_keys`),
        used instead of recomputing them (``collect`` must then be off).
        """
        p, cached = self.cfg.patch_size, cached or {}
        if cached and collect:
            raise ValueError("encode: collect needs every stage run, not cached entries")
        enc = {"out": cached["enc"], "patch_tokens": None, "blocks": None} if "enc" in cached else None
        enc = enc or self.backbone.encode(img, collect=collect)
        out = {
            "grid": (img.shape[1] // p, img.shape[2] // p),
            "enc": enc["out"],
            "patch_tokens": enc["patch_tokens"],
            "enc_blocks": enc["blocks"],
        }
        if "warp" in heads:
            out["vgg_warp"] = cached["vgg_warp"] if "vgg_warp" in cached else self.cnn1(img, groups)
            if "warp_proj" in cached:
                out["warp_proj"] = cached["warp_proj"]
            else:
                out["warp_proj"] = {s: self.warp_head.project(s, f) for s, f in zip(FINE_SCALES, out["vgg_warp"])}
        if "desc" in heads:
            out["vgg_desc"] = cached["vgg_desc"] if "vgg_desc" in cached else self.cnn2(img, groups)
        return out

    def _encode_pair(self, img0, img1, collect: bool, heads: tuple[str, ...] = HEADS, cached=None):
        """Encode both images, batched when they have the same size. Returns ``(e0, e1, e_both)``.
        ``cached``: ``(c0, c1)``, :meth:`encode`'s ``cached`` of each side."""
        c0, c1 = cached or ({}, {})
        if img0.shape == img1.shape:
            c = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), c0, c1)
            both = self.encode(jnp.concatenate([img0, img1]), groups=2, collect=collect, heads=heads, cached=c)
            grid = both.pop("grid")
            e0, e1 = _half(both, 0), _half(both, 1)
            for e in (e0, e1, both):
                e["grid"] = grid
            if collect:  # per-block outputs are stacked [depth, 2B, ...]: split the batch axis
                e0["enc_blocks"], e1["enc_blocks"] = jnp.split(both["enc_blocks"], 2, axis=1)
            return e0, e1, both
        e0 = self.encode(img0, collect=collect, heads=heads, cached=c0)
        return e0, self.encode(img1, collect=collect, heads=heads, cached=c1), None

    # -- per-order work -------------------------------------------------------------------------
    def _order(self, e0: dict, e1: dict, *, collect: bool = False, heads: tuple[str, ...] = HEADS) -> dict:
        """Decoders + ``heads`` for one ordered pair (view 0, view 1); ``e0``/``e1`` are :meth:`encode`
        outputs of its first and second image.

        Returns ``{'decoder', 'feat16': (view 0, view 1)}`` plus, for ``'warp'``, ``'corresps'`` (the warp
        view 0 → view 1, per scale) and ``'warp_proj'``, and for ``'desc'``, ``'desc_view0'`` (``head1`` on
        view 0) and ``'desc_view1'`` (``head2`` on view 1).
        """
        dec = self.backbone.decode(e0["enc"], e1["enc"], e0["grid"], e1["grid"], collect=collect)
        d0, d1 = dec["out"]
        f0, f1 = features16(e0["enc"], d0, e0["grid"]), features16(e1["enc"], d1, e1["grid"])
        out = {"decoder": dec, "feat16": (f0, f1)}
        if "warp" in heads:
            p0 = {**e0["warp_proj"], 16: self.warp_head.project(16, f0)}
            p1 = {**e1["warp_proj"], 16: self.warp_head.project(16, f1)}
            out.update(corresps=self.warp_head.decode(p0, p1), warp_proj=(p0, p1))
        if "desc" in heads:
            p0, p1 = ({**dict(zip(FINE_SCALES, e["vgg_desc"])), 16: f} for e, f in ((e0, f0), (e1, f1)))
            out["desc_view0"] = _run_head(self.head1, p0, collect, self.head_group)
            out["desc_view1"] = _run_head(self.head2, p1, collect, self.head_group)
        return out

    def __call__(self, img0, img1, *, collect: bool = False) -> dict:
        """One order (0 → 1): :meth:`_order`'s dict (``'corresps'``: warp 0 → 1, ``'desc_view0'``:
        ``head1(img0)``, ``'desc_view1'``: ``head2(img1)``) plus ``'encodings'`` ``(e0, e1)``."""
        check_images(img0, img1, self.cfg.patch_size)
        e0, e1, _ = self._encode_pair(img0, img1, collect)
        out = self._order(e0, e1, collect=collect)
        out["encodings"] = (e0, e1)
        return out

    # size: the pass's options plus ``cached`` (see :meth:`both_orders`)
    def both_orders_stacked(
        self, img0, img1, *, heads: tuple[str, ...] = HEADS, collect: bool = False, cached=None
    ) -> dict:
        """Both orders of same-size pairs as one batch of ``2B`` ordered pairs ``[(0 → 1); (1 → 0)]``, each
        image encoded once: the pass :meth:`both_orders` splits, and the one training computes its losses on.

        Returns :meth:`_order`'s dict for ``heads`` (``'corresps'``: the warp view 0 → view 1 of every ordered
        pair, ``'desc_view0'``: ``head1`` on view 0, ``'desc_view1'``: ``head2`` on view 1; view 0 is
        ``[img0; img1]``) plus ``'encodings'`` ``(e0, e1, e_both)``.
        """
        check_images(img0, img1, self.cfg.patch_size)
        if img0.shape != img1.shape:
            raise ValueError(f"both_orders_stacked needs same-size images, got {img0.shape} and {img1.shape}")
        e0, e1, both = self._encode_pair(img0, img1, collect, heads, cached)
        swapped = swap_halves({k: v for k, v in both.items() if k not in ("grid", "enc_blocks")})
        swapped["grid"] = both["grid"]
        out = self._order(both, swapped, collect=collect, heads=heads)
        out["encodings"] = (e0, e1, both)
        return out

    def both_orders(self, img0, img1, *, collect: bool = False, cached=None) -> BothOrders:
        """Both orders, as the official ``two_symmetric_inference``; see :class:`BothOrders`.

        ``cached``: ``(c0, c1)``, per-image entries (:meth:`per_image_keys`) of ``img0`` and ``img1`` from an
        earlier :meth:`encode` of each image on its own, used instead of recomputing them (calibration encodes
        an image once for all its pairs, :mod:`spider_jax.inference`)."""
        check_images(img0, img1, self.cfg.patch_size)
        if img0.shape == img1.shape:  # same size: both orders as one batch [order (0, 1); order (1, 0)]
            o = self.both_orders_stacked(img0, img1, collect=collect, cached=cached)
            e0, e1, _ = o.pop("encodings")
            return BothOrders(
                warp_0to1=_half(o["corresps"], 0),
                warp_1to0=_half(o["corresps"], 1),
                desc0_0to1=_half(o["desc_view0"], 0),
                desc1_0to1=_half(o["desc_view1"], 0),
                desc1_1to0=_half(o["desc_view0"], 1),
                desc0_1to0=_half(o["desc_view1"], 1),
                encodings=(e0, e1),
                orders=(o,),
            )
        e0, e1, _ = self._encode_pair(img0, img1, collect, cached=cached)
        o01, o10 = self._order(e0, e1, collect=collect), self._order(e1, e0, collect=collect)
        return BothOrders(
            warp_0to1=o01["corresps"],
            warp_1to0=o10["corresps"],
            desc0_0to1=o01["desc_view0"],
            desc1_0to1=o01["desc_view1"],
            desc1_1to0=o10["desc_view0"],
            desc0_1to0=o10["desc_view1"],
            encodings=(e0, e1),
            orders=(o01, o10),
        )

    def descriptors(self, img0, img1) -> tuple[dict, dict]:
        """Descriptor heads only, one order (the official ``onlyfm_forward``, run on the high-resolution
        crop pairs): ``(head1(img0), head2(img1))`` of the order (0, 1), each ``{'desc', 'desc_conf', ...}``.

        No warp head and no ``cnn1``. Official-mode BatchNorm statistics are per pair, as in
        :meth:`encode` (the released code pools them over its whole batch of crops instead)."""
        check_images(img0, img1, self.cfg.patch_size)
        e0, e1, _ = self._encode_pair(img0, img1, False, heads=("desc",))
        out = self._order(e0, e1, heads=("desc",))
        return out["desc_view0"], out["desc_view1"]

    def refine_highres(self, img0, img1, low_0to1: dict, low_1to0: dict) -> tuple[dict, dict]:
        """High-resolution warp refinement (the official ``two_symmetric_inference_upsample``): ``cnn1`` on the
        large images, refiners 8→1 seeded by a low-resolution pass's scale-1 ``{'flow', 'certainty'}`` in each
        direction."""
        check_images(img0, img1, self.cfg.patch_size)
        if img0.shape == img1.shape:
            feats = self.cnn1(jnp.concatenate([img0, img1]), 2)
            p = {s: self.warp_head.project(s, f) for s, f in zip(FINE_SCALES, feats)}
            p0, p1 = _half(p, 0), _half(p, 1)
        else:
            p0, p1 = (
                {s: self.warp_head.project(s, f) for s, f in zip(FINE_SCALES, self.cnn1(img))} for img in (img0, img1)
            )
        return self.warp_head.decode(p0, p1, init=low_0to1), self.warp_head.decode(p1, p0, init=low_1to0)
