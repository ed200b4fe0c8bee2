"""Closed-form checks of spider_jax.geometry.coords: pixel centres, grids, the normalized <-> pixel maps and
the OpenCV -> COLMAP intrinsics shift."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from spider_jax.geometry import coords as C


@pytest.mark.parametrize("xp", [np, jnp])
@pytest.mark.parametrize("n", [1, 2, 5, 16])
def test_linspace_centres_are_pixel_centres(xp, n):
    got = np.asarray(C.linspace_centres(n, xp))
    np.testing.assert_allclose(got, -1 + (2 * np.arange(n) + 1) / n, atol=1e-6)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, -got[::-1], atol=1e-6)  # symmetric about 0


def test_normalized_grid_layout():
    g = np.asarray(C.normalized_grid(2, 4))
    assert g.shape == (2, 4, 2)
    np.testing.assert_allclose(g[0, :, 0], [-0.75, -0.25, 0.25, 0.75], atol=1e-6)  # x varies along columns
    np.testing.assert_allclose(g[:, 0, 1], [-0.5, 0.5], atol=1e-6)  # y along rows
    np.testing.assert_array_equal(np.asarray(C.normalized_grid(3, 5, np)), np.asarray(C.normalized_grid(3, 5)))


def test_pixel_coordinates_closed_form():
    h, w = 6, 8
    px = C.to_pixel_coordinates(np.asarray(C.normalized_grid(h, w)), h, w)
    yy, xx = np.mgrid[:h, :w]
    np.testing.assert_allclose(px, np.stack([xx + 0.5, yy + 0.5], -1), atol=1e-5)  # centres at i + 0.5
    corners = np.array([[-1.0, -1.0], [1.0, 1.0]], np.float32)
    np.testing.assert_allclose(C.to_pixel_coordinates(corners, h, w), [[0, 0], [w, h]])  # image spans [0, W]
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 2)).astype(np.float32)
    np.testing.assert_allclose(C.to_normalized_coordinates(C.to_pixel_coordinates(pts, h, w), h, w), pts, atol=1e-6)


def test_opencv_to_colmap_shifts_the_principal_point_only():
    K = jnp.asarray([[[500.0, 1.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]]] * 2)
    got = np.asarray(C.opencv_to_colmap_intrinsics(K))
    want = np.asarray(K).copy()
    want[:, 0, 2] += 0.5
    want[:, 1, 2] += 0.5
    np.testing.assert_array_equal(got, want)
