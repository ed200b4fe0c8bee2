"""Draw SPIDER matches between two images.

    python -m spider_jax.demo A.jpg B.jpg --weights weights/spider --out matches.png [--warp-out warp.png]
    python -m spider_jax.demo --synthetic --random-weights --out matches.png     # no data, no weights

``matches.png``: both original images side by side and at most ``--max-draw`` matches (default 300) as lines,
spread over image 0 (the most confident match of each cell of a grid first), coloured by confidence
(``--colour conf``: its percentile within its head, blue = low, red = high) or by head (``--colour head``:
green descriptor, orange warp), with a legend. Every match goes to ``--matches-out`` (default
``<out>_matches.npz``: ``kpts0``, ``kpts1`` in pixels of the original images, ``conf``, ``source`` 0
descriptor / 1 warp), and the demo prints where. ``--warp-out``: image 1 warped into image 0 by the dense
0->1 warp and blended with white where the certainty is low, next to image 0.
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from spider_jax.api import Matches, MatchResult, SpiderMatcher
from spider_jax.matchers import make_matcher
from spider_jax.ops.sampling import grid_sample
from spider_jax.preprocess import load_image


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


def _images(args):
    if args.synthetic:
        from spider_jax.data.synthetic import make_pair

        pair = make_pair(0, H=384, W=512)
        return pair["image0"], pair["image1"]
    if not (args.image0 and args.image1):
        raise ValueError("give two images, or --synthetic for a generated pair")
    return load_image(args.image0), load_image(args.image1)


def _check_outputs(args) -> str:
    """The output paths, checked before the model is built: image files (a format OpenCV writes), not a
    folder, not one of the input images, not each other. Returns the ``--matches-out`` path."""
    matches_out = args.matches_out or f"{os.path.splitext(args.out)[0]}_matches.npz"
    inputs = [p for p in (args.image0, args.image1) if p and not args.synthetic and os.path.exists(p)]
    outs = [("--out", args.out), ("--warp-out", args.warp_out), ("--matches-out", matches_out)]
    outs = [(flag, path) for flag, path in outs if path]
    for k, (flag, path) in enumerate(outs):
        if os.path.isdir(path):
            raise ValueError(f"{flag} {path} is a folder; give a file name")
        if any(os.path.samefile(path, p) for p in inputs if os.path.exists(path)):
            raise ValueError(f"{flag} {path} is an input image; refusing to overwrite it")
        if flag != "--matches-out" and not cv2.haveImageWriter(path):
            raise ValueError(f"{flag} {path}: no image format for this extension (use .png or .jpg)")
        for other_flag, other in outs[:k]:
            if os.path.abspath(other) == os.path.abspath(path):
                raise ValueError(f"{flag} and {other_flag} are the same file ({path})")
    return matches_out


def _matcher(args) -> SpiderMatcher:
    if not args.weights and not args.random_weights:
        raise ValueError("--weights DIR is required (random weights draw noise); --random-weights forces them")
    return make_matcher("spider", args.weights, args.random_weights, args.config, args.res).matcher


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spider_jax.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("image0", nargs="?")
    ap.add_argument("image1", nargs="?")
    ap.add_argument("--weights", help="converted spider_jax checkpoint directory")
    ap.add_argument("--random-weights", action="store_true", help="random weights (pipeline smoke test)")
    ap.add_argument("--config", help="SpiderConfig/fixture JSON for --random-weights")
    ap.add_argument("--synthetic", action="store_true", help="use a generated pair instead of two images")
    ap.add_argument("--res", default="low", choices=("low", "high"))
    ap.add_argument("--ensemble", default="concat", choices=("concat", "balanced"))
    ap.add_argument(
        "--max-draw",
        "--max-lines",
        dest="max_draw",
        type=int,
        default=300,
        help="matches drawn, spread over image 0 (default 300; all are written to --matches-out)",
    )
    ap.add_argument("--colour", default="conf", choices=("conf", "head"), help="colour by confidence or by head")
    ap.add_argument("--matches-out", help="the full match list (.npz; default: <out>_matches.npz)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="matches.png")
    ap.add_argument("--warp-out", help="also write the warp visualisation here")
    args = ap.parse_args(argv)
    try:
        img0, img1 = _images(args)
        matches_out = _check_outputs(args)
        matcher = _matcher(args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = matcher.match(img0, img1, res=args.res)
    matches = matcher.match_keypoints(result, jax.random.key(args.seed), ensemble=args.ensemble)
    cv2.imwrite(args.out, draw_matches(img0, img1, matches, args.max_draw, args.seed, args.colour)[..., ::-1])
    save_matches(matches_out, matches)
    if args.warp_out:
        cv2.imwrite(args.warp_out, draw_warp(img0, img1, result)[..., ::-1])
    n_desc = int((matches.source == 0).sum())
    print(
        f"{len(matches)} matches ({n_desc} descriptor, {len(matches) - n_desc} warp); drew "
        f"{min(args.max_draw, len(matches))} in {args.out}; all of them in {matches_out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
