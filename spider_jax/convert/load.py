"""Fill a SPIDER model from a stream of PyTorch ``(key, array)`` pairs through the mapping table.

Used by the fixture weight rule, the checkpoint converter and the parity tool. Every source key is
mapped or explicitly ignored, every target parameter is filled (or, when the caller allows it,
initialised), and any shape mismatch names the key and both shapes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import jax
import numpy as np
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.convert.mapping import convert_leaf, ignored_reason, map_key
from spider_jax.models.spider import SPIDER


class MappingError(KeyError):
    """A checkpoint key, shape or target parameter that does not map."""

    def __str__(self):  # KeyError quotes its message; show it as written
        return str(self.args[0])


@dataclasses.dataclass
class LoadReport:
    mapped: int = 0
    ignored: dict = dataclasses.field(default_factory=dict)  # key -> reason
    initialised: list = dataclasses.field(default_factory=list)  # target paths left at their init

    def summary(self) -> str:
        return (
            f"mapped {self.mapped} tensors, ignored {len(self.ignored)}, "
            f"initialised {len(self.initialised)} target parameters"
        )


def abstract_model(cfg: SpiderConfig):
    """``(graphdef, abstract_state)`` of SPIDER(cfg) without allocating any parameter."""
    return nnx.split(nnx.eval_shape(lambda: SPIDER(cfg, rngs=nnx.Rngs(0))))


def _flatten(tree, prefix=()):
    for k, v in tree.items():
        if isinstance(v, dict):
            yield from _flatten(v, prefix + (k,))
        else:
            yield prefix + (k,), v


def _set(tree: dict, path: tuple, value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def torch_to_pure_dict(cfg: SpiderConfig, items: Iterable, *, allow_missing: bool = False):
    """Map ``(torch_key, array)`` pairs onto SPIDER(cfg)'s parameters.

    Returns ``(pure_dict, report)``; ``pure_dict`` has numpy leaves for every target parameter that
    the stream filled. Missing targets raise :class:`MappingError` unless ``allow_missing`` (then they
    are listed in ``report.initialised`` and left out of ``pure_dict``).
    """
    _, abstract = abstract_model(cfg)
    targets = dict(_flatten(nnx.to_pure_dict(abstract)))
    filled: dict[tuple, np.ndarray] = {}
    seen: dict[tuple, set] = {}
    report = LoadReport()
    for key, array in items:
        why = ignored_reason(key)
        if why is not None:
            report.ignored[key] = why
            continue
        try:
            tgt = map_key(key, np.ndim(array))
        except KeyError as e:
            raise MappingError(str(e.args[0])) from None
        if tgt.path not in targets:
            raise MappingError(f"checkpoint key {key!r} maps to {'/'.join(map(str, tgt.path))}, "
                               "which this configuration does not have")  # fmt: skip
        want = targets[tgt.path]
        value = convert_leaf(np.asarray(array))
        want_shape = want.shape[1:] if tgt.index is not None else want.shape
        if value.shape != tuple(want_shape):
            raise MappingError(f"checkpoint key {key!r} has shape {tuple(np.shape(array))} "
                               f"(Flax layout {value.shape}) but the model expects {tuple(want_shape)}")  # fmt: skip
        if tgt.index is None:
            filled[tgt.path] = value.astype(want.dtype)
        else:
            buf = filled.setdefault(tgt.path, np.empty(want.shape, want.dtype))
            if tgt.index >= want.shape[0]:
                raise MappingError(f"checkpoint key {key!r}: block {tgt.index} but the model has "
                                   f"{want.shape[0]} blocks")  # fmt: skip
            buf[tgt.index] = value
            seen.setdefault(tgt.path, set()).add(tgt.index)
        report.mapped += 1
    for path, idx in seen.items():
        if len(idx) != targets[path].shape[0]:
            missing = sorted(set(range(targets[path].shape[0])) - idx)
            raise MappingError(f"{'/'.join(map(str, path))}: blocks {missing} missing from the checkpoint")
    missing = [p for p in targets if p not in filled]
    if missing and not allow_missing:
        names = ", ".join("/".join(map(str, p)) for p in missing[:8])
        raise MappingError(f"{len(missing)} model parameters are not in the checkpoint: {names}"
                           + (" ..." if len(missing) > 8 else ""))  # fmt: skip
    report.initialised = ["/".join(map(str, p)) for p in missing]
    pure: dict = {}
    for path, value in filled.items():
        _set(pure, path, value)
    return pure, report


def model_from_pure_dict(cfg: SpiderConfig, pure: dict, *, seed: int = 0) -> SPIDER:
    """A concrete SPIDER(cfg) whose parameters come from ``pure`` (missing ones keep a fresh init)."""
    if not _covers_all(cfg, pure):
        model = SPIDER(cfg, rngs=nnx.Rngs(seed))
        state = nnx.state(model)
        nnx.replace_by_pure_dict(state, pure)
        nnx.update(model, state)
        return model
    graphdef, abstract = abstract_model(cfg)
    nnx.replace_by_pure_dict(abstract, jax.tree.map(jax.numpy.asarray, pure))
    return nnx.merge(graphdef, abstract)


def _covers_all(cfg: SpiderConfig, pure: dict) -> bool:
    _, abstract = abstract_model(cfg)
    have = {p for p, _ in _flatten(pure)}
    return all(p in have for p, _ in _flatten(nnx.to_pure_dict(abstract)))
