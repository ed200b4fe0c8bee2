"""Draw SPIDER matches between two images.

    spider-match A.jpg B.jpg --weights weights/spider --out matches.png [--warp-out warp.png]
    spider-match --synthetic --random-weights --out matches.png     # no data, no weights
    python -m spider_jax.demo ...                                   # the same command (spider_jax.cli.match)

``matches.png``: both original images side by side and at most ``--max-draw`` matches (default 300) as lines,
spread over image 0 (the most confident match of each cell of a grid first), coloured by confidence
(``--colour conf``: its percentile within its head, blue = low, red = high) or by head (``--colour head``:
green descriptor, orange warp), with a legend. Every match goes to ``--matches-out`` (default
``<out>_matches.npz``: ``kpts0``, ``kpts1`` in pixels of the original images, ``conf``, ``source`` 0
descriptor / 1 warp), and the demo prints where. ``--warp-out``: image 1 warped into image 0 by the dense
0->1 warp and blended with white where the certainty is low, next to image 0.
"""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from spider_jax.api import Matches, MatchResult
from spider_jax.ops.sampling import grid_sample


def side_by_side(img0, img1) -> np.ndarray:
    """``[max(H0, H1), W0 + W1, 3]`` uint8 canvas, both images top-aligned."""
    h = max(img0.shape[0], img1.shape[0])
    canvas = np.zeros((h, img0.shape[1] + img1.shape[1], 3), np.uint8)
    canvas[: img0.shape[0], : img0.shape[1]] = img0
    canvas[: img1.shape[0], img0.shape[1] :] = img1
    return canvas


HEAD_COLOURS = {0: ((0, 255, 0), "descriptor"), 1: ((255, 140, 0), "warp")}  # RGB


def spread_subset(kpts0, conf, n: int, shape0, seed: int = 0) -> np.ndarray:
    """Indices of at most ``n`` matches spread over image 0: a grid of about ``n`` cells, and the matches
    of each cell ranked by confidence; all best-of-cell matches come before any second-best, and so on
    (ties at a rank broken at random)."""
    if len(kpts0) <= n:
        return np.arange(len(kpts0))
    h, w = shape0[:2]
    gx = max(1, round(np.sqrt(n * w / h)))
    gy = max(1, round(n / gx))
    cx = np.clip((kpts0[:, 0] / w * gx).astype(int), 0, gx - 1)
    cy = np.clip((kpts0[:, 1] / h * gy).astype(int), 0, gy - 1)
    cell = cy * gx + cx
    order = np.lexsort((-np.asarray(conf, np.float64), cell))  # by cell, most confident first
    first = np.r_[0, np.flatnonzero(np.diff(cell[order])) + 1]
    rank = np.empty(len(cell), int)
    rank[order] = np.arange(len(cell)) - np.repeat(first, np.diff(np.r_[first, len(cell)]))
    tie = np.random.default_rng(seed).random(len(cell))
    return np.lexsort((tie, rank))[:n]


def confidence_percentile(matches: Matches) -> np.ndarray:
    """``[N]`` in ``[0, 1]``: each match's confidence rank within its head (the heads' scales differ)."""
    out = np.zeros(len(matches))
    for head in np.unique(matches.source):
        idx = np.flatnonzero(matches.source == head)
        out[idx[np.argsort(np.argsort(matches.conf[idx], kind="stable"), kind="stable")]] = np.arange(len(idx))
        out[idx] /= max(len(idx) - 1, 1)
    return out


def _turbo(values) -> np.ndarray:
    """``[N, 3]`` RGB uint8 of ``values`` in ``[0, 1]`` (OpenCV's turbo colour map)."""
    grey = np.clip(np.round(np.asarray(values) * 255), 0, 255).astype(np.uint8)[:, None]
    return cv2.applyColorMap(grey, cv2.COLORMAP_TURBO)[:, 0, ::-1]


def _legend(canvas, colour_by: str, counts: dict) -> None:
    """A legend box in the top-left corner of ``canvas`` (in place)."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    if colour_by == "head":
        rows = [(HEAD_COLOURS[k][0], f"{HEAD_COLOURS[k][1]} ({counts.get(k, 0)})") for k in HEAD_COLOURS]
        cv2.rectangle(canvas, (2, 2), (150, 8 + 14 * len(rows)), (255, 255, 255), -1)
        for i, (colour, text) in enumerate(rows):
            y = 14 + 14 * i
            cv2.line(canvas, (6, y - 4), (22, y - 4), colour, 2, cv2.LINE_AA)
            cv2.putText(canvas, text, (26, y), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
        return
    cv2.rectangle(canvas, (2, 2), (190, 36), (255, 255, 255), -1)
    bar = _turbo(np.linspace(0, 1, 100))
    canvas[8:16, 6:106] = bar[None]
    cv2.putText(canvas, "low", (110, 16), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "high", (140, 16), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, "confidence (rank in its head)", (6, 30), font, 0.35, (0, 0, 0), 1, cv2.LINE_AA)


def draw_matches(img0, img1, matches: Matches, max_draw: int = 300, seed: int = 0, colour_by: str = "conf"):
    """RGB uint8 drawing of at most ``max_draw`` matches (:func:`spread_subset`; pixels of the original
    images, centres at i+0.5), coloured by ``'conf'`` (:func:`confidence_percentile`) or ``'head'``, with a
    legend."""
    if colour_by not in ("conf", "head"):
        raise ValueError(f"colour_by must be 'conf' or 'head', got {colour_by!r}")
    canvas = side_by_side(img0, img1)
    pick = spread_subset(matches.kpts0, confidence_percentile(matches), max_draw, img0.shape, seed)
    if colour_by == "conf":
        colours = _turbo(confidence_percentile(matches)[pick])
    else:
        colours = np.array([HEAD_COLOURS[int(k)][0] for k in matches.source[pick]]).reshape(-1, 3)
    for i, colour in zip(pick, colours.tolist(), strict=True):
        p0 = tuple(int(v) for v in np.round(matches.kpts0[i] - 0.5))
        p1 = tuple(int(v) for v in np.round(matches.kpts1[i] - 0.5 + [img0.shape[1], 0]))
        cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
    heads, counts = np.unique(matches.source[pick], return_counts=True)
    _legend(canvas, colour_by, dict(zip(heads.tolist(), counts.tolist(), strict=True)))
    return canvas


def save_matches(path, matches: Matches) -> None:
    """Every match as ``.npz``: ``kpts0``, ``kpts1`` (pixels of the original images), ``conf``, ``source``."""
    np.savez(path, kpts0=matches.kpts0, kpts1=matches.kpts1, conf=matches.conf, source=matches.source)


def draw_warp(img0, img1, result: MatchResult) -> np.ndarray:
    """Image 0 (at the warp resolution) next to image 1 sampled at ``warp_0to1`` and blended with white by
    ``certainty_0to1`` (the official demo's visualisation)."""
    (h0, w0), (h1, w1) = result.warp_shape0, result.warp_shape1
    a = cv2.resize(img0, (w0, h0), interpolation=cv2.INTER_AREA)
    b = jnp.asarray(cv2.resize(img1, (w1, h1), interpolation=cv2.INTER_AREA), jnp.float32)
    warped = np.asarray(grid_sample(b[None], result.warp_0to1[None, ..., 2:]))[0]
    cert = np.asarray(result.certainty_0to1)[..., None]
    blend = cert * warped + (1 - cert) * 255.0
    return side_by_side(a, np.clip(blend, 0, 255).astype(np.uint8))


if __name__ == "__main__":  # python -m spider_jax.demo: the command (spider-match) lives in spider_jax.cli
    from spider_jax.cli.match import main

    raise SystemExit(main())
