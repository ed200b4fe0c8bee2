"""Coordinate conventions, in one place.

* **Normalized** coordinates (RoMa convention) lie in ``[-1, 1]``; the centre of pixel ``i`` of an axis
  with ``N`` pixels is ``-1 + (2 i + 1) / N``. Points are ordered ``(x, y)``.
* **Pixel** coordinates have pixel centres at ``i + 0.5`` (so the image spans ``[0, W] x [0, H]``).
  ``x_px = W / 2 * (x + 1)``, ``y_px = H / 2 * (y + 1)``.
* A *grid at scale s* of an ``H x W`` image is the set of pixel centres of the ``(H/s) x (W/s)`` map in
  normalized coordinates, shape ``[h, w, 2]``, row-major.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def linspace_centres(n: int, xp=jnp):
    """Normalized centres of ``n`` pixels: ``-1 + (2 i + 1) / n``, shape ``[n]`` (float32)."""
    return xp.linspace(-1 + 1 / n, 1 - 1 / n, n, dtype=xp.float32)


def normalized_grid(h: int, w: int, xp=jnp):
    """Pixel-centre grid ``[h, w, 2]`` in normalized ``(x, y)`` coordinates (float32)."""
    ys = linspace_centres(h, xp)
    xs = linspace_centres(w, xp)
    gy, gx = xp.meshgrid(ys, xs, indexing="ij")
    return xp.stack([gx, gy], axis=-1)


def to_pixel_coordinates(coords, h: int, w: int):
    """Normalized ``(..., 2)`` ``(x, y)`` → pixels with centres at ``i + 0.5``."""
    scale = np.array([w / 2, h / 2], dtype=np.float32)
    return (coords + 1) * scale


def to_normalized_coordinates(coords_px, h: int, w: int):
    """Pixels (centres at ``i + 0.5``) ``(..., 2)`` → normalized ``(x, y)``."""
    scale = np.array([2 / w, 2 / h], dtype=np.float32)
    return coords_px * scale - 1


def opencv_to_colmap_intrinsics(K):
    """Principal point +0.5 px, ``[..., 3, 3]``: OpenCV (centre of pixel 0 at 0) -> COLMAP (at 0.5)."""
    return K.at[..., 0, 2].add(0.5).at[..., 1, 2].add(0.5)
