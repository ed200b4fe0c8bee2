"""Crop pairs of the high-resolution descriptor path (MASt3R ``coarse_to_fine``).

At ``res='high'`` the descriptor heads are not run on the 1600 images as a whole: coarse matches (512
pass, seed stride 8, scaled to 1600) choose pairs of native-resolution windows, one in each image, the
descriptor heads run on every window pair, and the matches of all pairs are mapped back to the full
images. This module is the host-side geometry (numpy): the window grid, the windows of the other image
that a window's matches land in, the Gaussian weights of the matches, and the greedy cover.

Windows are ``[x0, y0, x1, y1]`` int pixel bounds (``x1``, ``y1`` exclusive) of a ``(H, W)`` image;
matches are ``[N, 2]`` pixel ``(x, y)``. Behaviour follows MASt3R's ``select_pairs_of_crops`` (window
grid with overlap, windows forced to one resolution per image, at least 10 matches per window, weights
``exp(-2 d^2)`` of the offset from the window centre in window units, greedy selection until 90 % of the
weighted matches are covered).
"""

from __future__ import annotations

import numpy as np

# The official crop resolutions at maxdim 512, long side first, keyed by aspect ratio (dust3r_visloc).
RATIOS_512 = {4 / 3: (512, 384), 32 / 21: (512, 336), 16 / 9: (512, 288), 2 / 1: (512, 256), 16 / 5: (512, 160)}
MIN_MATCHES = 10
GAUSS_VAR = 2.0


def crop_resolution(h: int, w: int, maxdim: int = 512, patch: int = 16) -> tuple[int, int]:
    """``(H, W)`` of the crops of an ``h x w`` image: the official table entry whose aspect ratio is nearest,
    oriented like the image. For ``maxdim != 512`` the table is scaled (short side floored to ``patch``)."""
    ratios = np.array(list(RATIOS_512))
    landscape = w >= h
    diff = np.abs(w / h - ratios) if landscape else np.abs(w / h - 1 / ratios)
    ratio = ratios[int(np.argmin(diff))]
    long, short = RATIOS_512[float(ratio)]
    if maxdim != 512:
        long, short = maxdim, max(patch, int(maxdim / ratio) // patch * patch)
    return (short, long) if landscape else (long, short)


def _starts(total: int, win: int, overlap: float) -> np.ndarray:
    """Window starts from 0 to ``total - win``, consecutive windows sharing at least ``overlap``."""
    if not 0 <= overlap < 1 or win > total:
        raise ValueError(f"window {win} in {total} px with overlap {overlap}")
    last = total - win
    n = 2 + int((last - 1) // (win * (1 - overlap)))
    return np.linspace(0, last, n).round().astype(int)


def window_grid(h: int, w: int, maxdim: int, overlap: float) -> np.ndarray:
    """``[n, 4]`` overlapping windows covering an ``h x w`` image, long side ``maxdim`` (multiples of 16)."""
    hw, ww = (h * maxdim // max(h, w)) // 16 * 16, (w * maxdim // max(h, w)) // 16 * 16
    x, y = np.meshgrid(_starts(w, ww, overlap), _starts(h, hw, overlap), indexing="xy")
    start = np.stack([x, y], -1).reshape(-1, 2)
    return np.concatenate([start, start + (ww, hw)], axis=-1)


def _sizes(cells: np.ndarray):
    return cells[:, 2] - cells[:, 0], cells[:, 3] - cells[:, 1]


def fit_windows(cells: np.ndarray, h: int, w: int, size: tuple[int, int]) -> np.ndarray:
    """Windows of exactly ``size = (H, W)`` with the centres of ``cells`` (floored), shifted inside the image."""
    cells = np.asarray(cells, np.float64)
    width, height = _sizes(cells)
    out = cells.copy()
    for lo, hi, cur, new in ((0, 2, width, size[1]), (1, 3, height, size[0])):
        out[:, lo] -= (new - cur) / 2
        out[:, hi] += (new - cur) / 2
    out = np.floor(out).astype(int)
    out[:, 0] += _sizes(out)[0] - size[1]  # flooring both bounds can change the size by one
    out[:, 1] += _sizes(out)[1] - size[0]
    for lo, hi, limit in ((0, 2, w), (1, 3, h)):
        out[:, [lo, hi]] -= np.minimum(out[:, [lo]], 0)
        out[:, [lo, hi]] -= np.maximum(out[:, [hi]], limit) - limit
    if (np.array(_sizes(out)) != np.array([[size[1]], [size[0]]])).any() or size[0] > h or size[1] > w:
        raise ValueError(f"crop size {size} does not fit a {h}x{w} image")
    return out


def inside(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """``[n_cells, N]`` whether each point lies in each window."""
    x, y = points[None, :, 0], points[None, :, 1]
    return (cells[:, [0]] <= x) & (x < cells[:, [2]]) & (cells[:, [1]] <= y) & (y < cells[:, [3]])


def gaussian_weights(cells: np.ndarray, points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``exp(-GAUSS_VAR * |(p - centre) / (W, H)|^2)`` where ``mask``, else 0 (``[n_cells, N]``)."""
    centre = (cells[:, :2] + cells[:, 2:]) / 2
    size = np.stack(_sizes(cells), -1)
    d2 = np.square((points[None] - centre[:, None]) / size[:, None]).sum(-1)
    return np.where(mask, np.exp(-GAUSS_VAR * d2), 0.0)


def match_windows(cells_a, shape_b, pts_a, pts_b, size_b):
    """For windows of image A: their partner windows in image B and the weights of the matches they hold.

    A window keeps its matches (those with ``pts_a`` inside it); windows with fewer than ``MIN_MATCHES``
    are dropped. Its partner in B has ``size_b`` and is centred on the mean of the partners' ``pts_b``.
    (The official code also rescales the partner by the matches' spread, which the forced size then
    overrides; the weights use the A-window's match set on both sides, as there.)

    Returns:
      ``(cells_a [n, 4], cells_b [n, 4], weights [n, N])``.
    """
    held = inside(pts_a, cells_a)
    keep = held.sum(1) >= MIN_MATCHES
    cells_a, held = cells_a[keep], held[keep]
    if not len(cells_a):
        return cells_a, cells_a.copy(), np.zeros((0, len(pts_a)))
    centre_b = (held[..., None] * pts_b[None]).sum(1) / held.sum(1, keepdims=True)
    cells_b = fit_windows(np.concatenate([centre_b, centre_b], -1), *shape_b, size_b)
    return cells_a, cells_b, gaussian_weights(cells_a, pts_a, held) * gaussian_weights(cells_b, pts_b, held)


def greedy_cover(weights: np.ndarray, target: float = 0.9) -> list[int]:
    """Window pairs in the order picked until ``target`` of the best weight of every match is covered: each
    pick takes the pair with the most remaining weight, then discounts its weights from every pair."""
    if not 0 < target <= 1:
        raise ValueError(f"target must be in (0, 1], got {target}")
    w = np.array(weights, np.float64)
    goal, covered, picks = target * w.max(0, initial=0).sum(), 0.0, []
    while covered < goal:
        best = int(w.sum(1).argmax())
        if w[best].sum() <= 0:  # cannot happen in exact arithmetic (the picks telescope to the maxima)
            break
        picks.append(best)
        covered += w[best].sum()
        w = np.maximum(w - w[best], 0)
    return picks


def select_crop_pairs(shape0, shape1, pts0, pts1, maxdim: int = 512, overlap: float = 0.5, patch: int = 16):
    """Window pairs ``(cells0 [n, 4], cells1 [n, 4])`` of two images of ``shape0``/``shape1`` (``(H, W)``)
    from their matches ``pts0 [N, 2] <-> pts1 [N, 2]`` (pixels), in greedy order. ``n = 0`` when no window
    holds ``MIN_MATCHES`` matches (the caller then keeps the coarse matches)."""
    pts0, pts1 = np.asarray(pts0, np.float64).reshape(-1, 2), np.asarray(pts1, np.float64).reshape(-1, 2)
    size0, size1 = crop_resolution(*shape0, maxdim, patch), crop_resolution(*shape1, maxdim, patch)
    grid0 = fit_windows(window_grid(*shape0, maxdim, overlap), *shape0, size0)
    grid1 = fit_windows(window_grid(*shape1, maxdim, overlap), *shape1, size1)
    a0, a1, wa = match_windows(grid0, shape1, pts0, pts1, size1)  # windows of image 0 and their partners
    b1, b0, wb = match_windows(grid1, shape0, pts1, pts0, size0)  # windows of image 1 and theirs
    cells0, cells1, weights = np.concatenate([a0, b0]), np.concatenate([a1, b1]), np.concatenate([wa, wb])
    if not len(weights):
        return cells0.reshape(0, 4), cells1.reshape(0, 4)
    order = greedy_cover(weights)
    return cells0[order], cells1[order]


def cut(image: np.ndarray, cell) -> np.ndarray:
    """The window ``cell`` of an ``[H, W, ...]`` image (native resolution, no resampling)."""
    x0, y0, x1, y1 = (int(v) for v in cell)
    return image[y0:y1, x0:x1]
