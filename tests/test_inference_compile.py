"""How the inference passes (``inference.Pass``) compile.

The compiled program returns the pass's outputs only, not the model's state (what ``nnx.jit`` returns, to
carry updates back: every weight copied on every call).

XLA:CPU and bfloat16 scans: the inference passes compile without while-loop invariant code motion when
the backbone computes in bfloat16 on the CPU (``inference.compiler_options``), which keeps XLA from hoisting
a float32 copy of every scanned kernel stack out of the loop (XLA:CPU computes bfloat16 dots in float32).

The released model's figure (384x512: temporaries 3.03 -> 1.19 GB, peak RSS 5.59 -> 3.84 GiB, same time) is a
benchmark (docs/PERFORMANCE.md); here a scanned stack of bfloat16 ``nnx.Linear`` blocks, run through the
same jitted-pass machinery as the matcher, shows the copy and its absence in XLA's memory plan."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from spider_jax import inference
from spider_jax.models.layers import make_stack, scan_stack

DEPTH, DIM = 8, 256


class _Stacked(nnx.Module):
    def __init__(self, dtype, rngs: nnx.Rngs):
        def block(r):
            return nnx.Linear(DIM, DIM, dtype=dtype, param_dtype=dtype or jnp.float32, rngs=r)

        self.backbone = make_stack(block, DEPTH, rngs)


def _stack_pass(model, x):
    return scan_stack(model.backbone, lambda blk, t: jnp.tanh(blk(t)).astype(t.dtype), x)[0]


def test_bfloat16_backbone_on_cpu_compiles_without_loop_hoisting():
    bf16, f32 = _Stacked(jnp.bfloat16, nnx.Rngs(0)), _Stacked(None, nnx.Rngs(0))
    assert inference.compiler_options(bf16) == inference.NO_LOOP_HOISTING
    assert inference.compiler_options(bf16, backend="gpu") is None  # GPUs compute bfloat16 natively
    assert inference.compiler_options(f32) is None

    p = inference.Pass(_stack_pass)
    x = jnp.asarray(np.random.default_rng(0).standard_normal((4, 64, DIM)), jnp.float32)
    unhoisted, default = p.lower(bf16, x).compile(), p.hoisted.lower(*nnx.split(bf16), x).compile()
    copy = DEPTH * DIM * DIM * 4  # the float32 copy of the stacked kernels
    temps = [c.memory_analysis().temp_size_in_bytes for c in (unhoisted, default)]
    assert temps[1] - temps[0] >= 0.9 * copy, temps  # measured: the whole copy (2.1 MB) and nothing else
    got, want = p(bf16, x), p.hoisted(*nnx.split(bf16), x)
    assert np.isfinite(np.asarray(got)).all()
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))  # the same maths, bit for bit


@pytest.mark.parametrize("precision, unhoisted", [("bfloat16", True), ("official", False), ("float32", False)])
def test_the_matcher_picks_its_compile(precision, unhoisted):
    """``SpiderMatcher``'s passes (``inference.*_jit``) take the unhoisted compile exactly for ``bfloat16``
    (``official`` keeps the encoder and decoders, the scanned stacks, in float32)."""
    from spider_jax.api import SpiderMatcher
    from spider_jax.config import MICRO_MODEL

    model = SpiderMatcher.from_config(MICRO_MODEL, seed=0, precision=precision).model
    assert (inference.compiler_options(model) == inference.NO_LOOP_HOISTING) is unhoisted
    assert all(isinstance(f, inference.Pass) for f in (inference.low_pass_jit, inference.image_pass_jit))


def test_a_pass_returns_its_outputs_not_the_model_state():
    """The compiled pass's outputs are the output array alone; ``nnx.jit`` of the same function outputs every
    weight too (measured on the released model: 2.65 GB more outputs per call, no aliasing)."""
    model = _Stacked(None, nnx.Rngs(0))
    x = jnp.ones((4, 64, DIM), jnp.float32)
    weights = sum(v.nbytes for v in jax.tree.leaves(nnx.state(model)))
    out = inference.Pass(_stack_pass).lower(model, x).compile().memory_analysis()
    assert out.output_size_in_bytes == x.nbytes
    via_nnx = nnx.jit(_stack_pass).lower(model, x).compile().memory_analysis()
    assert via_nnx.output_size_in_bytes >= x.nbytes + weights  # what the matcher paid before


def test_a_long_compile_is_followed_by_a_heap_trim(monkeypatch):
    """The passes install a listener that trims glibc's heap after a backend compile of at least
    ``TRIM_AFTER_COMPILE_S``, before the program runs (the released model: peak RSS 3.80 -> 3.28 GiB under
    bfloat16 at 384x512, a benchmark); shorter compiles are left alone."""
    if not inference._trim_heap():
        pytest.skip("no glibc malloc_trim on this platform")
    inference.install_compile_trim()
    counts = []
    for threshold in (1e9, 0.0):  # a fresh program each time, so each really compiles
        monkeypatch.setattr(inference, "TRIM_AFTER_COMPILE_S", threshold)
        before = inference._trims["count"]
        f = jax.jit(lambda x, t=threshold: jnp.sin(x) * (t + 2.0))
        np.testing.assert_allclose(f(jnp.ones(3)), np.sin(1.0) * (threshold + 2.0), rtol=1e-6)
        counts.append(inference._trims["count"] - before)
    assert counts[0] == 0 and counts[1] >= 1, counts


def test_xla_level0_scope_builds_at_level_0_and_leaves_nothing_behind():
    """The suite's ``xla_level0`` scope (tests/conftest.py): programs compiled inside get XLA's backend level 0,
    and none of them (nor one compiled before it) is reused on the other side of its edges."""
    from jax._src import compiler

    from .conftest import xla_level0

    def level() -> int:
        return compiler.get_compile_options(1, 1).executable_build_options.debug_options.xla_backend_optimization_level

    f = jax.jit(lambda x: x * 2.0)
    f(1.0)
    default = level()
    with xla_level0():
        assert f._cache_size() == 0  # the default build's program is not reused inside
        assert level() == 0 != default
        f(1.0)
        assert f._cache_size() == 1
    assert level() == default and f._cache_size() == 0  # nor the level-0 program outside


@pytest.mark.xla_level0
@pytest.mark.parametrize("case", ["marked"])
def test_a_marked_test_runs_inside_the_scope(case):
    assert jax.config.read("jax_disable_most_optimizations"), case


def test_an_unmarked_test_runs_outside_it():
    assert not jax.config.read("jax_disable_most_optimizations")
