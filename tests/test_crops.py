"""spider_jax.matching.crops: the crop-pair geometry of the high-resolution descriptor path (``coarse_to_fine``),
closed-form cases; the API's crop path is tested in test_api.py."""

from __future__ import annotations

import numpy as np
import pytest

from spider_jax.matching import crops as C


@pytest.mark.parametrize(
    "hw, maxdim, expected",
    [
        ((1200, 1600), 512, (384, 512)),  # 4:3 landscape
        ((1600, 1200), 512, (512, 384)),  # portrait: oriented like the image
        ((900, 1600), 512, (288, 512)),  # 16:9
        ((1000, 1600), 512, (336, 512)),  # 1.6 is nearest to 32/21
        ((500, 1600), 512, (160, 512)),  # 16:5
        ((96, 128), 64, (48, 64)),  # scaled table: short side 64 / (4/3) = 48
    ],
)
def test_crop_resolution(hw, maxdim, expected):
    assert C.crop_resolution(*hw, maxdim) == expected


def test_window_grid_covers_with_overlap():
    h, w = 1200, 1600
    g = C.window_grid(h, w, 512, 0.5)
    assert g.shape == (36, 4)  # 6 x 6 windows of 512 x 384 (starts every <= 256 / 192 px)
    assert (g[:, 2] - g[:, 0] == 512).all() and (g[:, 3] - g[:, 1] == 384).all()
    assert g[:, :2].min() == 0 and g[:, 2].max() == w and g[:, 3].max() == h
    xs = np.unique(g[:, 0])
    assert (np.diff(xs) <= 256).all()  # consecutive windows overlap by at least half
    assert len(C.window_grid(384, 512, 512, 0.5)) == 1  # the image is one window


def test_fit_windows_size_centre_and_bounds():
    cells = np.array([[100, 100, 100, 100], [0, 0, 10, 10], [1590, 1190, 1600, 1200]], float)
    out = C.fit_windows(cells, 1200, 1600, (384, 512))
    assert (out[:, 2] - out[:, 0] == 512).all() and (out[:, 3] - out[:, 1] == 384).all()
    np.testing.assert_array_equal(out[0], [0, 0, 512, 384])  # centred at 100 would start at -156: shifted in
    np.testing.assert_array_equal(out[2], [1088, 816, 1600, 1200])
    mid = C.fit_windows(np.array([[800.0, 600, 800, 600]]), 1200, 1600, (384, 512))
    np.testing.assert_array_equal(mid[0], [544, 408, 1056, 792])  # centred exactly
    with pytest.raises(ValueError, match="does not fit"):
        C.fit_windows(cells, 300, 400, (384, 512))


def test_greedy_cover_closed_form():
    w = np.array([[1.0, 1, 0], [0, 1, 1], [0, 0, 1]])
    assert C.greedy_cover(w) == [0, 1]  # row 0 (2 of 3), then row 1 adds the last one: 3 >= 0.9 * 3
    assert C.greedy_cover(w, target=0.5) == [0]
    assert C.greedy_cover(np.zeros((2, 3))) == []


def test_select_crop_pairs_follows_a_translation():
    """Matches of a pure translation: every chosen window of image 1 is its partner shifted, and the picks
    cover >= 90 % of the matches' best weights."""
    shift = np.array([120.0, 60.0])
    p0 = np.stack(np.meshgrid(np.arange(4, 1400, 8), np.arange(4, 1100, 8)), -1).reshape(-1, 2).astype(float)
    p1 = p0 + shift
    c0, c1 = C.select_crop_pairs((1200, 1600), (1200, 1600), p0, p1)
    assert len(c0) == len(c1) > 0
    assert (c0[:, 2] - c0[:, 0] == 512).all() and (c1[:, 3] - c1[:, 1] == 384).all()
    # Windows where the matches fill both windows: the partner is centred on the shifted window centre.
    inner = (c0[:, 2] <= 1400) & (c0[:, 3] <= 1100) & (c0[:, 0] + shift[0] + 512 <= 1600)
    inner &= (c0[:, 1] + shift[1] + 384 <= 1200) & (c1[:, 0] - shift[0] >= 0) & (c1[:, 1] - shift[1] >= 0)
    assert inner.sum() >= 3
    np.testing.assert_allclose(c1[inner, :2], c0[inner, :2] + shift, atol=4)  # grid step 8: mean within 4 px
    held = C.inside(p0, c0) & C.inside(p1, c1)
    assert held.any(0).mean() > 0.8  # most matches land in some chosen pair


def test_select_crop_pairs_needs_ten_matches_per_window():
    p = np.array([[100.0, 100.0]] * 9)
    c0, c1 = C.select_crop_pairs((1200, 1600), (1200, 1600), p, p)
    assert c0.shape == c1.shape == (0, 4)
    c0, _ = C.select_crop_pairs((1200, 1600), (1200, 1600), np.r_[p, p[:1]], np.r_[p, p[:1]])
    assert len(c0) >= 1


def test_cut_is_native_resolution():
    img = np.arange(20 * 30).reshape(20, 30)
    np.testing.assert_array_equal(C.cut(img, [5, 2, 15, 12]), img[2:12, 5:15])
