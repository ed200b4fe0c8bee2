"""Matchers of the reference fixtures: :class:`~spider_jax.api.SpiderMatcher` around
:func:`spider_jax.fixtures.fixture_model` (the fixture's deterministic weight rule)."""

from __future__ import annotations

import json
from pathlib import Path

from spider_jax.api import SpiderMatcher
from spider_jax.fixtures import fixture_model


def fixture_matcher(meta: dict | str | Path, **kwargs) -> SpiderMatcher:
    """A matcher with the deterministic weights of a reference fixture; ``meta`` is its JSON (dict or path).
    ``kwargs`` go to :class:`SpiderMatcher` (``compact_weights`` defaults to ``True``, as for the matchers
    that load their own weights)."""
    if not isinstance(meta, dict):
        meta = json.loads(Path(meta).read_text())
    return SpiderMatcher(fixture_model(meta), **{"compact_weights": True, **kwargs})
