"""Linear algebra with a CPU work-around.

``jax.scipy.linalg.cho_solve`` / ``jnp.linalg.cholesky`` on a batch lower on XLA:CPU to LAPACK FFI calls
(``lapack_spotrf_ffi`` / ``lapack_strsm_ffi``) that split the batch over the intra-op thread pool and
block a pool thread until the pieces are done. When the thunk executor runs two such calls at once
(the GP's forward and backward solves of a training step do) every pool thread can end up waiting for
work queued behind it: the step **deadlocks** (jaxlib 0.10.2, a 2-thread pool; seen as the full
``warp_head`` train step hanging after compilation, all threads idle in ``futex_wait``). One matrix per
call never enters the pool, so on CPU the batch is walked with ``lax.map``; other platforms keep the
batched call (cuSOLVER / TPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _cho_solve(a, b):
    return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(a), True), b)


def spd_solve(a, b):
    """``a^-1 b`` for symmetric positive-definite ``a [B, N, N]`` and ``b [B, N, K]`` (Cholesky)."""
    return jax.lax.platform_dependent(
        a,
        b,
        cpu=lambda a, b: jax.lax.map(lambda ab: _cho_solve(*ab), (a, b)),
        default=_cho_solve,
    )
