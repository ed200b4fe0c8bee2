"""Small training workloads for the multi-device checks (``tests/workers/sharding_worker.py``),
``bench/scaling_bench.py`` and the remat checks (:func:`remat_loss_and_grads`).

:func:`build_standin` is a stand-in with the trainer's shape: a state pytree (trainable ``params``, a ``frozen``
backbone subtree that gets no gradient, BatchNorm ``batch_stats``, AdamW ``opt_state``, ``step``, ``rng``)
and a pure ``train_step(state, batch) -> (state, metrics)`` (:func:`standin_train_step`), with convs, SPIDER's
BatchNorm in train mode, dropout and gradient clipping; :func:`standin_batch` gives its batches.
:func:`build_real` is the real warp-head train step on the tiny model. JAX is imported inside the functions,
so a caller can still set ``XLA_FLAGS`` (fake devices) after importing this module.
"""

from __future__ import annotations

import numpy as np

BATCH = 16  # global batch: divisible by 8 devices
HW = 8


def build_standin(seed: int = 0):
    """``(graphdef, tx, state)`` of the stand-in; ``state`` is the full train-state pytree."""
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from spider_jax.models.layers import BatchNorm

    class Backbone(nnx.Module):  # frozen: a stride-2 conv stem
        def __init__(self, rngs):
            self.conv = nnx.Conv(3, 16, (3, 3), strides=2, padding="SAME", rngs=rngs)

        def __call__(self, x):
            return jax.nn.gelu(self.conv(x))

    class Head(nnx.Module):  # trainable: conv-BN-gelu-dropout-conv on both views' features
        def __init__(self, rngs):
            self.conv1 = nnx.Conv(32, 64, (3, 3), padding="SAME", use_bias=False, rngs=rngs)
            self.bn = BatchNorm(64)
            self.bn.mode = "train"
            self.drop = nnx.Dropout(0.2)
            self.conv2 = nnx.Conv(64, 2, (3, 3), padding="SAME", rngs=rngs)

        def __call__(self, f0, f1, key):
            h = jax.nn.gelu(self.bn(self.conv1(jnp.concatenate([f0, f1], axis=-1))))
            return self.conv2(self.drop(h, rngs=nnx.Rngs(dropout=key)))

    class StandIn(nnx.Module):
        def __init__(self, rngs):
            self.backbone = Backbone(rngs)
            self.head = Head(rngs)

    model = StandIn(nnx.Rngs(seed))
    frozen_filter = nnx.All(nnx.Param, nnx.PathContains("backbone"))
    graphdef, frozen, params, stats = nnx.split(model, frozen_filter, nnx.Param, nnx.BatchStat)
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(3e-3, weight_decay=0.05))
    state = {
        "params": params,
        "frozen": frozen,
        "batch_stats": stats,
        "opt_state": tx.init(params),
        "step": jnp.zeros((), jnp.int32),
        "rng": jax.random.key(seed + 1),
    }
    return graphdef, tx, state


def standin_train_step(graphdef, tx):
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    def train_step(state, batch):
        rng, key = jax.random.split(state["rng"])

        def loss_fn(params):
            model = nnx.merge(graphdef, state["frozen"], params, state["batch_stats"], copy=True)
            f0 = jax.lax.stop_gradient(model.backbone(batch["image0"]))
            f1 = jax.lax.stop_gradient(model.backbone(batch["image1"]))
            flow = model.head(f0, f1, key)
            loss = jnp.mean(optax.losses.huber_loss(flow, batch["flow"]))
            return loss, nnx.state(model, nnx.BatchStat)

        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new = {**state, "params": params, "batch_stats": stats, "opt_state": opt_state, "rng": rng}
        new["step"] = state["step"] + 1
        return new, {"loss": loss, "grad_norm": optax.tree.norm(grads)}

    return train_step


def standin_batch(i: int, n: int = BATCH, hw: int = HW) -> dict[str, np.ndarray]:
    """Global batch ``i``; samples differ in mean and scale so that per-shard BatchNorm stats would differ."""
    r = np.random.default_rng(1000 + i)
    offset = np.linspace(-2, 2, n, dtype=np.float32)[:, None, None, None]
    scale = np.linspace(0.5, 2, n, dtype=np.float32)[:, None, None, None]
    return {
        "image0": (r.standard_normal((n, hw, hw, 3), np.float32) * scale + offset).astype(np.float32),
        "image1": r.standard_normal((n, hw, hw, 3), np.float32),
        "flow": r.uniform(-1, 1, (n, hw // 2, hw // 2, 2)).astype(np.float32),
    }


def build_real(batch_size: int = 8, size_hw=(64, 64), steps: int = 2):
    """The real warp-head train step on the ``MICRO_MODEL`` config at ``size_hw = (h, w)``:
    ``(train_step, state, batches)``."""
    from flax import nnx

    from spider_jax.config import MICRO_MODEL
    from spider_jax.data.pipeline import DataConfig, SourceConfig, fixed_batches
    from spider_jax.models.spider import SPIDER
    from spider_jax.train.config import OptimConfig, TrainConfig
    from spider_jax.train.optim import make_optimizer
    from spider_jax.train.step import init_state, make_train_step

    source = SourceConfig("synthetic", length=batch_size * steps, render_hw=size_hw)
    data = DataConfig(sources=(source,), batch_size=batch_size, resolutions=(size_hw,))
    cfg = TrainConfig(head="warp", model=MICRO_MODEL, data=data, eval_source=source, steps=100,
                      optim=OptimConfig(lr=1e-3, warmup_steps=1))  # fmt: skip
    tx = make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone)
    graphdef, _, state = init_state(SPIDER(MICRO_MODEL, rngs=nnx.Rngs(0)), cfg, tx)
    batches = fixed_batches(source, batch_size * steps, size_hw, batch_size)
    return make_train_step(graphdef, tx, cfg), state, batches


def remat_loss_and_grads(cfg, batch, *, run: bool = True, backbone_only: bool = False):
    """The gradients of the trained parameters as the train step takes them (the model merged from
    ``init_state``'s state, ``cfg.remat`` applied there), lowered once: ``barriers``, the number of
    ``optimization_barrier`` ops of the lowered program (one per remat unit) and ``(loss, grads)`` of the
    compiled program (``None`` unless ``run``). The loss is the warp loss of ``batch``, or with ``backbone_only``
    a scalar of the backbone's outputs (encoder and both decoders, for ``batch``'s two images): its gradients
    of the trained backbone's leaves are the backbone's own backward pass, without compiling the heads'.
    Returns ``(model, barriers, result)``, ``model`` with its remat flags as ``init_state`` set them."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from spider_jax.train import step as S
    from spider_jax.train.optim import make_optimizer
    from spider_jax.train.trainer import build_model

    tx = make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone)
    model = build_model(cfg)
    graphdef, _, state = S.init_state(model, cfg, tx)

    def backbone_loss(m, batch):
        bb, grids = m.backbone, []
        enc = []
        for img in (batch["img0"], batch["img1"]):
            e = bb.encode(img)["out"]
            enc.append(e)
            grids.append((img.shape[1] // bb.cfg.patch_size, img.shape[2] // bb.cfg.patch_size))
        outs = [*enc, *bb.decode(*enc, *grids)["out"]]
        return sum(jnp.mean(jnp.sin(3.0 * o)) for o in outs)  # a cotangent that varies across every output

    def loss(params, batch_stats, frozen, batch):
        m = nnx.merge(graphdef, *jax.tree.map(jnp.asarray, (params, batch_stats, frozen)))
        return backbone_loss(m, batch) if backbone_only else S.warp_loss(m, batch)[0]

    args = (state["params"], state["batch_stats"], state["frozen"], batch)
    lowered = jax.jit(jax.value_and_grad(loss)).lower(*args)
    barriers = lowered.as_text().count("optimization_barrier")
    return model, barriers, (lowered.compile()(*args) if run else None)
