"""Training losses and the pure train / eval steps, on the model's own forward pass.

The train state is a dict pytree of jax arrays, so a step can be jitted with in/out shardings:

================  ======================================================================================
``step``          int32 ``[]``, updates applied so far
``params``        ``nnx.State`` of the trainable ``Param``\\ s only: the trained head (``warp_head``, or
                  ``head1`` + ``head2``), when ``train_fine_encoder`` its VGG trunk (``cnn1``/``cnn2``),
                  and the backbone parts of ``train_backbone`` (``backbone.enc_*``, ``backbone.dec_*``)
``opt_state``     optax state over ``params``
``batch_stats``   ``nnx.State`` of every ``BatchStat`` (only the trained modules' change)
``frozen``        ``nnx.State`` of everything else (the backbone unless it trains): never differentiated,
                  not in the optimizer, not checkpointed (it is rebuilt from the initialisation on resume)
================  ======================================================================================

``train_step(state, batch) -> (state, metrics)`` with ``batch`` the device form of the schema in
:mod:`spider_jax.data.schema`. Batches are run in **both orders** here (:func:`both_orders_fields` for the
per-pair fields): the ``B`` pairs are run as ``2B`` ordered pairs ``[(0, 1); (1, 0)]`` by
:meth:`SPIDER.both_orders_stacked` — the pass inference and the parity tool run —, every image encoded once
for both orders. The step adds only the losses; the
precision and rematerialisation policies (``cfg.precision``, ``cfg.remat``; :mod:`spider_jax.models.policy`)
are static attributes of the model, set by :func:`init_state`, so they are part of the graphdef. A step
whose loss, gradient or update is not finite leaves the state unchanged and reports ``finite = False``;
the trainer then stops.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from spider_jax.geometry.gt import get_gt_warp
from spider_jax.models.backbone import BACKBONE_PARTS
from spider_jax.models.layers import set_bn_mode
from spider_jax.models.policy import apply_policy
from spider_jax.models.spider import HEADS, micro_batches
from spider_jax.train.config import TrainConfig
from spider_jax.train.losses import ROMA_CONFIG, WarpLossConfig, conf_matching_loss, robust_losses
from spider_jax.train.metrics import matching_accuracy, warp_metrics
from spider_jax.train.optim import schedule

# Per head of :data:`~spider_jax.models.spider.HEADS`: its modules and the VGG trunk that feeds it.
HEAD_MODULES = {"warp": ("warp_head",), "desc": ("head1", "head2")}
FINE_ENCODER = {"warp": "cnn1", "desc": "cnn2"}
assert set(HEAD_MODULES) == set(FINE_ENCODER) == set(HEADS)
CHECKPOINTED = ("step", "params", "opt_state", "batch_stats")


# ----------------------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------------------


def trainable_modules(cfg: TrainConfig) -> tuple[str, ...]:
    fine = (FINE_ENCODER[cfg.head],) if cfg.train_fine_encoder else ()
    return HEAD_MODULES[cfg.head] + fine


def _trained_backbone(cfg: TrainConfig):
    """The ``nnx`` filter of the backbone submodules that ``cfg.train_backbone`` trains."""
    names = {m for part in cfg.train_backbone for m in BACKBONE_PARTS[part]}
    return lambda path, _: len(path) > 1 and path[0] == "backbone" and path[1] in names


def _split(model, cfg: TrainConfig):
    """``(graphdef, params, batch_stats, frozen)``; the graphdef carries the BatchNorm modes. The backbone has
    LayerNorms only (no statistics), so training it changes no BatchNorm mode."""
    modules = [nnx.PathContains(m) for m in trainable_modules(cfg)]
    if cfg.train_backbone:
        modules.append(_trained_backbone(cfg))
    trainable = nnx.All(nnx.Param, nnx.Any(*modules))
    return nnx.split(model, trainable, nnx.BatchStat, ...)


def set_modes(model, cfg: TrainConfig, mode: str) -> None:
    """BatchNorm ``mode`` for the trained modules, ``'eval'`` (running statistics) for the rest."""
    set_bn_mode(model, "eval")
    for name in trainable_modules(cfg):
        set_bn_mode(getattr(model, name), mode)


def init_state(model, cfg: TrainConfig, tx: optax.GradientTransformation):
    """``(train_graphdef, eval_graphdef, state)`` of a fresh run; ``model``'s arrays become the state.
    ``model`` gets ``cfg``'s precision and rematerialisation policies."""
    apply_policy(model, precision=cfg.precision, remat=cfg.remat)
    set_modes(model, cfg, cfg.eval_bn_mode)
    eval_graphdef = _split(model, cfg)[0]
    set_modes(model, cfg, "train")
    graphdef, params, batch_stats, frozen = _split(model, cfg)
    state = {
        "step": jnp.zeros((), jnp.int32),
        "params": params,
        "opt_state": tx.init(params),
        "batch_stats": batch_stats,
        "frozen": frozen,
    }
    return graphdef, eval_graphdef, state


# ----------------------------------------------------------------------------------------------------------
# Forward passes and losses
# ----------------------------------------------------------------------------------------------------------


def both_orders_fields(batch, key0: str, key1: str):
    """``(view0, view1)`` batch fields of the ``2B`` ordered pairs ``[(0, 1); (1, 0)]``: ``view0 = [x0; x1]``,
    ``view1 = [x1; x0]``."""
    view0 = jnp.concatenate([batch[key0], batch[key1]])
    return view0, jnp.concatenate([batch[key1], batch[key0]])


def forward(model, batch, head: str) -> dict:
    """The model's own :meth:`~spider_jax.models.spider.SPIDER.both_orders_stacked` pass (the one inference and
    the parity tool run) for the ``2B`` ordered pairs of ``batch``, with only ``head``'s modules: ``'warp'`` →
    ``{'corresps': ...}``, ``'desc'`` → ``{'desc_view0', 'desc_view1'}``. A frozen backbone is not differentiated
    (its state is not among the arguments ``jax.grad`` takes), so no backward pass runs through it; a trained
    one (``train_backbone``) is, through the same pass."""
    return model.both_orders_stacked(batch["img0"], batch["img1"], heads=(head,))


def warp_loss(model, batch, config: WarpLossConfig = ROMA_CONFIG):
    """``RobustLosses`` (``config``: ``TrainConfig.warp_loss``) of the batch in both orders → ``(loss, metrics)``
    (per-scale terms, EPE, PCK)."""
    corresps = forward(model, batch, "warp")["corresps"]
    geometry = [both_orders_fields(batch, f"{k}0", f"{k}1") for k in ("depth", "cam2world", "K")]
    (d0, d1), (t0, t1), (k0, k1) = geometry
    loss, details = robust_losses(corresps, d0, d1, t0, t1, k0, k1, config)
    h, w = batch["img0"].shape[1:3]
    x1, prob = get_gt_warp(d0, d1, t0, t1, k0, k1, h, w, config.rel_depth_thresh)
    return loss, {**details, **warp_metrics(corresps[1]["flow"], x1, prob)}


def desc_loss(model, batch):
    """Confidence-weighted InfoNCE of the batch in both orders → ``(loss, metrics)`` (MASt3R ``ConfMatchingLoss``)."""
    out = forward(model, batch, "desc")
    res0, res1 = out["desc_view0"], out["desc_view1"]
    c0, c1 = both_orders_fields(batch, "corres0", "corres1")
    valid = jnp.concatenate([batch["valid"], batch["valid"]])
    d0, d1, conf0, conf1 = res0["desc"], res1["desc"], res0["desc_conf"], res1["desc_conf"]
    loss = conf_matching_loss(d0, d1, c0, c1, valid, conf0, conf1)
    metrics = {
        "match_loss": loss,
        "match_acc": matching_accuracy(d0, d1, c0, c1, valid),
        "desc_conf": 0.5 * (jnp.mean(conf0) + jnp.mean(conf1)),
    }
    return loss, metrics


LOSSES = {"warp": warp_loss, "desc": desc_loss}


def loss_function(cfg: TrainConfig):
    """``loss(model, batch) -> (loss, metrics)`` of ``cfg.head``, with ``cfg.warp_loss`` for the warp head."""
    return functools.partial(warp_loss, config=cfg.warp_loss) if cfg.head == "warp" else LOSSES[cfg.head]


# ----------------------------------------------------------------------------------------------------------
# Steps
# ----------------------------------------------------------------------------------------------------------


def step_fields(cfg: TrainConfig) -> tuple:
    """The :class:`TrainConfig` fields the steps depend on (two configs equal here share compiled steps)."""
    # precision and remat travel in the graphdef; train_backbone changes no BatchNorm mode, so it is named here
    return cfg.head, cfg.optim, cfg.steps, cfg.warp_loss, cfg.grad_accum, cfg.train_backbone


def make_train_step(graphdef, tx: optax.GradientTransformation, cfg: TrainConfig):
    """The pure ``train_step(state, batch) -> (state, metrics)`` (module docstring); jit it with donation.

    ``tx`` is ``make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone)``; ``cfg`` also gives the head, the loss
    settings, the logged learning-rate schedule and ``grad_accum``: with ``n > 1`` the batch is run as ``n``
    micro-batches (:func:`micro_batches`) in a ``lax.scan``, their gradients, losses and metrics averaged in
    float32 before the one optimizer update, so a step holds the activations of one micro-batch only
    (docs/SCALING.md).
    """
    loss_fn, lr = loss_function(cfg), schedule(cfg.optim, cfg.steps)

    def objective(params, batch_stats, frozen, batch):
        # Variables must be created at this trace level to be mutable here (BatchNorm's running stats).
        model = nnx.merge(graphdef, *jax.tree.map(jnp.asarray, (params, batch_stats, frozen)))
        loss, metrics = loss_fn(model, batch)
        return loss, (metrics, nnx.state(model, nnx.BatchStat))

    grad_fn = jax.value_and_grad(objective, has_aux=True)
    n_micro = cfg.grad_accum

    def gradients(state, batch):
        """``(loss, metrics, batch_stats, grads)`` of the whole batch: one pass, or the mean over
        ``cfg.grad_accum`` micro-batches run one after the other (BatchNorm statistics flow through them)."""
        params, frozen = state["params"], state["frozen"]
        if n_micro == 1:
            (loss, (metrics, batch_stats)), grads = grad_fn(params, state["batch_stats"], frozen, batch)
            return loss, metrics, batch_stats, grads
        micro = micro_batches(batch, n_micro)

        def body(carry, mb):
            acc, batch_stats = carry
            (loss, (metrics, batch_stats)), grads = grad_fn(params, batch_stats, frozen, mb)
            acc = jax.tree.map(lambda a, x: a + x.astype(a.dtype) / n_micro, acc, (loss, metrics, grads))
            return (acc, batch_stats), None

        first = jax.tree.map(lambda x: x[0], micro)
        shapes = jax.eval_shape(grad_fn, params, state["batch_stats"], frozen, first)
        (loss_s, (metrics_s, _)), grads_s = shapes
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, jnp.promote_types(s.dtype, jnp.float32)),
                             (loss_s, metrics_s, grads_s))  # fmt: skip
        ((loss, metrics, grads), batch_stats), _ = jax.lax.scan(body, (zeros, state["batch_stats"]), micro)
        grads = jax.tree.map(lambda g, p: g.astype(p.dtype), grads, params)
        return loss, metrics, batch_stats, grads

    def train_step(state, batch):
        loss, metrics, batch_stats, grads = gradients(state, batch)
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        grad_norm, update_norm = optax.tree.norm(grads), optax.tree.norm(updates)
        finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(update_norm)
        proposed = {
            "step": state["step"] + 1,
            "params": optax.apply_updates(state["params"], updates),
            "opt_state": opt_state,
            "batch_stats": batch_stats,
        }
        # A non-finite step keeps the old state, so no bad update can reach a checkpoint.
        new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), proposed, {k: state[k] for k in proposed})
        metrics = {**metrics, "loss": loss, "grad_norm": grad_norm, "update_norm": update_norm}
        metrics.update(lr=lr(state["step"]), finite=finite)
        return {**new, "frozen": state["frozen"]}, metrics

    return train_step


def make_eval_step(eval_graphdef, cfg: TrainConfig):
    """``eval_step(state, batch) -> metrics`` with the evaluation BatchNorm mode (nothing is updated)."""
    loss_fn = loss_function(cfg)

    def eval_step(state, batch):
        model = nnx.merge(eval_graphdef, state["params"], state["batch_stats"], state["frozen"])
        loss, metrics = loss_fn(model, batch)
        return {**metrics, "loss": loss}

    return eval_step
