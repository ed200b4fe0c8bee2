"""Draw SPIDER matches between two images.

    python -m spider_jax.demo A.jpg B.jpg --weights weights/spider --out matches.png [--warp-out warp.png]
    python -m spider_jax.demo --synthetic --random-weights --out matches.png     # no data, no weights

``matches.png``: both original images side by side, a random subset of the matches as lines (green:
descriptor matches, orange: warp samples). ``--warp-out``: image 1 warped into
image 0 by the dense 0->1 warp and blended with white where the certainty is low, next to image 0.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from spider_jax.api import Matches, MatchResult, SpiderMatcher
from spider_jax.eval import load_model_config
from spider_jax.ops.sampling import grid_sample
from spider_jax.preprocess import load_image


def side_by_side(img0, img1) -> np.ndarray:
    """``[max(H0, H1), W0 + W1, 3]`` uint8 canvas, both images top-aligned."""
    h = max(img0.shape[0], img1.shape[0])
    canvas = np.zeros((h, img0.shape[1] + img1.shape[1], 3), np.uint8)
    canvas[: img0.shape[0], : img0.shape[1]] = img0
    canvas[: img1.shape[0], img0.shape[1] :] = img1
    return canvas


def draw_matches(img0, img1, matches: Matches, max_lines: int = 300, seed: int = 0) -> np.ndarray:
    """RGB uint8 drawing of ``max_lines`` random matches (pixels of the original images, centres at i+0.5)."""
    canvas = side_by_side(img0, img1)
    rng = np.random.default_rng(seed)
    pick = rng.permutation(len(matches))[:max_lines]
    for i in pick:
        p0 = tuple(int(v) for v in np.round(matches.kpts0[i] - 0.5))
        p1 = tuple(int(v) for v in np.round(matches.kpts1[i] - 0.5 + [img0.shape[1], 0]))
        colour = (0, 255, 0) if matches.source[i] == 0 else (255, 140, 0)
        cv2.line(canvas, p0, p1, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, colour, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, colour, -1, cv2.LINE_AA)
    return canvas


def draw_warp(img0, img1, result: MatchResult) -> np.ndarray:
    """Image 0 (at the warp resolution) next to image 1 sampled at ``warp12`` and blended with white by
    ``certainty12`` (the official demo's visualisation)."""
    (h0, w0), (h1, w1) = result.warp_shape0, result.warp_shape1
    a = cv2.resize(img0, (w0, h0), interpolation=cv2.INTER_AREA)
    b = jnp.asarray(cv2.resize(img1, (w1, h1), interpolation=cv2.INTER_AREA), jnp.float32)
    warped = np.asarray(grid_sample(b[None], result.warp12[None, ..., 2:]))[0]
    cert = np.asarray(result.certainty12)[..., None]
    blend = cert * warped + (1 - cert) * 255.0
    return side_by_side(a, np.clip(blend, 0, 255).astype(np.uint8))


def _images(args):
    if args.synthetic:
        from spider_jax.data.synthetic import make_pair

        pair = make_pair(0, H=384, W=512)
        return pair["image1"], pair["image2"]
    if not (args.image0 and args.image1):
        raise ValueError("give two images, or --synthetic for a generated pair")
    return load_image(args.image0), load_image(args.image1)


def _matcher(args) -> SpiderMatcher:
    if args.weights:
        return SpiderMatcher.from_pretrained(args.weights)
    if not args.random_weights:
        raise ValueError("--weights DIR is required (random weights draw noise); --random-weights forces them")
    return SpiderMatcher.from_config(load_model_config(args.config) if args.config else None)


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
    ap.add_argument("--max-lines", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="matches.png")
    ap.add_argument("--warp-out", help="also write the warp visualisation here")
    args = ap.parse_args(argv)
    try:
        matcher = _matcher(args)
        img0, img1 = _images(args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    result = matcher.match(img0, img1, res=args.res)
    matches = matcher.match_keypoints(result, jax.random.key(args.seed), ensemble=args.ensemble)
    cv2.imwrite(args.out, draw_matches(img0, img1, matches, args.max_lines, args.seed)[..., ::-1])
    if args.warp_out:
        cv2.imwrite(args.warp_out, draw_warp(img0, img1, result)[..., ::-1])
    print(f"{len(matches)} matches ({int((matches.source == 0).sum())} descriptor) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
