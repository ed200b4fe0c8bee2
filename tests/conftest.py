"""Shared test fixtures. Small reference data ship in tests/data; the larger ones come from ../shared."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

# One persistent XLA compilation cache for the whole run (both pytest-xdist workers and the subprocesses the
# tests start inherit it): the tiny model's programs are compiled by many tests in several processes, and an
# identical program is compiled once. The cache key is the program, its options and the jax version, so a
# stale entry is never used for changed code. SPIDER_TEST_JAX_CACHE="" turns it off.
_CACHE = os.environ.setdefault(
    "SPIDER_TEST_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "jax_test_cache")
)
if _CACHE:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)

DATA = Path(__file__).parent / "data"
SHARED_FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"


def shared_fixture(name: str) -> Path:
    """Path of a fixture in ../shared/fixtures, or skip the test with the reason."""
    path = SHARED_FIXTURES / name
    if not path.exists():
        pytest.skip(f"{name} is not bundled (too large); it is read from {SHARED_FIXTURES}, which is absent")
    return path


@pytest.fixture(scope="session")
def micro_meta():
    return json.loads((DATA / "micro.json").read_text())


@pytest.fixture(scope="session")
def micro_model(micro_meta):
    from spider_jax.fixtures import fixture_model

    return fixture_model(micro_meta)
