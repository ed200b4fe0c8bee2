"""The inference passes of a SPIDER model (floor 4): the 512 pass in both orders, the ``res='high'`` warp
refinement and the descriptor heads on crop pairs, with the padding and the mesh placement of their batches.

:class:`spider_jax.api.SpiderMatcher` calls these on preprocessed images; ``python -m spider_jax.aot`` lowers
the same pure passes (:func:`low_pass`, :func:`high_pass`, :func:`crop_pass`) for a target without running
them. The passes are jitted once per process (:data:`low_pass_jit`, ...), so every matcher of the same
architecture and BatchNorm mode shares the compiled programs.

Encode once (calibration): :class:`ImageCache` keeps the per-image work of the 512 pass
(:meth:`SPIDER.per_image_keys`: the ViT encoder tokens, and the VGG trunks under ``'eval'`` BatchNorm) of
recent images, keyed by the preprocessed image's bytes, in a bounded LRU; :func:`dense_pass` with a cache
encodes each image of a batch that it does not hold (:func:`image_pass`, one image at a time) and runs the
per-pair rest (:func:`low_pass` with ``cached``) on the batch, with the same maths as without a cache.

Mesh: an optional 1-D ``'data'`` mesh (:func:`spider_jax.mesh.data_mesh`). :func:`place_model` replicates the
weights on it; :func:`put_batch` pads a batch to a multiple of its size by repeating the last pair (per-pair
BatchNorm statistics keep the padding from touching real pairs) and splits it over the devices.
"""

from __future__ import annotations

import collections
import hashlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spider_jax.matching.crops import cut, select_crop_pairs
from spider_jax.matching.dense import match_single
from spider_jax.matching.reciprocal import fast_reciprocal_nns
from spider_jax.mesh import DATA_AXIS, batch_sharding, replicated
from spider_jax.models.spider import SPIDER

DENSE_KEYS = ("warp_0to1", "certainty_0to1", "warp_1to0", "certainty_1to0")
DESC_KEYS = ("desc0", "desc1", "desc_conf0", "desc_conf1")


# ----------------------------------------------------------------------------------------------------------
# Pure passes (jit or lower them)
# ----------------------------------------------------------------------------------------------------------


def dense_warp(corresps: dict, cert16, inverse: bool):
    """``(warp, certainty)`` of one direction's per-scale outputs (``match_single`` with the 512 scale-16
    certainty ``cert16``)."""
    return match_single(corresps[1]["flow"], corresps[1]["certainty"], cert16, inverse=inverse)


def low_pass(model: SPIDER, img0, img1, cached=None) -> dict:
    """The 512 pass in both orders (:meth:`SPIDER.both_orders`) reduced to what matching needs: the dense warps
    and certainties of both directions (:data:`DENSE_KEYS`), the descriptors of both orders stacked on axis 1
    (:data:`DESC_KEYS`), and the scale-1 / scale-16 outputs :func:`high_pass` is seeded with.
    ``cached``: ``(c0, c1)``, :func:`image_pass` of ``img0`` and ``img1`` (then only the per-pair work runs)."""
    both = model.both_orders(img0, img1, cached=cached)
    c01, c10 = both.warp_0to1, both.warp_1to0
    out = {"cert16_0to1": c01[16]["certainty"], "cert16_1to0": c10[16]["certainty"]}
    out["warp_0to1"], out["certainty_0to1"] = dense_warp(c01, out["cert16_0to1"], False)
    out["warp_1to0"], out["certainty_1to0"] = dense_warp(c10, out["cert16_1to0"], True)
    out["low_0to1"] = {k: c01[1][k] for k in ("flow", "certainty")}
    out["low_1to0"] = {k: c10[1][k] for k in ("flow", "certainty")}
    for side, (a, b) in (("0", (both.desc0_0to1, both.desc0_1to0)), ("1", (both.desc1_0to1, both.desc1_1to0))):
        out["desc" + side] = jnp.stack([a["desc"], b["desc"]], axis=1)
        out["desc_conf" + side] = jnp.stack([a["desc_conf"], b["desc_conf"]], axis=1)
    return out


def high_pass(model: SPIDER, img0, img1, low: dict) -> dict:
    """The 1600 warp refinement seeded by :func:`low_pass`'s outputs ``low``; ``match_single`` with the 512
    scale-16 certainty. Returns :data:`DENSE_KEYS`."""
    c01, c10 = model.refine_highres(img0, img1, low["low_0to1"], low["low_1to0"])
    out = {}
    out["warp_0to1"], out["certainty_0to1"] = dense_warp(c01, low["cert16_0to1"], False)
    out["warp_1to0"], out["certainty_1to0"] = dense_warp(c10, low["cert16_1to0"], True)
    return out


def crop_pass(model: SPIDER, crops0, crops1):
    """Descriptor heads on crop pairs, one order: ``(desc0, conf0, desc1, conf1)``."""
    r0, r1 = model.descriptors(crops0, crops1)
    return r0["desc"], r0["desc_conf"], r1["desc"], r1["desc_conf"]


def image_pass(model: SPIDER, img, keys: tuple[str, ...]) -> dict:
    """The per-image work of :func:`low_pass` on its own: :meth:`SPIDER.encode`'s entries ``keys`` (a subset
    of :meth:`SPIDER.per_image_keys`) of ``img [B, H, W, 3]``, each image by itself."""
    heads = ("warp", "desc") if set(keys) - {"enc"} else ()
    e = model.encode(img, heads=heads)
    return {k: e[k] for k in keys}


# XLA:CPU computes bfloat16 dots and convolutions in float32, and its while-loop invariant code motion hoists
# the widening of each scanned stack's kernels out of the scan: a float32 copy of the encoder's and decoders'
# weights among the temporaries. Without the pass each block's kernels are widened inside the loop, at the same
# speed (measured in docs/PERFORMANCE.md, "bfloat16 weights and memory").
NO_LOOP_HOISTING = {"xla_disable_hlo_passes": "while-loop-invariant-code-motion"}


def compiler_options(model: SPIDER, backend: str | None = None) -> dict | None:
    """The XLA options the passes of ``model`` compile with on ``backend`` (default: jax's):
    :data:`NO_LOOP_HOISTING` where its backbone (the scanned stacks) computes in bfloat16 on XLA:CPU, else
    ``None`` (XLA's defaults)."""
    if (backend or jax.default_backend()) != "cpu":
        return None
    bf16 = any(isinstance(m, nnx.Linear) and m.dtype == jnp.bfloat16 for _, m in nnx.iter_graph(model.backbone))
    return NO_LOOP_HOISTING if bf16 else None


# A long compile leaves freed compiler memory in glibc's heap, which the run then stacks its own memory on;
# trimming the heap between compile and run lowers the peak (docs/PERFORMANCE.md, "Compile residue is given
# back before the run"). Compiles longer than this many seconds are followed by a trim; small programs are left
# alone (a trimmed heap is faulted in again by the next allocations).
TRIM_AFTER_COMPILE_S = 5.0
_trims = {"count": 0}


def _trim_heap() -> bool:
    """Give glibc's free heap pages back to the system (``malloc_trim(0)``); ``False`` where there is no glibc."""
    try:
        import ctypes

        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # musl, macOS, Windows: nothing to trim
        return False
    trim(0)
    _trims["count"] += 1
    return True


def _after_compile(event: str, duration_secs: float, **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration" and duration_secs >= TRIM_AFTER_COMPILE_S:
        _trim_heap()


def install_compile_trim() -> None:
    """Trim the heap after every backend compile that took :data:`TRIM_AFTER_COMPILE_S` or more, before its
    program first runs (a ``jax.monitoring`` listener, once per process; the passes below install it)."""
    from jax import monitoring

    if not _trims.get("installed"):
        monitoring.register_event_duration_secs_listener(_after_compile)
        _trims["installed"] = True


class Pass:
    """A pass jitted once per process as ``jax.jit`` over the model's ``(graphdef, state)``: the compiled
    program's outputs are the pass's only. (``nnx.jit`` would also return the model's whole state, to carry
    updates back: 2.65 GB of weights copied to new buffers on every call of the released model, seconds on
    a CPU; inference updates nothing, BatchNorm ``'train'`` statistics included, which are not written back.)
    Two programs, one per :func:`compiler_options` choice; a call takes the one its model needs.
    ``static``: positions of static arguments (model = 0)."""

    def __init__(self, fn, static: tuple[int, ...] = ()):
        merged = lambda graphdef, state, *args: fn(nnx.merge(graphdef, state), *args)  # noqa: E731
        statics = (0, *(i + 1 for i in static))
        self.hoisted = jax.jit(merged, static_argnums=statics)
        self.unhoisted = jax.jit(merged, static_argnums=statics, compiler_options=NO_LOOP_HOISTING)
        install_compile_trim()

    def jitted(self, model: SPIDER):
        """The jitted function (over ``(graphdef, state, *args)``) that ``model``'s calls run."""
        return self.hoisted if compiler_options(model) is None else self.unhoisted

    def __call__(self, model: SPIDER, *args):
        return self.jitted(model)(*nnx.split(model), *args)

    def lower(self, model: SPIDER, *args):
        """The lowered program a call with these arguments runs (``.compile()`` applies its options)."""
        return self.jitted(model).lower(*nnx.split(model), *args)


low_pass_jit = Pass(low_pass)
image_pass_jit = Pass(image_pass, static=(2,))
high_pass_jit = Pass(high_pass)
crop_pass_jit = Pass(crop_pass)


# ----------------------------------------------------------------------------------------------------------
# Placement and padding
# ----------------------------------------------------------------------------------------------------------


def place_model(model: SPIDER, mesh: jax.sharding.Mesh | None) -> None:
    """Replicate ``model``'s weights on a 1-D ``'data'`` ``mesh`` (nothing for ``None``); the descriptor heads
    then step through each device's own pairs (``head_group``)."""
    if mesh is None:
        return
    if mesh.axis_names != (DATA_AXIS,):
        raise ValueError(f"the matcher's mesh must have the single axis {DATA_AXIS!r}, got {mesh.axis_names}")
    nnx.update(model, jax.device_put(nnx.state(model), replicated(mesh)))
    model.head_group = mesh.size


def put_batch(arrays: list[np.ndarray], mesh: jax.sharding.Mesh | None = None, size: int | None = None):
    """Batches on the default device, or padded to ``size`` (default: the batch) rounded up to the mesh size
    and split over ``mesh``. Padding repeats the last element (per-pair statistics: harmless)."""
    n = len(arrays[0])
    size = max(size or n, n)
    if mesh is not None:
        size += -size % mesh.size
    padded = [np.concatenate([a, np.repeat(a[-1:], size - n, 0)]) if size > n else a for a in arrays]
    if mesh is None:
        return [jnp.asarray(a) for a in padded]
    return [jax.device_put(a, batch_sharding(mesh)) for a in padded]


# ----------------------------------------------------------------------------------------------------------
# Runs on host batches
# ----------------------------------------------------------------------------------------------------------


def put_cached(entries: list[dict], mesh: jax.sharding.Mesh | None = None):
    """Per-image :func:`image_pass` entries (each of batch 1) as one batch, padded and split as
    :func:`put_batch` pads and splits the images they belong to."""
    size = len(entries) + (-len(entries) % mesh.size if mesh is not None else 0)
    entries = entries + [entries[-1]] * (size - len(entries))
    tree = jax.tree.map(lambda *xs: jnp.concatenate(xs), *entries)
    return tree if mesh is None else jax.device_put(tree, batch_sharding(mesh))


def dense_pass(model: SPIDER, arrays: list[np.ndarray], mesh=None, cache: ImageCache | None = None) -> dict:
    """The dense outputs of a batch of same-shape pairs: ``arrays`` = ``[img0_512, img1_512]`` (low) or
    ``[img0_512, img1_512, img0_1600, img1_1600]`` (high, warps refined at the fine size); returns the
    batched :data:`DENSE_KEYS` and :data:`DESC_KEYS` arrays (padding rows included). ``cache``: the 512
    pass's per-image work comes from it (:class:`ImageCache`), each image encoded once while it holds it."""
    batch = put_batch(arrays, mesh)
    cached = None
    if cache is not None:
        cached = tuple(put_cached([cache.get(model, img) for img in side], mesh) for side in arrays[:2])
    out = low_pass_jit(model, batch[0], batch[1], cached)
    dense = high_pass_jit(model, batch[2], batch[3], out) if len(batch) == 4 else out
    return {k: dense[k] for k in DENSE_KEYS} | {k: out[k] for k in DESC_KEYS}


DEFAULT_CACHE_BYTES = 1 << 30


class ImageCache:
    """A bounded LRU of per-image work (:func:`image_pass`), so that an image shared by many pairs is encoded
    once while the cache holds it.

    Keyed by the SHA-1 of the preprocessed image (its bytes, shape and dtype), so an entry is only ever
    reused for the very same model input (an image file shared by many pairs resizes to the same bytes).
    Bounded by ``max_bytes`` (default :data:`DEFAULT_CACHE_BYTES`, 1 GiB) and optionally ``max_images``;
    the newest entry is always kept. What an entry weighs depends on the image size and the BatchNorm
    mode (:meth:`entry_bytes`): at 384x512 with the released architecture the encoder tokens alone are 3
    MiB (``'official'``: 341 images per GiB), with the VGG trunks and the warp head's projections
    (``'eval'``) 220 MiB (4 images per GiB). The key also holds the model's identity and its per-image
    keys (which follow its BatchNorm mode).

    ``encodes`` and ``hits`` count the images computed and the ones served from the cache.
    """

    def __init__(self, max_bytes: int | None = DEFAULT_CACHE_BYTES, max_images: int | None = None):
        self.max_bytes, self.max_images = max_bytes, max_images
        self._lru: collections.OrderedDict = collections.OrderedDict()
        self.nbytes, self.encodes, self.hits = 0, 0, 0

    def __len__(self) -> int:
        return len(self._lru)

    @staticmethod
    def key(img: np.ndarray) -> str:
        img = np.ascontiguousarray(img)
        return hashlib.sha1(f"{img.shape}{img.dtype}".encode() + img.tobytes()).hexdigest()

    @staticmethod
    def entry_bytes(model: SPIDER, hw: tuple[int, int]) -> int:
        """Bytes of one entry for an ``H x W`` model input (from the shapes alone, nothing runs)."""
        keys = model.per_image_keys()
        img = jax.ShapeDtypeStruct((1, *hw, 3), jnp.float32)
        shapes = nnx.eval_shape(lambda m, x: image_pass(m, x, keys), model, img)
        return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(shapes))

    def capacity(self, model: SPIDER, hw: tuple[int, int]) -> int:
        """How many entries of ``H x W`` inputs the cache holds (at least 1)."""
        n = self.max_bytes // self.entry_bytes(model, hw) if self.max_bytes else 1 << 30
        return max(1, min(n, self.max_images or n))

    def get(self, model: SPIDER, img: np.ndarray) -> dict:
        """:func:`image_pass` of one ``[H, W, 3]`` image, from the cache or computed (and kept)."""
        keys = model.per_image_keys()
        k = (self.key(img), id(model), keys)
        if k in self._lru:
            self._lru.move_to_end(k)
            self.hits += 1
            return self._lru[k][0]
        entry = image_pass_jit(model, jnp.asarray(img)[None], keys)
        size = sum(leaf.nbytes for leaf in jax.tree.leaves(entry))
        self._lru[k] = (entry, size)
        self.nbytes += size
        self.encodes += 1
        while len(self._lru) > 1 and (
            (self.max_bytes is not None and self.nbytes > self.max_bytes)
            or (self.max_images is not None and len(self._lru) > self.max_images)
        ):
            self.nbytes -= self._lru.popitem(last=False)[1][1]
        return entry


def crop_descriptors(model: SPIDER, crops0: np.ndarray, crops1: np.ndarray, mesh=None, crop_batch: int = 16):
    """:func:`crop_pass` over ``[n, h, w, 3]`` crop pairs in chunks of ``crop_batch`` (each padded to a power
    of two, at most ``crop_batch``): numpy ``(desc0, conf0, desc1, conf1)``."""
    n, outs = len(crops0), []
    for start in range(0, n, crop_batch):
        chunk = [c[start : start + crop_batch] for c in (crops0, crops1)]
        m = len(chunk[0])
        out = crop_pass_jit(model, *put_batch(chunk, mesh, min(crop_batch, 1 << (m - 1).bit_length())))
        outs.append([np.asarray(v[:m]) for v in out])
    return tuple(np.concatenate([o[k] for o in outs]) for k in range(4))


def crop_pair_matches(model: SPIDER, big0, big1, xy0, xy1, coarse_size: int, mesh=None, crop_batch: int = 16):
    """The descriptor matches of ``coarse_to_fine`` (``spider/inference.py``) on fine images ``big0``/``big1``
    seeded by coarse descriptor matches ``xy0``/``xy1`` in the fine images' pixels: window pairs
    (:func:`~spider_jax.matching.crops.select_crop_pairs`), the descriptor heads on each, one reciprocal-NN
    pass per pair (stride 8, seeds in image 1's window, ``conf = min`` of the two confidences).

    Returns ``((xy0 [M, 2], xy1 [M, 2], conf [M]) float32, n_pairs)``, or ``(None, 0)`` without a window pair.
    """
    shapes, p = (big0.shape[:2], big1.shape[:2]), model.cfg.patch_size
    cells0, cells1 = select_crop_pairs(*shapes, xy0, xy1, coarse_size, patch=p)
    if not len(cells0):
        return None, 0
    crops = [np.stack([cut(big, c) for c in cells]) for big, cells in ((big0, cells0), (big1, cells1))]
    d0, q0, d1, q1 = crop_descriptors(model, *crops, mesh, crop_batch)
    m0, m1, conf = [], [], []
    for k in range(len(cells0)):
        # Seeds in image 1's window, as the official ``fast_reciprocal_NNs(desc2, desc1, 8)``.
        x1, x0 = fast_reciprocal_nns(d1[k], d0[k], subsample=8)
        conf.append(np.minimum(q1[k][x1[:, 1], x1[:, 0]], q0[k][x0[:, 1], x0[:, 0]]))
        m0.append(x0 + cells0[k][:2])
        m1.append(x1 + cells1[k][:2])
    return tuple(np.concatenate(v).astype(np.float32) for v in (m0, m1, conf)), len(cells0)


def desc_to_warp_scales(warp_shape0, warp_shape1, desc_shape0, desc_shape1):
    """Per-axis ``(x, y)`` factors from descriptor pixels (512) to warp pixels, for image 0 and image 1."""
    (hw0, ww0), (hw1, ww1), (hd0, wd0), (hd1, wd1) = warp_shape0, warp_shape1, desc_shape0, desc_shape1
    return np.array([ww0 / wd0, hw0 / hd0], np.float32), np.array([ww1 / wd1, hw1 / hd1], np.float32)
