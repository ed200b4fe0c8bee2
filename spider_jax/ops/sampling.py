"""Gather-based bilinear sampling and resizing with PyTorch's conventions.

``grid_sample`` reproduces ``torch.nn.functional.grid_sample(mode='bilinear', align_corners=False,
padding_mode='zeros')`` on NHWC maps; ``resize_bilinear`` reproduces ``F.interpolate(mode='bilinear',
align_corners=False)`` (no anti-aliasing, half-pixel centres, negative source indices clamped to 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _taps(coords, h: int, w: int):
    """Integer corners and bilinear weights for normalized ``coords [..., 2]`` on an ``h x w`` map."""
    x = ((coords[..., 0] + 1) * w - 1) / 2
    y = ((coords[..., 1] + 1) * h - 1) / 2
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    wx1 = x - x0
    wy1 = y - y0
    return x0.astype(jnp.int32), y0.astype(jnp.int32), wx1, wy1


def grid_sample(feat, coords):
    """Bilinear sampling with zero padding.

    Args:
      feat: ``[B, h, w, C]`` feature map.
      coords: ``[B, ..., 2]`` normalized ``(x, y)`` sample points (any number of point axes).

    Returns:
      ``[B, ..., C]`` samples; taps outside the map contribute 0 (``padding_mode='zeros'``).
    """
    b, h, w, c = feat.shape
    pts_shape = coords.shape[1:-1]
    coords = coords.reshape(b, -1, 2)
    x0, y0, wx1, wy1 = _taps(coords.astype(jnp.float32), h, w)
    flat = feat.reshape(b, h * w, c)

    def tap(xi, yi, wgt):
        valid = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        idx = jnp.clip(yi, 0, h - 1) * w + jnp.clip(xi, 0, w - 1)
        vals = jnp.take_along_axis(flat, idx[..., None], axis=1)
        return vals * (wgt * valid).astype(feat.dtype)[..., None]

    out = (
        tap(x0, y0, (1 - wx1) * (1 - wy1))
        + tap(x0 + 1, y0, wx1 * (1 - wy1))
        + tap(x0, y0 + 1, (1 - wx1) * wy1)
        + tap(x0 + 1, y0 + 1, wx1 * wy1)
    )
    return out.reshape(b, *pts_shape, c)


def _resize_axis_taps(n_in: int, n_out: int):
    """Two source indices and weights per output index of torch's ``align_corners=False`` bilinear."""
    scale = n_in / n_out
    src = (jnp.arange(n_out, dtype=jnp.float32) + 0.5) * scale - 0.5
    src = jnp.maximum(src, 0.0)
    i0 = jnp.minimum(jnp.floor(src).astype(jnp.int32), n_in - 1)
    i1 = jnp.minimum(i0 + 1, n_in - 1)
    l1 = src - i0
    return i0, i1, 1.0 - l1, l1


def resize_bilinear(x, size):
    """``F.interpolate(x, size, mode='bilinear', align_corners=False)`` for NHWC ``x``.

    Separable two-tap gathers: exact for up- and down-sampling (no anti-aliasing), to the exact size.
    """
    h_out, w_out = size
    _, h, w, _ = x.shape
    if (h, w) == (h_out, w_out):
        return x
    x = _resize_axis(x, 1, h_out)
    return _resize_axis(x, 2, w_out)


def _resize_axis(x, axis: int, n_out: int):
    """``x`` resized along ``axis`` by torch's two taps: ``x[i0] * l0 + x[i1] * l1`` per output index."""
    n = x.shape[axis]
    if n_out == n:
        return x
    if n_out == 2 * n and n > 1:
        return _upsample2_axis(x, axis)
    i0, i1, l0, l1 = _resize_axis_taps(n, n_out)
    shape = [1] * x.ndim
    shape[axis] = n_out
    l0, l1 = l0.astype(x.dtype).reshape(shape), l1.astype(x.dtype).reshape(shape)
    return jnp.take(x, i0, axis=axis) * l0 + jnp.take(x, i1, axis=axis) * l1


def _upsample2_axis(x, axis: int):
    """:func:`_resize_axis` to twice the length, from shifted copies instead of gathers (the same taps and
    weights; equal to the gathers within one rounding on unit-normal inputs): XLA fuses it into one pass,
    where the gathers of a 2x upsampling hold three full-size copies of the map at once (the memory it
    saves: docs/PERFORMANCE.md).

    Even outputs ``2i``: ``x[i - 1] * 0.25 + x[i] * 0.75`` (``2i = 0``: ``x[0] * 1 + x[1] * 0``); odd
    outputs ``2i + 1``: ``x[i] * 0.75 + x[min(i + 1, n - 1)] * 0.25``.
    """
    n, dt = x.shape[axis], x.dtype

    def sl(start, stop):
        return jax.lax.slice_in_dim(x, start, stop, axis=axis)

    def weights(first, rest):
        shape = [1] * x.ndim
        shape[axis] = n
        return jnp.full((n,), rest, dt).at[0].set(first).reshape(shape)

    prev = jnp.concatenate([sl(0, 1), sl(0, n - 1)], axis=axis)  # x[max(i - 1, 0)]
    here = jnp.concatenate([sl(1, 2), sl(1, n)], axis=axis)  # x[max(i, 1)]
    even = prev * weights(1.0, 0.25) + here * weights(0.0, 0.75)
    nxt = jnp.concatenate([sl(1, n), sl(n - 1, n)], axis=axis)  # x[min(i + 1, n - 1)]
    odd = x * jnp.asarray(0.75, dt) + nxt * jnp.asarray(0.25, dt)
    out = jnp.stack([even, odd], axis=axis + 1)
    return out.reshape(*x.shape[:axis], 2 * n, *x.shape[axis + 1 :])


def resize_nearest_exact(x, size):
    """``F.interpolate(mode='nearest-exact')`` for NHWC ``x``: source index ``floor((i + 0.5) * in / out)``."""
    h_out, w_out = size
    _, h, w, _ = x.shape
    iy = jnp.minimum(jnp.floor((jnp.arange(h_out) + 0.5) * h / h_out).astype(jnp.int32), h - 1)
    ix = jnp.minimum(jnp.floor((jnp.arange(w_out) + 0.5) * w / w_out).astype(jnp.int32), w - 1)
    return x[:, iy][:, :, ix]
