"""Shared test fixtures. Small reference data ship in tests/data; the larger ones come from ../shared."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

import pytest

# One persistent XLA compilation cache for the whole run (both pytest-xdist workers and the subprocesses the
# tests start inherit it): the tiny model's programs are compiled by many tests in several processes, and an
# identical program is compiled once. The cache key is the program, its options and the jax version, so a
# stale entry is never used for changed code. SPIDER_TEST_JAX_CACHE="" turns it off. Every program is cached,
# not only those that compile for over a second (jax's default): building the tiny model compiles ~20 small
# initialisers, 11.0 s in a fresh process, 4.3 s when they come from the cache.
_CACHE = os.environ.setdefault(
    "SPIDER_TEST_JAX_CACHE", str(Path(__file__).resolve().parents[1] / ".cache" / "jax_test_cache")
)
if _CACHE:
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _CACHE)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

# Compile-only subprocesses (the AOT tool's memory and collective read-outs, which never run the program)
# compile at XLA:CPU's backend (LLVM) optimisation level 0: the same HLO program, partitioning, collectives
# and memory plan (checked: the same temporaries to the byte) in ~55% of the CPU time. So do the subprocesses
# of the tests that compare one program built two ways, both at level 0 (the 4x2 mesh train step against one
# device, two eval processes against one): what they check is the partitioning, which is the same HLO at
# every backend level; the tiny train.py run took 81 s instead of 106 s, losses equal to ~1e-7. So does the
# Python 3.12 subset in .ci/run (it checks the Python layer; this suite runs the same jax's default build),
# and the in-process comparisons marked ``xla_level0`` (below). Every other program that runs keeps XLA's
# defaults, the build users run: parity against the official code, training that must learn, the commands
# end to end (level 0 once gave a NaN gradient that the default build hides: tests/test_nan_hazard.py).
COMPILE_ONLY_XLA_FLAGS = "--xla_backend_optimization_level=0"


def xla_flags(devices: int | None = None, *, compile_only: bool = False) -> str:
    """``XLA_FLAGS`` for a test's subprocess: ``devices`` fake CPU devices, and for a process that only
    compiles, or one side of a comparison whose other side is built the same way, :data:`COMPILE_ONLY_XLA_FLAGS`."""
    flags = [COMPILE_ONLY_XLA_FLAGS] if compile_only else []
    flags += [f"--xla_force_host_platform_device_count={devices}"] if devices else []
    return " ".join(flags)


# In-process tests that compare one program with another (batched against one pair at a time, cached against uncached,
# remat against none, accumulated against plain steps; the parity tool's catching of planted mistakes, whose faithful
# stages pass at level 0 too) mark themselves ``xla_level0``: their programs compile inside :func:`xla_level0`, at
# XLA's least effort (jax's ``jax_disable_most_optimizations``: backend level 0, no expensive LLVM passes), both sides
# the same way, in about half the compile time (the tiny fixture's both-orders pass: 17.6 -> 8.2 s). What they check
# is the HLO program, the same at every backend level; a tolerance they measure in the test (noise between two
# programs) is measured at that level too. Tests whose bounds were measured on the default build (precision policies,
# the export's noise table) keep it.
LEVEL0 = "xla_level0"


@contextlib.contextmanager
def xla_level0():
    """Compile at XLA's least effort inside; no compiled program crosses the scope's edges either way (jax's
    in-memory caches are cleared on entry and on exit: a program built at level 0 never runs in a test of the
    default build, nor one of the default build here). The persistent compilation cache keys on the options,
    so its entries never mix the two."""
    import jax

    before = jax.config.read("jax_disable_most_optimizations")
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
        jax.clear_caches()


def _scope_of(node):
    """:func:`xla_level0` where ``node`` (a module or a test) carries the mark itself, else nothing."""
    return xla_level0() if any(m.name == LEVEL0 for m in node.own_markers) else contextlib.nullcontext()


@pytest.fixture(autouse=True, scope="module")
def _module_at_xla_level0(request):
    """A module marked ``pytestmark = pytest.mark.xla_level0``: all of it, its module fixtures included."""
    with _scope_of(request.node):  # the module node's own markers: its pytestmark
        yield


@pytest.fixture(autouse=True)
def _test_at_xla_level0(request):
    """A test marked ``@pytest.mark.xla_level0`` (its function-scoped fixtures too, not the wider ones)."""
    with _scope_of(request.node):
        yield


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


# The files that take longest (measured: a full run's --durations=0, summed per file), first: `pytest -n 2 --dist
# loadfile` hands whole files to its two workers in this order (pytest_configure turns off xdist's own reorder,
# which sorts files by their number of tests and so ran the one-test test_train_mesh.py, ~5 min, alone at the
# end while the other worker idled). Longest first keeps both busy to the end: test_train_mesh.py (the whole-model
# fine-tune's two train.py runs, ~12 min, one test) starts on one worker while the other takes the next files.
LONGEST_FIRST = (
    "test_train_mesh.py", "test_model.py", "test_aot.py", "test_train.py", "test_policy.py", "test_parity.py",
    "test_full_finetune.py",
    "test_compat.py", "test_api.py", "test_eval_distributed.py", "test_encode_once.py", "test_sharding.py",
    "test_convert.py", "test_calibrate.py", "test_export.py", "test_from_colmap.py", "test_calibrate_distributed.py",
    "test_app.py",  # measured alone: 166 s (warm cache), 343 s (cold) on 2 busy cores; the app and chromium beside it
)  # fmt: skip


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):  # pytest-xdist: keep the order of LONGEST_FIRST
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its order


@pytest.fixture(scope="session")
def scene12(tmp_path_factory):
    """A synthetic arc of 12 views (96x128, one PINHOLE camera) written as ``images/`` and its true model
    ``gt/``: ``(scene, root)``. Calibration tests share it; none writes into ``root``."""
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    root = tmp_path_factory.mktemp("scene12")
    s = make_multiview_scene(12, H=96, W=128, seed=0)
    write_scene(s, root / "images", root / "gt")
    return s, root
