"""SPIDER's parameters as data: the abstract model and its shape table, pure-dict helpers, storage dtypes
and random initialisation. The checkpoint module, the weight converter and the API build models
through these.

Two ways to get random weights, which draw *different* weights for the same seed:

* :func:`random_model` / :func:`init_leaves` (the product's path: ``SpiderMatcher.from_config``, the
  converter's initialised modules, the inference benchmark): flax's default initialisers drawn with
  numpy, one generator per parameter, concrete arrays and no XLA compilation;
* ``SPIDER(cfg, rngs=nnx.Rngs(seed))``, flax's own initialisation: traceable, so it is what builds a
  model under ``jax.eval_shape`` / ``jit`` (the trainer's ``build_model``, ahead-of-time compiles) and
  what tests of nnx itself use.

The abstract model is built with :class:`_KeyCounter` instead of ``nnx.Rngs`` (an ``nnx.Rngs`` draw under
a trace is slow in flax 0.12.8; docs/SCALING.md, "Measurements behind code choices"). Only shapes come
out of it, so the keys do not matter.
"""

from __future__ import annotations

import functools
import math
import types
import zlib
from collections.abc import Iterable, Mapping

import jax
import ml_dtypes
import numpy as np
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.models.spider import SPIDER

DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16)}
STACKS = (("backbone", "enc_blocks"), ("backbone", "dec_blocks"), ("backbone", "dec_blocks2"),
          ("warp_head", "embedding_decoder", "blocks"))  # fmt: skip
"""Modules whose blocks are stacked (:func:`spider_jax.models.layers.make_stack`, run with ``lax.scan``)."""


def path_name(path: tuple) -> str:
    """``'a/b/c'`` of a pure-dict path."""
    return "/".join(map(str, path))


def is_stacked(path: tuple) -> bool:
    """Whether pure-dict ``path`` is a stacked parameter (its leading axis is the block index)."""
    return any(path[: len(stack)] == stack for stack in STACKS)


class _KeyCounter:
    """Stand-in for ``nnx.Rngs`` while building the *abstract* model: the i-th ``params()`` draw is
    ``fold_in(key(0), i)`` with a Python counter, so no Variable is updated under the trace. SPIDER's
    layers only ever call ``rngs.params()``; anything else fails loudly here (AttributeError)."""

    def __init__(self):
        self._count, self._key = 0, None

    def params(self) -> jax.Array:
        if self._key is None:  # created inside the trace that uses it
            self._key = jax.random.key(0)
        self._count += 1
        return jax.random.fold_in(self._key, self._count)


def abstract_model(cfg: SpiderConfig):
    """``(graphdef, abstract_state)`` of SPIDER(cfg) without allocating any parameter (a fresh State)."""
    return nnx.split(nnx.eval_shape(lambda: SPIDER(cfg, rngs=_KeyCounter())))


def flatten(tree: Mapping, prefix: tuple = ()):
    """Yield ``(path, leaf)`` of a nested pure dict."""
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def nest(flat: Mapping[tuple, object]) -> dict:
    """The nested pure dict of ``path -> leaf`` (inverse of :func:`flatten`)."""
    tree: dict = {}
    for path, value in flat.items():
        node = tree
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = value
    return tree


@functools.lru_cache(maxsize=8)
def _structure(cfg: SpiderConfig) -> tuple[nnx.GraphDef, Mapping[tuple, jax.ShapeDtypeStruct]]:
    """Cached immutable parts of the abstract model: its graphdef and a read-only shape table."""
    graphdef, abstract = abstract_model(cfg)
    return graphdef, types.MappingProxyType(dict(flatten(nnx.to_pure_dict(abstract))))


def shape_table(cfg: SpiderConfig) -> Mapping[tuple, jax.ShapeDtypeStruct]:
    """Read-only ``pure-dict path -> ShapeDtypeStruct`` of every SPIDER(cfg) parameter (cached per cfg)."""
    return _structure(cfg)[1]


def merge(cfg: SpiderConfig, pure: dict) -> SPIDER:
    """SPIDER(cfg) made of the arrays of a complete pure dict (no copy; the graphdef knows each Variable type)."""
    return nnx.merge(_structure(cfg)[0], pure)


def storage_dtype(model_dtype: np.dtype, dtype: str | None) -> np.dtype:
    """Floating parameters take the requested storage dtype; the model's own dtype otherwise."""
    if dtype is None or not np.issubdtype(model_dtype, np.floating):
        return np.dtype(model_dtype)
    return DTYPES[dtype]


LeafDtypes = str | Mapping[tuple, np.dtype] | None
"""A storage dtype: one name for every floating parameter (``'float32'`` / ``'bfloat16'``), a
``path -> dtype`` mapping of the leaves stored otherwise than their model dtype
(:func:`inference_dtypes`), or ``None`` (the model's dtypes)."""


def leaf_dtype(path: tuple, model_dtype: np.dtype, dtype: LeafDtypes) -> np.dtype:
    """The storage dtype of parameter ``path`` (model dtype ``model_dtype``) under ``dtype`` (:data:`LeafDtypes`)."""
    if isinstance(dtype, Mapping):
        return np.dtype(dtype.get(path, model_dtype))
    return storage_dtype(model_dtype, dtype)


@functools.lru_cache(maxsize=16)
def inference_dtypes(cfg: SpiderConfig, precision: str) -> Mapping[tuple, np.dtype]:
    """``path -> bfloat16`` of every kernel that ``precision`` computes in bfloat16 (read-only, cached): the
    storage dtypes of inference-only weights (``policy.store_weights_in_compute_dtype``), known from the
    abstract model, so a model can be initialised or restored in them leaf by leaf. Every other parameter
    (biases, normalisation, the GP, the float32 parts of ``official``) keeps its model dtype."""
    from spider_jax.models.policy import bf16_kernel_paths  # policy imports the layers, not this module

    model = nnx.merge(_structure(cfg)[0], nest(dict(shape_table(cfg))))  # abstract leaves: nothing allocated
    return types.MappingProxyType(dict.fromkeys(sorted(bf16_kernel_paths(model, precision)), DTYPES["bfloat16"]))


_CHUNK = 1 << 20  # values drawn at once: a leaf's float64 draws never exceed 8 MB, whatever its size


def _lecun_normal(rng: np.random.Generator, shape: tuple, stacked: bool, dtype: np.dtype) -> np.ndarray:
    """flax's default kernel init (``variance_scaling(1, 'fan_in', 'truncated_normal')``) in numpy, written
    straight into ``dtype``: drawn in float64 chunks, each rounded to float32 (the model's dtype) and then to
    ``dtype``, so a bfloat16 leaf equals the float32 one cast to bfloat16. The values are those of one
    whole-array draw (a generator's stream does not depend on how it is split); values beyond two standard
    deviations are redrawn afterwards, in array order, as a whole-array draw would redraw them."""
    per_block = shape[1:] if stacked else shape
    fan_in = math.prod(per_block[:-1])  # HWIO / (in, out): every axis but the output one
    std = math.sqrt(1.0 / fan_in) / 0.87962566103423978
    out, far = np.empty(math.prod(shape), dtype), []
    for start in range(0, out.size, _CHUNK):
        x = rng.standard_normal(min(_CHUNK, out.size - start))
        far.append(np.flatnonzero(np.abs(x) > 2) + start)
        out[start : start + x.size] = (x * std).astype(np.float32)
    redo = np.concatenate(far) if far else np.zeros(0, np.int64)
    while redo.size:  # truncate at two standard deviations by redrawing
        x = rng.standard_normal(redo.size)
        ok = np.abs(x) <= 2
        out[redo[ok]] = (x[ok] * std).astype(np.float32)
        redo = redo[~ok]
    return out.reshape(shape)


_INIT = {  # leaf name -> initial value: the defaults of nnx.Linear / nnx.Conv / nnx.LayerNorm / BatchNorm
    "kernel": _lecun_normal,
    "bias": lambda rng, shape, stacked, dtype: np.zeros(shape, dtype),
    "scale": lambda rng, shape, stacked, dtype: np.ones(shape, dtype),
    "mean": lambda rng, shape, stacked, dtype: np.zeros(shape, dtype),
    "var": lambda rng, shape, stacked, dtype: np.ones(shape, dtype),
}


def init_leaf(cfg: SpiderConfig, path: tuple, *, seed: int = 0, dtype: LeafDtypes = None) -> np.ndarray:
    """A fresh initialisation of parameter ``path`` of SPIDER(cfg) in its storage dtype (:func:`leaf_dtype`).

    Draws flax's default initialiser with numpy, one generator per parameter (seeded by ``seed`` and the
    path), so no XLA compilation is needed (``SPIDER(cfg, rngs=nnx.Rngs(seed))`` compiles a
    truncated-normal draw per power of two of the kernel sizes: ``layers.lecun_normal_init``). Its value
    depends only on ``seed`` and ``path``; a bfloat16 leaf is the float32 one rounded to bfloat16, and no
    float32 copy of it is made.
    """
    want = shape_table(cfg)[path]
    if path[-1] not in _INIT:
        raise ValueError(f"no initialiser for {path_name(path)}: the model has a parameter kind this loader lacks")
    rng = np.random.default_rng([seed, zlib.crc32(path_name(path).encode())])
    return _INIT[path[-1]](rng, want.shape, is_stacked(path), leaf_dtype(path, want.dtype, dtype))


def init_leaves(cfg: SpiderConfig, paths: Iterable[tuple], *, seed: int = 0, dtype: LeafDtypes = None) -> dict:
    """:func:`init_leaf` of each of ``paths``, as a nested dict of numpy arrays (which do not depend on which
    other paths are asked for)."""
    return nest({path: init_leaf(cfg, path, seed=seed, dtype=dtype) for path in paths})


def model_from_pure_dict(cfg: SpiderConfig, pure: dict, *, seed: int = 0, dtype: LeafDtypes = None) -> SPIDER:
    """A concrete SPIDER(cfg) whose parameters come from ``pure``, each in its storage dtype under ``dtype``
    (:data:`LeafDtypes`); missing ones get :func:`init_leaf`. Leaf by leaf: each is cast (or drawn) and put
    on the device before the next, so the build holds the weights once, in their storage dtypes, plus one
    leaf in flight."""
    leaves = {}
    for path, value in flatten(pure):  # a given leaf keeps its own dtype unless ``dtype`` names another
        dt = leaf_dtype(path, value.dtype, dtype)
        leaves[path] = jax.device_put(value if value.dtype == dt else value.astype(dt))
    for path in shape_table(cfg):
        if path not in leaves:
            leaves[path] = jax.device_put(init_leaf(cfg, path, seed=seed, dtype=dtype))
    return merge(cfg, nest(leaves))


def random_model(cfg: SpiderConfig, *, seed: int = 0, dtype: LeafDtypes = None) -> SPIDER:
    """A concrete SPIDER(cfg) with random weights from ``seed``: every parameter from :func:`init_leaf`, in
    its storage dtype under ``dtype`` (``inference_dtypes(cfg, precision)``: the inference-only bfloat16
    kernels of a policy, made without a float32 copy).

    Not traceable (it builds numpy arrays); under ``jax.eval_shape`` / ``jit`` use
    ``SPIDER(cfg, rngs=nnx.Rngs(seed))``, which draws other weights (module docstring)."""
    return model_from_pure_dict(cfg, {}, seed=seed, dtype=dtype)
