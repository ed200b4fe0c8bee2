"""RoPE tables are trace-time constants (an exported or ONNX graph holds them, with no Range/Pow/Cos/Sin).

``rope_tables`` must return concrete numpy float32 arrays equal to CroCo's RoPE2D formula, written out here
element by element in float64 (``math``), and a pass that applies them must trace to no ``cos``/``sin``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spider_jax.models.layers import apply_rope, rope_tables


def _formula(h: int, w: int, head_dim: int, base: float) -> np.ndarray:
    """theta ``[h * w, head_dim]``: row ``y`` in the first half, column ``x`` in the second, each half
    ``[t * f, t * f]`` with ``f_j = base^(-j / (D/4))``, ``j < D/4``; tokens row-major."""
    quarter = head_dim // 4
    theta = np.empty((h * w, head_dim))
    for y in range(h):
        for x in range(w):
            for k in range(head_dim):
                pos = y if k < head_dim // 2 else x
                theta[y * w + x, k] = pos * base ** (-(k % quarter) / quarter)
    return theta


@pytest.mark.parametrize(("h", "w", "head_dim", "base"), [(3, 4, 8, 100.0), (24, 32, 64, 100.0), (5, 2, 16, 10000.0)])
def test_rope_tables_are_numpy_constants_of_the_formula(h, w, head_dim, base):
    cos, sin = rope_tables(h, w, head_dim, base)
    for t in (cos, sin):
        assert type(t) is np.ndarray, f"rope_tables must return numpy constants, got {type(t)}"
        assert t.dtype == np.float32 and t.shape == (h * w, head_dim)
    theta = _formula(h, w, head_dim, base)
    want_cos = np.vectorize(math.cos)(theta).astype(np.float32)
    want_sin = np.vectorize(math.sin)(theta).astype(np.float32)
    # float64 then one rounding to float32: within one float32 ulp of the float64 formula (libm may differ by
    # an ulp of float64 only, which the cast almost never sees); a float32 computation of theta is off by up
    # to ~4e-6 at 24x32 (theta up to 31), so this can tell them apart.
    np.testing.assert_allclose(cos, want_cos, rtol=0, atol=6e-8)
    np.testing.assert_allclose(sin, want_sin, rtol=0, atol=6e-8)


def test_rope_tables_accept_numpy_ints_and_refuse_bad_head_dim():
    cos, _ = rope_tables(np.int64(2), np.int32(3), 8, 100.0)
    assert cos.shape == (6, 8)
    with pytest.raises(ValueError, match="multiple of 4"):
        rope_tables(2, 3, 10, 100.0)


def test_rope_traces_to_no_trigonometry():
    t = jnp.ones((1, 12, 2, 8), jnp.float32)
    jaxpr = jax.make_jaxpr(lambda t: apply_rope(t, rope_tables(3, 4, 8, 100.0)))(t)
    prims = {e.primitive.name for e in jaxpr.jaxpr.eqns}
    assert prims and not prims & {"cos", "sin", "pow", "iota"}, sorted(prims)
