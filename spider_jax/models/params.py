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


def _lecun_normal(rng: np.random.Generator, shape: tuple, stacked: bool) -> np.ndarray:
    """flax's default kernel init (``variance_scaling(1, 'fan_in', 'truncated_normal')``) in numpy."""
    per_block = shape[1:] if stacked else shape
    fan_in = math.prod(per_block[:-1])  # HWIO / (in, out): every axis but the output one
    x = rng.standard_normal(shape)
    while (out := np.abs(x) > 2).any():  # truncate at two standard deviations by redrawing
        x[out] = rng.standard_normal(int(out.sum()))
    return x * (math.sqrt(1.0 / fan_in) / 0.87962566103423978)


_INIT = {  # leaf name -> initial value: the defaults of nnx.Linear / nnx.Conv / nnx.LayerNorm / BatchNorm
    "kernel": _lecun_normal,
    "bias": lambda rng, shape, stacked: np.zeros(shape),
    "scale": lambda rng, shape, stacked: np.ones(shape),
    "mean": lambda rng, shape, stacked: np.zeros(shape),
    "var": lambda rng, shape, stacked: np.ones(shape),
}


def init_leaves(cfg: SpiderConfig, paths: Iterable[tuple], *, seed: int = 0, dtype: str | None = None) -> dict:
    """A fresh initialisation of the parameters ``paths`` of SPIDER(cfg), as a nested dict of numpy arrays.

    Draws flax's default initialisers with numpy, one generator per parameter (seeded by ``seed`` and
    the path), so no XLA compilation is needed (``SPIDER(cfg, rngs=nnx.Rngs(seed))`` compiles a
    truncated-normal kernel per distinct shape). A parameter's value depends only on ``seed`` and its
    path, not on which other paths are asked for.
    """
    table, out = shape_table(cfg), {}
    for path in paths:
        want = table[path]
        if path[-1] not in _INIT:
            raise ValueError(f"no initialiser for {path_name(path)}: the model has a parameter kind this loader lacks")
        rng = np.random.default_rng([seed, zlib.crc32(path_name(path).encode())])
        value = _INIT[path[-1]](rng, want.shape, is_stacked(path))
        out[path] = value.astype(storage_dtype(want.dtype, dtype))
    return nest(out)


def model_from_pure_dict(cfg: SpiderConfig, pure: dict, *, seed: int = 0) -> SPIDER:
    """A concrete SPIDER(cfg) whose parameters come from ``pure``; missing ones get :func:`init_leaves`."""
    have = dict(flatten(pure))
    missing = [p for p in shape_table(cfg) if p not in have]
    leaves = {**have, **dict(flatten(init_leaves(cfg, missing, seed=seed)))}
    return merge(cfg, jax.device_put(nest(leaves)))


def random_model(cfg: SpiderConfig, *, seed: int = 0) -> SPIDER:
    """A concrete SPIDER(cfg) with random weights from ``seed``: every parameter from :func:`init_leaves`.

    Not traceable (it builds numpy arrays); under ``jax.eval_shape`` / ``jit`` use
    ``SPIDER(cfg, rngs=nnx.Rngs(seed))``, which draws other weights (module docstring)."""
    return model_from_pure_dict(cfg, {}, seed=seed)
