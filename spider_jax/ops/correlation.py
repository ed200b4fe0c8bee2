"""RoMa's kernelized local correlation around a warp, gather-based (no ``grid_sample`` loops).

For every pixel of ``f0 [B, h, w, C]`` the features of ``f1`` are sampled bilinearly (zero padding) at
the ``(2r + 1)^2`` points ``flow + (dx * 2/w, dy * 2/h)``, ``dx, dy in -r..r`` (steps of one pixel of
``f0``'s grid), and correlated: ``corr[k] = <f0, f1(p_k)> / sqrt(C)``, channel ``k = (dy + r)(2r + 1) +
(dx + r)``. As in the official code the sampled window carries no gradient; gradients reach ``f0``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from spider_jax.ops.sampling import grid_sample


def _window_offsets(r: int, h: int, w: int):
    dy = jnp.linspace(-2 * r / h, 2 * r / h, 2 * r + 1, dtype=jnp.float32)
    dx = jnp.linspace(-2 * r / w, 2 * r / w, 2 * r + 1, dtype=jnp.float32)
    return dx, dy


def local_correlation(f0, f1, flow, radius: int):
    """``f0 [B, h, w, C]``, ``f1 [B, h1, w1, C]``, ``flow [B, h, w, 2]`` → ``[B, h, w, (2r+1)^2]``."""
    b, h, w, c = f0.shape
    f1 = jax.lax.stop_gradient(f1)
    flow = jax.lax.stop_gradient(flow)
    if f1.shape[1:3] == (h, w):
        return _shared_window_correlation(f0, f1, flow, radius)
    dx, dy = _window_offsets(radius, h, w)

    def row(_, oy):  # one row of the window: 2r + 1 taps at the same dy
        pts = flow[:, :, :, None, :] + jnp.stack([dx, jnp.full_like(dx, oy)], axis=-1)
        samples = grid_sample(f1, pts)  # [B, h, w, 2r+1, C]
        return None, jnp.einsum("bhwc,bhwkc->bhwk", f0, samples) / jnp.sqrt(float(c))

    _, rows = jax.lax.scan(row, None, dy)  # [2r+1, B, h, w, 2r+1]
    return jnp.moveaxis(rows, 0, 3).reshape(b, h, w, (2 * radius + 1) ** 2)


def _shared_window_correlation(f0, f1, flow, r: int):
    """Same-size maps: the window steps are whole pixels of ``f1``, so all taps share one pair of
    bilinear weights. Correlate ``f0`` with the ``(2r+2)^2`` integer pixels around the warp, then blend
    neighbouring integer correlations — ~3.5x fewer gathered features than four taps per point."""
    b, h, w, c = f0.shape
    px = ((flow[..., 0] + 1) * w - 1) / 2
    py = ((flow[..., 1] + 1) * h - 1) / 2
    x0, y0 = jnp.floor(px), jnp.floor(py)
    wx, wy = (px - x0)[..., None, None], (py - y0)[..., None, None]
    x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    flat = f1.reshape(b, h * w, c)
    cols = x0[..., None] + jnp.arange(-r, r + 2)  # [B, h, w, 2r+2]

    def row(_, dy):
        yi = y0 + dy
        valid = (yi[..., None] >= 0) & (yi[..., None] < h) & (cols >= 0) & (cols < w)
        idx = jnp.clip(yi, 0, h - 1)[..., None] * w + jnp.clip(cols, 0, w - 1)
        taps = jnp.take_along_axis(flat, idx.reshape(b, -1)[..., None], axis=1).reshape(*idx.shape, c)
        dots = jnp.einsum("bhwc,bhwkc->bhwk", f0, taps)
        return None, jnp.where(valid, dots, 0.0)

    _, rows = jax.lax.scan(row, None, jnp.arange(-r, r + 2))  # [2r+2, B, h, w, 2r+2]
    d = jnp.moveaxis(rows, 0, 3)  # [B, h, w, 2r+2 (y), 2r+2 (x)]
    top = d[..., :-1, :-1] * (1 - wx) + d[..., :-1, 1:] * wx
    bottom = d[..., 1:, :-1] * (1 - wx) + d[..., 1:, 1:] * wx
    corr = top * (1 - wy) + bottom * wy
    return corr.reshape(b, h, w, (2 * r + 1) ** 2) / jnp.sqrt(float(c))
