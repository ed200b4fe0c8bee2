"""Optimizer: global-norm clipping over the whole trained tree, then AdamW with linear warm-up + cosine decay
(croco's ``adjust_learning_rate``), one learning rate per trained part.

Parts (:func:`param_groups`): ``'head'`` (the trained head, ``lr``), ``'fine'`` (a trained VGG trunk,
``lr * fine_lr_mult``) and, when the backbone trains (``TrainConfig.train_backbone``), ``'encoder'``
(``lr * encoder_lr_mult``, each ViT block further scaled by ``layer_decay``) and ``'decoder'``
(``lr * decoder_lr_mult``). Weight decay skips biases and norms: outside the backbone every 1-D leaf (norm
scales, BatchNorm affine), as dust3r's ``get_parameter_groups``; inside it every leaf but a ``kernel`` (its
scanned blocks stack biases and norm scales into 2-D leaves).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax

from spider_jax.models.backbone import BACKBONE_PARTS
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


def _names(path) -> list[str]:
    names = [str(getattr(k, "key", getattr(k, "name", k))) for k in path]
    return [n for n in names if n != "value"]  # an nnx Variable's own attribute


def _backbone_part(names: list[str]) -> str | None:
    """``'encoder'`` / ``'decoder'`` for a leaf of that backbone part, else ``None``."""
    if len(names) < 2 or names[0] != "backbone":
        return None
    return next((part for part, modules in BACKBONE_PARTS.items() if names[1] in modules), None)


def param_groups(params):
    """The part of every leaf (module docstring; a pytree of labels like ``params``)."""

    def label(path, _):
        names = _names(path)
        if set(names) & set(FINE_ENCODERS):
            return "fine"
        return _backbone_part(names) or "head"

    return jax.tree_util.tree_map_with_path(label, params)


def decay_mask(params):
    """True for leaves that get weight decay: kernels and embeddings (rank >= 2), in the backbone kernels."""

    def rule(path, x):
        names = _names(path)
        return names[-1] == "kernel" if _backbone_part(names) else x.ndim >= 2

    return jax.tree_util.tree_map_with_path(rule, params)


def layer_scales(depth: int, decay: float) -> dict[str, jnp.ndarray]:
    """Learning-rate factor per encoder module (BEiT's layer-wise decay over ``depth + 1`` layers):
    ``patch_embed`` ``decay ** (depth + 1)``, block ``i`` ``decay ** (depth - i)`` (a ``[depth]`` vector along
    the scanned blocks' leading axis), ``enc_norm`` 1."""
    return {
        "patch_embed": jnp.asarray(decay ** (depth + 1), jnp.float32),
        "enc_blocks": decay ** (depth - jnp.arange(depth, dtype=jnp.float32)),
        "enc_norm": jnp.asarray(1.0, jnp.float32),
    }


def scale_by_layer(decay: float) -> optax.GradientTransformation:
    """Multiply the encoder's updates by :func:`layer_scales` (the identity for ``decay == 1``); the depth is
    the scanned blocks' leading axis."""

    def update(updates, state, params=None):
        del params
        leaves = jax.tree_util.tree_leaves_with_path(updates)
        depths = {u.shape[0] for p, u in leaves if _names(p)[1:2] == ["enc_blocks"]}
        if decay == 1.0 or not depths:
            return updates, state
        scales = layer_scales(depths.pop(), decay)

        def scale(path, u):
            names = _names(path)
            if _backbone_part(names) != "encoder":
                return u
            factor = scales[names[1]]
            return u * factor.reshape(factor.shape + (1,) * (u.ndim - factor.ndim)).astype(u.dtype)

        return jax.tree_util.tree_map_with_path(scale, updates), state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)


def make_optimizer(cfg: OptimConfig, total_steps: int, parts: Sequence[str] = ()) -> optax.GradientTransformation:
    """The full transformation for the head, the VGG trunks and the backbone ``parts`` that train
    (``TrainConfig.train_backbone``); apply with ``tx.update(grads, opt_state, params)``. Without ``parts``
    the optimizer state has exactly the head and fine groups."""
    lr = schedule(cfg, total_steps)

    def adamw(mult: float):
        return optax.adamw(
            lambda step: lr(step) * mult, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay, mask=decay_mask
        )

    groups = {"head": adamw(1.0), "fine": adamw(cfg.fine_lr_mult)}
    if "encoder" in parts:
        groups["encoder"] = optax.chain(adamw(cfg.encoder_lr_mult), scale_by_layer(cfg.layer_decay))
    if "decoder" in parts:
        groups["decoder"] = adamw(cfg.decoder_lr_mult)
    return optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.multi_transform(groups, param_groups))
