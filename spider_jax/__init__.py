"""SPIDER two-view dense matcher in JAX / Flax NNX.

The public API, imported on first use (``import spider_jax`` itself loads neither jax nor the model):

* :class:`SpiderMatcher`, :class:`MatchResult`, :class:`Matches` (:mod:`spider_jax.api`): images in, matches out.
* :class:`SpiderConfig` (:mod:`spider_jax.config`): the architecture.
* :class:`SPIDER` (:mod:`spider_jax.models.spider`): the Flax NNX model.
* :func:`load` (:mod:`spider_jax.export`): run an exported artefact with jax and numpy only.

The commands (``spider-match``, ``spider-eval``, ...): :mod:`spider_jax.cli`.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "SpiderMatcher": "spider_jax.api",
    "MatchResult": "spider_jax.api",
    "Matches": "spider_jax.api",
    "SpiderConfig": "spider_jax.config",
    "SPIDER": "spider_jax.models.spider",
    "load": "spider_jax.export",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'spider_jax' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
