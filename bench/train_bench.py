"""Training-step benchmark of the full ``warp_head`` configuration (released widths, frozen backbone).

    PYTHONPATH=. python bench/train_bench.py [--size 256x320] [--batch 1] [--runs 2] [--stages]
        [--config warp_head|warp_head_tiny] [--precision float32|official|bfloat16] [--remat none|heads|full]
        [--grad-accum N] [--cache-dir DIR] [--out FILE]

Times the jitted, donated ``train_step`` of ``spider_jax/configs/<config>.py`` (batch ``--batch`` pairs, in both
orders: ``2 x batch`` ordered pairs) on synthetic pairs of ``--size`` (HxW): model build, compile, the median
of ``--runs`` steps, pairs/s, the peak RSS and peak device memory (accelerators), XLA's FLOPs of the step
and the MFU they give against the device's dense peak for the precision (``spider_jax.bench.peak_tflops``;
XLA counts rematerialised work too, so with ``--remat`` this is a hardware FLOP rate). ``--precision``,
``--remat`` and ``--grad-accum`` default to the config's (``warp_head``: bfloat16, heads, 4; ``--batch`` must
be a multiple of ``--grad-accum``). ``--stages`` first times, each jitted on its own, the frozen backbone
(encoder + both decoders, forward only), the VGG trunk (forward + backward) and the warp head + loss
(forward + backward), to show what dominates. Prints one JSON object per line (and appends it to ``--out``).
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

from spider_jax import configs
from spider_jax.bench import (
    compiled_memory,
    device_memory,
    float32_matmul_mode,
    peak_rss_gb,
    peak_tflops,
    xla_flops,
)
from spider_jax.bench import timed as bench_timed
from spider_jax.data.pipeline import SourceConfig, fixed_batches, put_batch
from spider_jax.models.policy import PRECISIONS, REMATS, apply_policy
from spider_jax.models.spider import FINE_SCALES, swap_halves
from spider_jax.train import step as S
from spider_jax.train.losses import robust_losses
from spider_jax.train.optim import make_optimizer
from spider_jax.train.trainer import build_model

OUT: list[str] = []  # --out: the file every row is appended to as well


def emit(**row) -> None:
    line = json.dumps(row)
    print(line, flush=True)
    for path in OUT:
        with open(path, "a") as f:
            f.write(line + "\n")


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
    step_s = statistics.median(steady)
    flops = xla_flops(compiled)
    matmul = float32_matmul_mode()
    peak, basis = peak_tflops(str(jax.devices()[0].device_kind), cfg.precision, matmul["float32_matmul"])
    pairs = next(iter(batch.values())).shape[0]
    return dict(build_s=build_s, compile_s=compile_s, step_s=step_s, steps=times,
                pairs_per_s=pairs / step_s, xla_tflop_per_step=flops / 1e12 if flops else None,
                tflops_per_s=flops / step_s / 1e12 if flops else None, peak_tflops=peak, peak_basis=basis,
                mfu=flops / step_s / 1e12 / peak if flops and peak else None, **matmul,
                trainable_params=n_params, frozen_params=n_frozen, loss=float(metrics["loss"]),
                **compiled_memory(compiled), **device_memory())  # fmt: skip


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
        return nnx.merge(gd, s).both_orders_stacked(img0, img1, heads=())["feat16"]

    report("backbone_fwd", median_timed(backbone, (everything, img0, img1), runs))
    f0_16, f1_16 = jax.jit(backbone)(everything, img0, img1)

    def vgg_loss(s, img):
        return sum(jnp.mean(f) for f in nnx.merge(gd_vgg, *jax.tree.map(jnp.asarray, (s,)))(img))

    report("vgg_fwd_bwd", median_timed(jax.grad(vgg_loss), (vgg, img), runs))
    feats = jax.jit(lambda s, img: nnx.merge(gd_vgg, *jax.tree.map(jnp.asarray, (s,)))(img))(vgg, img)
    geo = [S.both_orders_fields(batch, f"{k}0", f"{k}1") for k in ("depth", "cam2world", "K")]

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
    p.add_argument("--config", default="warp_head", help="a train config name (spider_jax/configs)")
    p.add_argument("--precision", choices=PRECISIONS, help="default: the config's")
    p.add_argument("--remat", choices=REMATS, help="default: the config's")
    p.add_argument("--grad-accum", type=int, help="micro-batches per step (default: the config's)")
    p.add_argument("--stages", action="store_true")
    p.add_argument("--cache-dir", help="persistent compilation cache directory")
    p.add_argument("--out", help="also append every JSON line to this file")
    args = p.parse_args(argv)
    if args.out:
        OUT.append(args.out)
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    h, w = (int(v) for v in args.size.split("x"))
    cfg = configs.load(args.config)
    policy = {"precision": args.precision, "remat": args.remat, "grad_accum": args.grad_accum}
    # data.batch_size only has to be a multiple of grad_accum here (the step runs on --batch pairs)
    data = dataclasses.replace(cfg.data, batch_size=args.batch)
    cfg = dataclasses.replace(cfg, data=data, **{k: v for k, v in policy.items() if v is not None})
    source = SourceConfig("synthetic", length=args.batch, render_hw=(h, w))
    batch = put_batch(fixed_batches(source, args.batch, (h, w), args.batch)[0])
    common = dict(config=args.config, size=args.size, batch=args.batch, precision=cfg.precision, remat=cfg.remat,
                  grad_accum=cfg.grad_accum, jax=jax.__version__)  # fmt: skip
    common["device"] = str(jax.devices()[0])
    common["device_kind"] = str(jax.devices()[0].device_kind)
    if args.stages:
        bench_stages(cfg, batch, args.runs, common)
    emit(what="train_step", **common, **bench_step(cfg, batch, args.runs), peak_rss_gb=peak_rss_gb())
    return 0


if __name__ == "__main__":
    sys.exit(main())
