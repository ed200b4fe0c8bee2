"""Models of the reference fixtures: SPIDER built from a fixture's JSON (the official constructor string and
the ``key -> shape`` manifest, so unseen depths and widths work) and filled with the fixture's deterministic
weight rule (:mod:`spider_jax.convert.rule`). The parity tool, the export tool's ``--fixture``
and the tests build their fixture models and matchers (:func:`fixture_matcher`) here.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from spider_jax.api import SpiderMatcher
from spider_jax.config import config_from_meta
from spider_jax.convert.load import torch_to_pure_dict
from spider_jax.convert.rule import rule_state_dict
from spider_jax.models.params import model_from_pure_dict
from spider_jax.models.spider import SPIDER


def fixture_model(meta: dict, x64: bool = False) -> SPIDER:
    """SPIDER of a fixture's JSON ``meta`` with the fixture rule's weights (``x64``: float64 parameters)."""
    cfg = config_from_meta(meta)
    pure, _ = torch_to_pure_dict(cfg, rule_state_dict(meta["manifest"], meta["kinds"]))
    if x64:
        pure = jax.tree.map(lambda a: a.astype(np.float64) if a.dtype == np.float32 else a, pure)
    return model_from_pure_dict(cfg, pure)


def fixture_matcher(meta: dict | str | Path, **kwargs) -> SpiderMatcher:
    """A matcher with the deterministic weights of a reference fixture; ``meta`` is its JSON (dict or path).
    ``kwargs`` go to :class:`SpiderMatcher` (``compact_weights`` defaults to ``True``, as for the matchers
    that load their own weights)."""
    if not isinstance(meta, dict):
        meta = json.loads(Path(meta).read_text())
    return SpiderMatcher(fixture_model(meta), **{"compact_weights": True, **kwargs})
