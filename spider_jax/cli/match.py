"""``spider-match`` (``python -m spider_jax.demo``): draw SPIDER matches between two images.

    spider-match A.jpg B.jpg --weights weights/spider --out matches.png [--warp-out warp.png]
    spider-match --synthetic --random-weights --out matches.png     # no data, no weights

The drawing, the match list and the warp image: :mod:`spider_jax.demo` (its docstring says what each holds).
"""

from __future__ import annotations

import argparse
import os
import sys

from spider_jax import demo


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-match", description=demo.__doc__.split("\n\n")[0])
    ap.add_argument("image0", nargs="?", help="the first image (any format OpenCV/PIL read); not with --synthetic")
    ap.add_argument("image1", nargs="?", help="the second image; not with --synthetic")
    ap.add_argument("--weights", help="converted spider_jax checkpoint directory (required unless --random-weights)")
    ap.add_argument("--random-weights", action="store_true", help="random weights (pipeline smoke test)")
    ap.add_argument("--config", help="SpiderConfig/fixture JSON for --random-weights (default: the released model)")
    ap.add_argument("--synthetic", action="store_true", help="use a generated pair instead of two images")
    ap.add_argument("--res", default="low", choices=("low", "high"),
                    help="low: 512 (default); high: 512, then 1600 refinement")  # fmt: skip
    ap.add_argument("--ensemble", default="concat", choices=("concat", "balanced"),
                    help="how the two heads' matches combine: concat (default, the paper's) or balanced")  # fmt: skip
    ap.add_argument(
        "--max-draw",
        "--max-lines",
        dest="max_draw",
        type=int,
        default=300,
        help="matches drawn, spread over image 0 (default 300; all are written to --matches-out)",
    )
    ap.add_argument("--colour", default="conf", choices=("conf", "head"),
                    help="colour the lines by confidence (conf, default) or by head (head)")  # fmt: skip
    ap.add_argument("--matches-out", help="the full match list (.npz; default: <out>_matches.npz)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the match sampling and the drawn subset (default 0)")
    ap.add_argument("--out", default="matches.png", help="the drawing (.png or .jpg; default matches.png)")
    ap.add_argument("--warp-out", help="also write the warp visualisation here (.png or .jpg)")
    return ap


def _images(args):
    if args.synthetic:
        from spider_jax.data.synthetic import make_pair

        pair = make_pair(0, H=384, W=512)
        return pair["image0"], pair["image1"]
    if not (args.image0 and args.image1):
        raise ValueError("give two images, or --synthetic for a generated pair")
    from spider_jax.preprocess import load_image

    return load_image(args.image0), load_image(args.image1)


def _check_outputs(args) -> str:
    """The output paths, checked before the model is built: image files (a format OpenCV writes), not a
    folder, not one of the input images, not each other. Returns the ``--matches-out`` path."""
    import cv2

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


def _matcher(args):
    """The SPIDER matcher of ``--weights`` (or random weights); says on stderr that the first match compiles."""
    if not args.weights and not args.random_weights:
        raise ValueError("--weights DIR is required (random weights draw noise); --random-weights forces them")
    from spider_jax.matchers import make_matcher

    print("building SPIDER and compiling its pass (XLA; a minute or more on a CPU) ...", file=sys.stderr, flush=True)
    return make_matcher("spider", args.weights, args.random_weights, args.config, args.res).matcher


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        img0, img1 = _images(args)
        matches_out = _check_outputs(args)
        matcher = _matcher(args)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    import cv2
    import jax

    result = matcher.match(img0, img1, res=args.res)
    matches = matcher.match_keypoints(result, jax.random.key(args.seed), ensemble=args.ensemble)
    cv2.imwrite(args.out, demo.draw_matches(img0, img1, matches, args.max_draw, args.seed, args.colour)[..., ::-1])
    demo.save_matches(matches_out, matches)
    if args.warp_out:
        cv2.imwrite(args.warp_out, demo.draw_warp(img0, img1, result)[..., ::-1])
    n_desc = int((matches.source == 0).sum())
    print(
        f"{len(matches)} matches ({n_desc} descriptor, {len(matches) - n_desc} warp); drew "
        f"{min(args.max_draw, len(matches))} in {args.out}; all of them in {matches_out}"
    )
    return 0
