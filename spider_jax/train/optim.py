"""Optimizer: global-norm clipping, then AdamW with linear warm-up + cosine decay (croco's ``adjust_learning_rate``).

Weight decay skips biases and every 1-D leaf (norm scales, BatchNorm affine), as dust3r's
``get_parameter_groups``; a trained VGG trunk (``cnn1``/``cnn2``) gets ``lr * fine_lr_mult``.
"""

from __future__ import annotations

import jax
import optax

from spider_jax.train.config import OptimConfig

FINE_ENCODERS = ("cnn1", "cnn2")


def schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
    """Linear warm-up from 0 over ``min(warmup_steps, total_steps)``, then cosine to ``min_lr_ratio * lr``."""
    warmup = max(1, min(cfg.warmup_steps, total_steps))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.lr,
        warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1),
        end_value=cfg.lr * cfg.min_lr_ratio,
    )


def _names(path) -> set[str]:
    return {str(getattr(k, "key", getattr(k, "name", k))) for k in path}


def param_groups(params):
    """``'fine'`` for leaves of a VGG trunk, ``'head'`` otherwise (a pytree of labels like ``params``)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: "fine" if _names(path) & set(FINE_ENCODERS) else "head", params
    )


def decay_mask(params):
    """True for leaves that get weight decay: kernels and embeddings (rank >= 2)."""
    return jax.tree.map(lambda x: x.ndim >= 2, params)


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    """The full transformation; apply with ``tx.update(grads, opt_state, params)``."""
    lr = schedule(cfg, total_steps)

    def adamw(mult: float):
        return optax.adamw(
            lambda step: lr(step) * mult, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay, mask=decay_mask
        )

    return optax.chain(
        optax.clip_by_global_norm(cfg.clip_norm),
        optax.multi_transform({"head": adamw(1.0), "fine": adamw(cfg.fine_lr_mult)}, param_groups),
    )
