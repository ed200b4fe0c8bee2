"""Fill a SPIDER model from a stream of PyTorch ``(key, array)`` pairs through the mapping table.

Used by the fixture weight rule, the checkpoint converter and the parity tool. Every source key is
mapped or explicitly ignored, every target parameter is filled (or, where the caller allows it,
initialised), and any shape mismatch names the key and both shapes. :func:`check_shapes` runs the
same checks on ``key -> shape`` alone, so a full-size manifest is verified without allocating it.

The model's shapes, dtypes and fresh initialisation come from :mod:`spider_jax.models.params`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Collection, Iterable, Mapping

import jax
import numpy as np

from spider_jax.config import SpiderConfig
from spider_jax.convert.mapping import (
    Target,
    convert_leaf,
    flax_shape,
    ignored_reason,
    map_key,
    torch_key,
    torch_shape,
)
from spider_jax.models.params import is_stacked, nest, path_name, shape_table, storage_dtype

MODULES = ("backbone", "cnn1", "cnn2", "warp_head", "head1", "head2")


class MappingError(KeyError):
    """A checkpoint key, shape or target parameter that does not map."""

    def __str__(self):  # KeyError quotes its message; show it as written
        return str(self.args[0])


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
            raise MappingError(f"checkpoint key {key!r} maps to {path_name(tgt.path)}, which this configuration lacks")
        want = self.table[tgt.path].shape
        if tgt.index is not None:
            if tgt.index >= want[0]:
                raise MappingError(f"checkpoint key {key!r}: block {tgt.index} but the model has {want[0]} blocks")
            want = want[1:]
        if flax_shape(shape) != tuple(want):
            raise MappingError(f"checkpoint key {key!r} has shape {shape} but the model expects {torch_shape(want)} "
                               f"(Flax {path_name(tgt.path)}: {tuple(want)})")  # fmt: skip

    def _record(self, key: str, tgt: Target) -> None:
        if tgt.index is None:
            earlier = self.source.setdefault(tgt.path, key)
        else:
            earlier = self.blocks.setdefault(tgt.path, {}).setdefault(tgt.index, key)
        if earlier != key:
            raise MappingError(f"checkpoint keys {earlier!r} and {key!r} both fill {path_name(tgt.path)}")

    def complete(self, path: tuple) -> bool:
        """Whether every block of stacked parameter ``path`` has arrived."""
        return len(self.blocks.get(path, ())) == self.table[path].shape[0]

    def finish(self, may_initialise: Collection[str], allow_missing: bool) -> None:
        """Check coverage: missing parameters go to ``report.initialised`` when allowed, else raise."""
        for path, got in self.blocks.items():
            missing = [i for i in range(self.table[path].shape[0]) if i not in got]
            if missing:  # a stacked array is one parameter: it cannot be half loaded, half initialised
                keys = ", ".join(repr(torch_key(path, i)) for i in missing[:4]) + (", ..." if len(missing) > 4 else "")
                raise MappingError(f"{path_name(path)}: blocks {missing} are missing from the checkpoint ({keys})")
        absent = [p for p in self.table if p not in self.source and p not in self.blocks]
        refused = [p for p in absent if not allow_missing and p[0] not in may_initialise]
        if refused:
            raise MappingError(f"{len(refused)} model parameters are not in the checkpoint: "
                               + "; ".join(self._expected(p) for p in refused[:6])
                               + (" ..." if len(refused) > 6 else "")
                               + " (pass allow_missing / --allow-missing to initialise them)")  # fmt: skip
        self.report.initialised = [path_name(p) for p in absent]
        self.report.modules = _module_totals(self.table, set(absent))

    def _expected(self, path: tuple) -> str:
        shape = self.table[path].shape
        if is_stacked(path):  # name the first block's key
            return f"{torch_key(path, 0)!r}... with shape {torch_shape(shape[1:])} (for {path_name(path)})"
        return f"{torch_key(path)!r} with shape {torch_shape(shape)} (for {path_name(path)})"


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
