"""NaN hazards in gradients that an optimised XLA build happens to avoid.

The VGG trunk's 2x2 max-pool was ``jnp.max`` over 2x2 blocks, whose gradient divides by the number of
window entries equal to the window's maximum. Compiled at XLA:CPU's backend optimisation level 0 that
in-graph count was 0 for ~30 % of the windows (each maximum
bit-equal to one of its entries when read back), and every ``cnn1`` gradient was NaN: the tiny warp-head
train step stopped at step 1 (batch 8, 48x64) with ``grad_norm=nan``. ``lax.reduce_window``'s gradient
routes each window's cotangent to one maximum, no count. (At XLA's default level the old pool passes.)
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from spider_jax.models.vgg import _max_pool2

ROOT = Path(__file__).resolve().parents[1]


def test_max_pool_values_are_the_block_max():
    """Bit-identical to the 2x2 block ``jnp.max`` it replaced (odd last row / column dropped)."""
    x = jax.random.normal(jax.random.key(0), (2, 7, 9, 3))
    ref = jnp.max(x[:, :6, :8].reshape(2, 3, 2, 4, 2, 3), axis=(2, 4))
    np.testing.assert_array_equal(_max_pool2(x), ref)


_TRUNK_GRADIENT = """
import jax, jax.numpy as jnp, numpy as np
from flax import nnx
from spider_jax.config import MICRO_MODEL
from spider_jax.models.vgg import VGG19BN

model = VGG19BN(MICRO_MODEL.vgg_widths, rngs=nnx.Rngs(0))
graphdef, params, rest = nnx.split(model, nnx.Param, ...)
img = jax.random.uniform(jax.random.key(1), (2, 48, 64, 3), minval=-1.0, maxval=1.0)

def objective(params, rest):
    feats = nnx.merge(graphdef, params, jax.tree.map(jnp.asarray, rest))(img, 2)
    return sum(jnp.sum(f * jnp.cos(jnp.arange(f.size, dtype=f.dtype).reshape(f.shape))) for f in feats)

grads = jax.jit(jax.grad(objective))(params, rest)
flat = jax.tree_util.tree_flatten_with_path(grads)[0]
print(len(flat), [jax.tree_util.keystr(k) for k, g in flat if not np.isfinite(g).all()])
"""


def test_vgg_trunk_gradient_is_finite_at_backend_level_0():
    """Gradients of the tiny VGG trunk (both images of a pair, 48x64, training-mode BatchNorm) are finite,
    compiled at backend level 0 in a fresh interpreter (``XLA_FLAGS`` is read when jax starts). With the
    ``jnp.max`` pool 32 of its 48 parameter gradients were NaN there (and none at XLA's default level)."""
    env = {**os.environ, "XLA_FLAGS": "--xla_backend_optimization_level=0", "JAX_PLATFORMS": "cpu"}
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    proc = subprocess.run([sys.executable, "-c", _TRUNK_GRADIENT], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    n, bad = proc.stdout.strip().splitlines()[-1].split(" ", 1)
    assert int(n) == 48 and bad == "[]", proc.stdout
