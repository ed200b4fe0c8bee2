"""``spider-app`` (``python -m spider_jax.app``): the web app, a Match and a Calibrate tab in the browser.

    spider-app --weights weights/spider            # http://127.0.0.1:7860
    spider-app --random-weights --config micro     # try it without weights (random matches)

Serves on 127.0.0.1 unless ``--host`` says otherwise; a public gradio share link only with ``--share``.
Needs the ``[app]`` extra (``pip install -e '.[app]'``: gradio). The page: :mod:`spider_jax.app`, docs/APP.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-app", description="The SPIDER web app: a Match and a Calibrate tab in "
                                 "the browser (docs/APP.md).")  # fmt: skip
    ap.add_argument("--weights", help="converted spider_jax checkpoint directory (required unless --random-weights)")
    ap.add_argument("--random-weights", action="store_true", help="random SPIDER weights (to try the app; the "
                    "matches are noise)")  # fmt: skip
    ap.add_argument("--config", help="architecture of --random-weights: a name (micro, released) or a "
                    "SpiderConfig/fixture JSON (default: the released model)")  # fmt: skip
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine "
                    "only; 0.0.0.0 exposes the app to the network)")  # fmt: skip
    ap.add_argument("--port", type=int, default=7860, help="port to listen on (default 7860)")
    ap.add_argument("--share", action="store_true", help="also open a public gradio share link (default: never)")
    ap.add_argument("--max-upload-mb", type=float, default=100.0,
                    help="the most one request uploads (and a zip holds), in MiB (default 100)")  # fmt: skip
    ap.add_argument("--max-images", type=int, default=30, help="the most images one calibration takes (default 30)")
    ap.add_argument("--num-matches", type=int, default=5000, help="SPIDER warp samples per pair (default 5000)")
    return ap


def _check(args) -> None:
    if not args.weights and not args.random_weights:
        raise ValueError("--weights DIR is required (random weights match noise); --random-weights forces them")
    if not args.max_upload_mb > 0:
        raise ValueError(f"--max-upload-mb must be positive, got {args.max_upload_mb}")
    if args.max_images < 2:
        raise ValueError(f"--max-images must be at least 2, got {args.max_images}")
    if importlib.util.find_spec("gradio") is None:
        raise ValueError("the web app needs gradio: pip install -e '.[app]'")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _check(args)
        from spider_jax.app import ui
        from spider_jax.app.handlers import AppSettings, SpiderApp
        from spider_jax.matchers import make_matcher

        print("building SPIDER (its first match compiles: a minute or more on a CPU) ...", file=sys.stderr, flush=True)
        matcher = make_matcher("spider", args.weights, args.random_weights, args.config).matcher
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    temp_root = ui.make_temp_root()
    ui.offline_environment(temp_root)  # before gradio is imported (ui.serve)
    settings = AppSettings(
        work_root=os.path.join(temp_root, "requests"), max_upload_mb=args.max_upload_mb, max_images=args.max_images,
        num_matches=args.num_matches, weights=os.path.abspath(args.weights) if args.weights else "random",
    )  # fmt: skip
    ui.serve(SpiderApp(matcher, settings), temp_root, args.host, args.port, args.share)
    return 0
