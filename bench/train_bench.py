"""Training-step benchmark of the full ``warp_head`` configuration (released widths, frozen backbone).

    PYTHONPATH=. python bench/train_bench.py [--size 256x320] [--batch 1] [--runs 2] [--stages]
                                             [--precision float32|official|bfloat16] [--remat none|heads|full]

Times the jitted, donated ``train_step`` of ``spider_jax/configs/warp_head.py`` (batch ``--batch`` pairs, symmetrised
to ``2 x batch`` ordered pairs) on synthetic pairs of ``--size`` (HxW): model build, compile, the median
of ``--runs`` steps and the peak RSS. ``--stages`` first times, each jitted on its own, the frozen backbone
(encoder + both decoders, forward only), the VGG trunk (forward + backward) and the warp head + loss
(forward + backward), to show what dominates. Prints one JSON object per line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time

import jax
import jax.numpy as jnp
from flax import nnx

from spider_jax.bench import peak_rss_gb
from spider_jax.bench import timed as bench_timed
from spider_jax.data.pipeline import SourceConfig, fixed_batches, put_batch
from spider_jax.models.policy import PRECISIONS, REMATS, apply_policy
from spider_jax.models.spider import FINE_SCALES, swap_halves
from spider_jax.train import step as S
from spider_jax.train.config import load_config
from spider_jax.train.losses import robust_losses
from spider_jax.train.optim import make_optimizer
from spider_jax.train.trainer import build_model


def emit(**row) -> None:
    print(json.dumps(row), flush=True)


def median_timed(fn, args, runs: int):
    """``(compile_s, first_run_s, median_run_s)``; ``fn`` is jitted here, every run blocks on its outputs,
    the first run is timed apart (it is slow on XLA:CPU; ``spider_jax.bench.timed``)."""
    compile_s, first_s, times = bench_timed(jax.jit(fn), *args, runs=runs)
    return compile_s, first_s, statistics.median(times)


def bench_step(cfg, batch, runs: int) -> dict:
    t0 = time.perf_counter()
    tx = make_optimizer(cfg.optim, cfg.steps)
    graphdef, _, state = S.init_state(build_model(cfg), cfg, tx)
    build_s = time.perf_counter() - t0
    step = jax.jit(S.make_train_step(graphdef, tx, cfg), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    compile_s, times = time.perf_counter() - t0, []
    for _ in range(runs):
        t0 = time.perf_counter()
        state, metrics = compiled(state, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    n_params = sum(x.size for x in jax.tree.leaves(state["params"]))
    n_frozen = sum(x.size for x in jax.tree.leaves(state["frozen"]))
    # The first step is slow on XLA:CPU (see spider_jax.bench.timed): the median leaves it out.
    steady = times[1:] or times
    return dict(build_s=build_s, compile_s=compile_s, step_s=statistics.median(steady), steps=times,
                trainable_params=n_params, frozen_params=n_frozen, loss=float(metrics["loss"]))  # fmt: skip


def bench_stages(cfg, batch, runs: int, common: dict) -> None:
    """Backbone forward, VGG forward + backward, warp head + loss forward + backward, each on its own
    (one JSON row per stage as soon as it is measured)."""
    model = build_model(cfg)
    apply_policy(model, precision=cfg.precision, remat=cfg.remat)
    S.set_modes(model, cfg, "train")
    img0, img1 = batch["img0"], batch["img1"]
    img = jnp.concatenate([img0, img1])
    gd, everything = nnx.split(model)
    gd_vgg, vgg = nnx.split(model.cnn1)
    gd_wh, wh = nnx.split(model.warp_head)

    def report(stage, result):
        compile_s, first_s, run_s = result
        emit(what="stage", stage=stage, **common, compile_s=compile_s, first_run_s=first_s, run_s=run_s,
             peak_rss_gb=peak_rss_gb())  # fmt: skip

    def backbone(s, img0, img1):  # the model's pass without heads: encoder + both decoders
        return nnx.merge(gd, s).both_orders(img0, img1, heads=())["feat16"]

    report("backbone_fwd", median_timed(backbone, (everything, img0, img1), runs))
    f0_16, f1_16 = jax.jit(backbone)(everything, img0, img1)

    def vgg_loss(s, img):
        return sum(jnp.mean(f) for f in nnx.merge(gd_vgg, *jax.tree.map(jnp.asarray, (s,)))(img))

    report("vgg_fwd_bwd", median_timed(jax.grad(vgg_loss), (vgg, img), runs))
    feats = jax.jit(lambda s, img: nnx.merge(gd_vgg, *jax.tree.map(jnp.asarray, (s,)))(img))(vgg, img)
    geo = [S._orders(batch, f"{k}0", f"{k}1") for k in ("depth", "cam2world", "K")]

    def head_loss(s, feats, f0_16, f1_16):
        head = nnx.merge(gd_wh, *jax.tree.map(jnp.asarray, (s,)))
        proj = {sc: head.project(sc, f) for sc, f in zip(FINE_SCALES, feats)}
        p0, p1 = {**proj, 16: head.project(16, f0_16)}, {**swap_halves(proj), 16: head.project(16, f1_16)}
        (d0, d1), (t0, t1), (k0, k1) = geo
        return robust_losses(head.decode(p0, p1), d0, d1, t0, t1, k0, k1, cfg.warp_loss)[0]

    report("warp_head_fwd_bwd", median_timed(jax.grad(head_loss), (wh, feats, f0_16, f1_16), runs))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", default="256x320", help="HxW, multiples of 16")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--precision", default="float32", choices=PRECISIONS)
    p.add_argument("--remat", default="none", choices=REMATS)
    p.add_argument("--stages", action="store_true")
    args = p.parse_args(argv)
    h, w = (int(v) for v in args.size.split("x"))
    cfg = dataclasses.replace(load_config("warp_head"), precision=args.precision, remat=args.remat)
    source = SourceConfig("synthetic", length=args.batch, render_hw=(h, w))
    batch = put_batch(fixed_batches(source, args.batch, (h, w), args.batch)[0])
    common = dict(size=args.size, batch=args.batch, precision=args.precision, remat=args.remat)
    common["device"] = str(jax.devices()[0])
    if args.stages:
        bench_stages(cfg, batch, args.runs, common)
    emit(what="train_step", **common, **bench_step(cfg, batch, args.runs), peak_rss_gb=peak_rss_gb())
    return 0


if __name__ == "__main__":
    sys.exit(main())
