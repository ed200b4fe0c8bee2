"""Fill a SPIDER model from a stream of PyTorch ``(key, array)`` pairs through the mapping table.

Used by the fixture weight rule, the checkpoint converter and the parity tool. Every source key is
mapped or explicitly ignored, every target parameter is filled (or, where the caller allows it,
initialised), and any shape mismatch names the key and both shapes. :func:`check_shapes` runs the
same checks on ``key -> shape`` alone, so a full-size manifest is verified without allocating it.

The abstract model is built with :class:`_KeyCounter` instead of ``nnx.Rngs``: with flax 0.12.8 every
``nnx.Rngs`` draw under a trace probes ``tracer.sharding``, whose error message walks the whole jaxpr
so far, which makes ``nnx.eval_shape(SPIDER)`` quadratic (about 60 s for the released model on
2 cores, 2.5 s with the counter). Only shapes come out of it, so the keys do not matter.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import zlib
from collections.abc import Callable, Collection, Iterable, Mapping

import jax
import ml_dtypes
import numpy as np
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.convert.mapping import (
    Target,
    convert_leaf,
    flax_shape,
    ignored_reason,
    is_stacked,
    map_key,
    torch_key,
    torch_shape,
)
from spider_jax.models.spider import SPIDER

MODULES = ("backbone", "cnn1", "cnn2", "warp_head", "head1", "head2")
DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16)}


class MappingError(KeyError):
    """A checkpoint key, shape or target parameter that does not map."""

    def __str__(self):  # KeyError quotes its message; show it as written
        return str(self.args[0])


def _name(path: tuple) -> str:
    return "/".join(map(str, path))


@dataclasses.dataclass
class LoadReport:
    """What happened to every source tensor and every target parameter."""

    mapped: int = 0  # source tensors written into the model
    ignored: dict = dataclasses.field(default_factory=dict)  # key -> reason
    unmapped: dict = dataclasses.field(default_factory=dict)  # key -> why (only with allow_unmapped)
    initialised: list = dataclasses.field(default_factory=list)  # target paths left at a fresh init
    notes: list = dataclasses.field(default_factory=list)  # source adaptations (e.g. duplicated blocks)
    modules: dict = dataclasses.field(default_factory=dict)  # module -> {arrays, values, initialised, ...}

    def summary(self) -> str:
        return (
            f"mapped {self.mapped} tensors, ignored {len(self.ignored)}, unmapped {len(self.unmapped)}, "
            f"initialised {len(self.initialised)} target parameters"
        )

    def table(self) -> str:
        """Per-module parameter totals: arrays and values filled from the checkpoint or initialised."""
        lines = [f"  {'module':10s} {'arrays':>7s} {'filled':>7s} {'init':>5s} {'values':>10s} {'init values':>12s}"]
        for name, m in self.modules.items():
            lines.append(f"  {name:10s} {m['arrays']:7d} {m['arrays'] - m['initialised']:7d} {m['initialised']:5d} "
                         f"{m['values'] / 1e6:9.2f}M {m['initialised_values'] / 1e6:11.2f}M")  # fmt: skip
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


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


class _Plan:
    """Routes source keys to target parameters and tracks coverage; shared by :func:`check_shapes` and
    :func:`torch_to_pure_dict`, so the shapes-only check is exactly the loader's check."""

    def __init__(self, cfg: SpiderConfig, ignore: Callable[[str], str | None], allow_unmapped: bool):
        self.table = shape_table(cfg)
        self.ignore, self.allow_unmapped = ignore, allow_unmapped
        self.report = LoadReport()
        self.source: dict[tuple, str] = {}  # whole parameter -> the key that filled it
        self.blocks: dict[tuple, dict[int, str]] = {}  # stacked parameter -> {block: key}

    def route(self, key: str, shape: tuple) -> Target | None:
        """The target of one source tensor, validated; ``None`` when it is ignored (or unmapped, if allowed)."""
        why = self.ignore(key)
        if why is not None:
            self.report.ignored[key] = why
            return None
        try:
            tgt = map_key(key, len(shape))
        except KeyError as e:
            if not self.allow_unmapped:
                raise MappingError(f"{e.args[0]} (pass allow_unmapped / --allow-unmapped to skip it)") from None
            self.report.unmapped[key] = str(e.args[0])
            return None
        self._check_shape(key, tuple(shape), tgt)
        self._record(key, tgt)
        self.report.mapped += 1
        return tgt

    def _check_shape(self, key: str, shape: tuple, tgt: Target) -> None:
        if tgt.path not in self.table:
            raise MappingError(f"checkpoint key {key!r} maps to {_name(tgt.path)}, which this configuration lacks")
        want = self.table[tgt.path].shape
        if tgt.index is not None:
            if tgt.index >= want[0]:
                raise MappingError(f"checkpoint key {key!r}: block {tgt.index} but the model has {want[0]} blocks")
            want = want[1:]
        if flax_shape(shape) != tuple(want):
            raise MappingError(f"checkpoint key {key!r} has shape {shape} but the model expects {torch_shape(want)} "
                               f"(Flax {_name(tgt.path)}: {tuple(want)})")  # fmt: skip

    def _record(self, key: str, tgt: Target) -> None:
        if tgt.index is None:
            earlier = self.source.setdefault(tgt.path, key)
        else:
            earlier = self.blocks.setdefault(tgt.path, {}).setdefault(tgt.index, key)
        if earlier != key:
            raise MappingError(f"checkpoint keys {earlier!r} and {key!r} both fill {_name(tgt.path)}")

    def complete(self, path: tuple) -> bool:
        """Whether every block of stacked parameter ``path`` has arrived."""
        return len(self.blocks.get(path, ())) == self.table[path].shape[0]

    def finish(self, may_initialise: Collection[str], allow_missing: bool) -> None:
        """Check coverage: missing parameters go to ``report.initialised`` when allowed, else raise."""
        for path, got in self.blocks.items():
            missing = [i for i in range(self.table[path].shape[0]) if i not in got]
            if missing:  # a stacked array is one parameter: it cannot be half loaded, half initialised
                keys = ", ".join(repr(torch_key(path, i)) for i in missing[:4]) + (", ..." if len(missing) > 4 else "")
                raise MappingError(f"{_name(path)}: blocks {missing} are missing from the checkpoint ({keys})")
        absent = [p for p in self.table if p not in self.source and p not in self.blocks]
        refused = [p for p in absent if not allow_missing and p[0] not in may_initialise]
        if refused:
            raise MappingError(f"{len(refused)} model parameters are not in the checkpoint: "
                               + "; ".join(self._expected(p) for p in refused[:6])
                               + (" ..." if len(refused) > 6 else "")
                               + " (pass allow_missing / --allow-missing to initialise them)")  # fmt: skip
        self.report.initialised = [_name(p) for p in absent]
        self.report.modules = _module_totals(self.table, set(absent))

    def _expected(self, path: tuple) -> str:
        shape = self.table[path].shape
        if is_stacked(path):  # name the first block's key
            return f"{torch_key(path, 0)!r}... with shape {torch_shape(shape[1:])} (for {_name(path)})"
        return f"{torch_key(path)!r} with shape {torch_shape(shape)} (for {_name(path)})"


def _module_totals(table: Mapping[tuple, jax.ShapeDtypeStruct], initialised: set) -> dict:
    """``module -> {arrays, values, initialised, initialised_values}`` over the top-level modules."""
    totals: dict = {}
    for path, sds in table.items():
        t = totals.setdefault(path[0], dict.fromkeys(("arrays", "values", "initialised", "initialised_values"), 0))
        n = math.prod(sds.shape)
        t["arrays"] += 1
        t["values"] += n
        if path in initialised:
            t["initialised"] += 1
            t["initialised_values"] += n
    return {m: totals.pop(m) for m in MODULES if m in totals} | totals


def _shapes(items) -> Iterable[tuple[str, tuple]]:
    return items.items() if isinstance(items, Mapping) else items


def check_shapes(
    cfg: SpiderConfig,
    shapes: Mapping[str, tuple] | Iterable[tuple[str, tuple]],
    *,
    ignore: Callable[[str], str | None] = ignored_reason,
    may_initialise: Collection[str] = (),
    allow_missing: bool = False,
    allow_unmapped: bool = False,
) -> LoadReport:
    """Run every check of :func:`torch_to_pure_dict` on ``key -> PyTorch shape`` only (nothing allocated)."""
    plan = _Plan(cfg, ignore, allow_unmapped)
    for key, shape in _shapes(shapes):
        plan.route(key, tuple(shape))
    plan.finish(may_initialise, allow_missing)
    return plan.report


def storage_dtype(model_dtype: np.dtype, dtype: str | None) -> np.dtype:
    """Floating parameters take the requested storage dtype; the model's own dtype otherwise."""
    if dtype is None or not np.issubdtype(model_dtype, np.floating):
        return np.dtype(model_dtype)
    return DTYPES[dtype]


def torch_to_pure_dict(
    cfg: SpiderConfig,
    items: Iterable,
    *,
    allow_missing: bool = False,
    may_initialise: Collection[str] = (),
    allow_unmapped: bool = False,
    ignore: Callable[[str], str | None] = ignored_reason,
    dtype: str | None = None,
    as_jax: bool = False,
):
    """Map ``(torch_key, array)`` pairs onto SPIDER(cfg)'s parameters.

    Returns ``(pure_dict, report)``; ``pure_dict`` holds every target parameter the stream filled, as
    fresh numpy arrays (``as_jax``: jax arrays, each made as soon as its parameter is complete, so a
    streamed checkpoint is held once, not twice), cast to ``dtype`` ('float32' / 'bfloat16') when
    given. Missing targets raise :class:`MappingError` unless their top-level module is in
    ``may_initialise`` or ``allow_missing``; they are then listed in ``report.initialised`` and left out.
    """
    plan = _Plan(cfg, ignore, allow_unmapped)
    done: dict[tuple, object] = {}
    buffers: dict[tuple, np.ndarray] = {}

    def emit(path: tuple, value: np.ndarray) -> None:
        done[path] = jax.device_put(value).block_until_ready() if as_jax else value

    for key, array in items:
        tgt = plan.route(key, np.shape(array))
        if tgt is None:
            continue
        want = plan.table[tgt.path]
        dt = storage_dtype(want.dtype, dtype)
        value = convert_leaf(np.asarray(array))
        if tgt.index is None:  # numpy results are copies: they must not alias the memory-mapped source
            emit(tgt.path, np.asarray(value, dt, order="C") if as_jax else np.array(value, dt, order="C"))
        else:
            buffers.setdefault(tgt.path, np.empty(want.shape, dt))[tgt.index] = value
            if plan.complete(tgt.path):
                emit(tgt.path, buffers.pop(tgt.path))
    plan.finish(may_initialise, allow_missing)
    return nest(done), plan.report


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
    the path), so no XLA compilation is needed: ``SPIDER(cfg, rngs=nnx.Rngs(seed))`` compiles a
    truncated-normal kernel per distinct shape, 40-60 s on 2 cores even for the micro model.
    """
    table, out = shape_table(cfg), {}
    for path in paths:
        want = table[path]
        if path[-1] not in _INIT:
            raise ValueError(f"no initialiser for {_name(path)}: the model has a parameter kind this loader lacks")
        rng = np.random.default_rng([seed, zlib.crc32(_name(path).encode())])
        value = _INIT[path[-1]](rng, want.shape, is_stacked(path))
        out[path] = value.astype(storage_dtype(want.dtype, dtype))
    return nest(out)


def model_from_pure_dict(cfg: SpiderConfig, pure: dict, *, seed: int = 0) -> SPIDER:
    """A concrete SPIDER(cfg) whose parameters come from ``pure``; missing ones get :func:`init_leaves`."""
    have = dict(flatten(pure))
    missing = [p for p in shape_table(cfg) if p not in have]
    leaves = {**have, **dict(flatten(init_leaves(cfg, missing, seed=seed)))}
    return merge(cfg, jax.device_put(nest(leaves)))
