"""Warp EPE / PCK of a trained warp head on the real Middlebury *motorcycle* stereo pair (REAL_DATA.md).

    PYTHONPATH=. python bench/real_pair_eval.py --workdir runs/tiny [--size 48x64] [--steps 0 1000 3000]

Evaluates the model of ``DIR/config.json`` at its initialisation (step 0: the config's seed, as training
starts) and at every given checkpoint step (default: all in ``DIR/checkpoints``). The pair comes with
scikit-image (``skimage/data/motorcycle_{left,right}.png`` and ``motorcycle_disp.npz``: the left image's
disparity at 500x741, HxW); set ``SPIDER_TEST_DATA`` to a folder holding ``scikit-image/`` (``.ci/run``
installs it) or install scikit-image. Both images are resized to ``--size`` (HxW, default the config's
first training resolution) and the ground-truth warp of each left pixel centre is ``x - disparity``
(rectified: same row). Prints one JSON object per step: ``epe_px``, ``pck1/3/5`` (pixels of ``--size``)
and the fraction of pixels with ground truth; first the identity warp as a reference.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from PIL import Image

from spider_jax.geometry.coords import normalized_grid
from spider_jax.train import step as S
from spider_jax.train.checkpoints import checkpoint_manager, restore_state
from spider_jax.train.config import TrainConfig, from_json
from spider_jax.train.metrics import warp_metrics
from spider_jax.train.optim import make_optimizer
from spider_jax.train.trainer import build_model


def find_motorcycle() -> Path:
    roots = [os.environ.get("SPIDER_TEST_DATA", ""), ".cache/test_data"]
    for root in filter(None, roots):
        d = Path(root) / "scikit-image" / "skimage" / "data"
        if (d / "motorcycle_disp.npz").is_file():
            return d
    try:
        import skimage

        d = Path(skimage.__file__).parent / "data"
        if (d / "motorcycle_disp.npz").is_file():
            return d
    except ImportError:
        pass
    raise SystemExit("motorcycle pair not found: set SPIDER_TEST_DATA (see .ci/run) or pip install scikit-image")


def load_pair(d: Path, h: int, w: int):
    """``(img0, img1 [1, h, w, 3] in [-1, 1], gt [1, h, w, 2] normalized, valid [1, h, w])``."""
    imgs = []
    for name in ("motorcycle_left.png", "motorcycle_right.png"):
        im = Image.open(d / name).convert("RGB")
        W0, H0 = im.size
        im = np.asarray(im.resize((w, h), Image.BICUBIC), np.float32) / 255.0
        imgs.append(((im - 0.5) / 0.5)[None])
    disp = np.load(d / "motorcycle_disp.npz")["arr_0"]
    if disp.shape != (H0, W0):
        raise SystemExit(f"disparity {disp.shape} does not match the left image {(H0, W0)}")
    x = (np.arange(w) + 0.5) * W0 / w  # pixel centres of the resized image, in original pixels
    y = (np.arange(h) + 0.5) * H0 / h
    d_at = disp[np.clip(y.astype(int), 0, H0 - 1)[:, None], np.clip(x.astype(int), 0, W0 - 1)[None]]
    x1 = (x[None] - d_at) * w / W0  # resized right-image pixels
    valid = np.isfinite(d_at) & (x1 >= 0) & (x1 < w)
    rows = np.broadcast_to(2 * (np.arange(h) + 0.5)[:, None] / h - 1, (h, w))
    gt = np.stack([2 * np.where(valid, x1, 0) / w - 1, rows], -1)[None]
    return (*imgs, gt.astype(np.float32), valid[None].astype(np.float32))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--size", help="HxW (multiples of 16); default: the config's first training resolution")
    p.add_argument("--steps", type=int, nargs="*", help="checkpoint steps (default: all); 0 = initialisation")
    args = p.parse_args(argv)
    cfg: TrainConfig = from_json((Path(args.workdir) / "config.json").read_text())
    if cfg.head != "warp":
        raise SystemExit(f"{args.workdir} trains the {cfg.head!r} head; this evaluates warp heads")
    h, w = (int(v) for v in args.size.split("x")) if args.size else cfg.data.resolutions[0]
    img0, img1, gt, valid = (jnp.asarray(a) for a in load_pair(find_motorcycle(), h, w))

    tx = make_optimizer(cfg.optim, cfg.steps)
    graphdef, eval_graphdef, state = S.init_state(build_model(cfg), cfg, tx)
    mgr = checkpoint_manager(args.workdir, cfg.keep_ckpts)
    steps = args.steps if args.steps is not None else [0, *mgr.all_steps()]

    @jax.jit
    def metrics(state):
        model = nnx.merge(eval_graphdef, state["params"], state["batch_stats"], state["frozen"])
        corresps = S.forward(model, {"img0": img0, "img1": img1}, "warp")["corresps"]
        return warp_metrics(corresps[1]["flow"][:1], gt, valid)

    # Reference: the identity warp (every pixel stays put) scores the disparity alone.
    grid = jnp.asarray(normalized_grid(h, w))[None]
    row = {k: float(v) for k, v in warp_metrics(grid, gt, valid).items()}
    print(json.dumps({"step": "identity warp", "size": f"{w}x{h}", **row}), flush=True)
    fresh = state
    for step in steps:
        if step == 0:
            current = fresh
        else:
            if step not in mgr.all_steps():
                raise SystemExit(f"no checkpoint {step} in {args.workdir} (has {list(mgr.all_steps())})")
            current = restore_state(mgr, fresh, step)
        row = {k: float(v) for k, v in metrics(current).items()}
        print(json.dumps({"step": step, "size": f"{w}x{h}", **row}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
