"""``layers.lecun_normal_init``, the kernel initialiser of every convolution and linear layer, draws the values
of ``jax.nn.initializers.lecun_normal()`` bit for bit (eagerly, under ``vmap`` as ``make_stack`` builds its
blocks, and under ``jit``), with one compiled draw per power of two instead of one per parameter shape."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spider_jax.models.layers import lecun_normal_init

# a 3x3 and a 1x1 conv, a depthwise conv, linear layers (one of a power-of-two size, one of odd sizes)
SHAPES = [(3, 3, 16, 32), (1, 1, 24, 40), (5, 5, 1, 12), (64, 128), (7, 5)]


@pytest.mark.parametrize("shape", SHAPES)
def test_same_values_as_jax_lecun_normal(shape):
    key = jax.random.key(7)
    ref = jax.nn.initializers.lecun_normal()(key, shape, jnp.float32)
    got = lecun_normal_init(key, shape, jnp.float32)
    assert got.shape == ref.shape and got.dtype == ref.dtype
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))


def test_same_values_under_vmap_and_jit():
    keys = jax.random.split(jax.random.key(1), 3)
    ref = jax.vmap(lambda k: jax.nn.initializers.lecun_normal()(k, (3, 3, 8, 8)))(keys)
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda k: lecun_normal_init(k, (3, 3, 8, 8)))(keys)), ref)
    jitted = jax.jit(lambda k: lecun_normal_init(k, (40, 24)))(keys[0])
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(jax.nn.initializers.lecun_normal()(keys[0], (40, 24))))


def test_distinct_keys_give_distinct_draws_and_the_fan_in_scale():
    a, b = (lecun_normal_init(jax.random.key(i), (3, 3, 64, 256)) for i in (0, 1))
    assert not np.array_equal(np.asarray(a), np.asarray(b))
    # truncated to (-2, 2) standard deviations, then scaled to variance 1 / fan_in (fan_in = 3 * 3 * 64)
    assert float(jnp.std(a)) == pytest.approx((1 / 576) ** 0.5, rel=0.03) and float(jnp.abs(a).max()) <= 2 / 24 / 0.8796
