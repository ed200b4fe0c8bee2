"""Linear algebra with a CPU work-around, and a solver ONNX can express.

``jax.scipy.linalg.cho_solve`` / ``jnp.linalg.cholesky`` on a batch lower on XLA:CPU to LAPACK FFI calls
(``lapack_spotrf_ffi`` / ``lapack_strsm_ffi``) that split the batch over the intra-op thread pool and
block a pool thread until the pieces are done. When the thunk executor runs two such calls at once
(the GP's forward and backward solves of a training step do) every pool thread can end up waiting for
work queued behind it: the step **deadlocks** (jaxlib 0.10.2, a 2-thread pool; seen as the full
``warp_head`` train step hanging after compilation, all threads idle in ``futex_wait``). One matrix per
call never enters the pool, so on CPU the batch is walked with ``lax.map``; other platforms keep the
batched call (cuSOLVER / TPU).

``method='cg'``: conjugate gradient with a fixed number of iterations, unrolled (matmuls, sums and
divisions only: what an ONNX graph can hold, where a Cholesky factorisation has no operator). The
deployment export to ONNX uses it (docs/EXPORT.md, "ONNX"); the default stays Cholesky.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

METHODS = ("cholesky", "cg")


def _cho_solve(a, b):
    return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(a), True), b)


def cg_solve(a, b, iterations: int):
    """``a^-1 b`` by ``iterations`` steps of conjugate gradient from ``x = 0``, every column of ``b`` its own
    system (``a [B, N, N]`` symmetric positive definite, ``b [B, N, K]``). A converged column stops moving
    (its residual is 0: the step sizes' denominators are kept off zero by the smallest normal number)."""
    tiny = jnp.finfo(b.dtype).tiny
    x, r = jnp.zeros_like(b), b
    p, rs = r, jnp.sum(r * r, axis=1, keepdims=True)
    for _ in range(iterations):
        ap = a @ p
        alpha = rs / (jnp.sum(p * ap, axis=1, keepdims=True) + tiny)
        x, r = x + alpha * p, r - alpha * ap
        rs_new = jnp.sum(r * r, axis=1, keepdims=True)
        p, rs = r + (rs_new / (rs + tiny)) * p, rs_new
    return x


def spd_solve(a, b, *, method: str = "cholesky", iterations: int = 0):
    """``a^-1 b`` for symmetric positive-definite ``a [B, N, N]`` and ``b [B, N, K]``: Cholesky (default) or
    ``method='cg'`` with ``iterations`` conjugate-gradient steps (:func:`cg_solve`)."""
    if method == "cg":
        if iterations < 1:
            raise ValueError(f"method='cg' needs iterations >= 1, got {iterations}")
        return cg_solve(a, b, iterations)
    if method != "cholesky":
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    return jax.lax.platform_dependent(
        a,
        b,
        cpu=lambda a, b: jax.lax.map(lambda ab: _cho_solve(*ab), (a, b)),
        default=_cho_solve,
    )
