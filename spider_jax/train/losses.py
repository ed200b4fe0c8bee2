"""SPIDER training losses: the warp-head ``RobustLosses`` (RoMa) and the descriptor matching loss (MASt3R).

Conventions (see :mod:`spider_jax.geometry.coords`): warps and flows are normalized ``(x, y)`` in ``[-1, 1]``
with pixel centres at ``-1 + (2 i + 1) / N``; maps are NHWC; poses are 4x4 camera-to-world; intrinsics are
3x3 in the OpenCV convention (pixel ``i``'s centre at coordinate ``i``) unless a name says otherwise.

The ground truth they compare against (the GT warp, the GT correspondences) is geometry and lives in
:mod:`spider_jax.geometry.gt`. Everything here is jittable: masks are applied with masked means instead of
boolean indexing, and an empty mask gives a loss of 0, never NaN.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from spider_jax.geometry.gt import get_gt_warp
from spider_jax.ops.sampling import resize_nearest_exact

# ----------------------------------------------------------------------------------------------------------
# Warp-head loss (RoMa ``romatch/losses/robust_loss.py``: ``RobustLosses``)
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WarpLossConfig:
    """``RobustLosses`` settings. Frozen and hashable (``local_dist`` as ``(scale, dist)`` pairs), so it
    can be a static jit argument: ``jax.jit(robust_losses, static_argnames="config")``.
    """

    ce_weight: float = 0.01
    local_dist: tuple[tuple[int, float], ...] = ((1, 4.0), (2, 4.0), (4, 8.0), (8, 8.0))
    local_largest_scale: int = 8
    alpha: float = 0.5
    c: float = 1e-4
    rel_depth_thresh: float = 0.05


ROMA_CONFIG = WarpLossConfig()
"""RoMa's training config, the only one that runs (the paper's alpha = 0.5)."""
DEFAULTS_CONFIG = WarpLossConfig(alpha=1.0, c=1e-3)
"""``RobustLosses()`` constructor defaults, with ``local_dist`` as a dict (the float default crashes)."""


def _masked_mean(x, mask):
    """Mean of ``x`` over ``mask``; 0 when the mask is empty (the reference's ``0 * bce`` fallback)."""
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def _bce_with_logits(logits, target):
    """Mean over all pixels of torch's ``binary_cross_entropy_with_logits`` (stable form)."""
    per_pixel = jnp.maximum(logits, 0) - logits * target + jnp.log1p(jnp.exp(-jnp.abs(logits)))
    return jnp.mean(per_pixel)


def nearest_anchor(x1, res):
    """Index (``row * res + col``) of the nearest of the ``res x res`` anchor centres to ``x1 [..., 2]``.

    The anchors form a regular grid, so the Euclidean argmin separates per axis: ``floor((x + 1) res / 2)``.
    """
    ix = jnp.clip(jnp.floor((x1[..., 0] + 1) * res / 2), 0, res - 1).astype(jnp.int32)
    iy = jnp.clip(jnp.floor((x1[..., 1] + 1) * res / 2), 0, res - 1).astype(jnp.int32)
    return iy * res + ix


def gm_cls_loss(x1, prob, gm_cls, gm_certainty, scale=16):
    """Coarse anchor classification loss.

    Args:
      x1: ``[B, h, w, 2]`` GT warp (normalized); prob: ``[B, h, w]`` 0/1 GT validity.
      gm_cls: ``[B, h, w, C]`` logits over ``C = res^2`` anchors; gm_certainty: ``[B, h, w]`` logits.

    Returns:
      ``{gm_certainty_loss_{s}: BCE over all pixels, gm_cls_loss_{s}: CE over prob > 0.99 (0 if none)}``.
    """
    res = round(gm_cls.shape[-1] ** 0.5)
    gt_cls = jax.lax.stop_gradient(nearest_anchor(x1, res))
    logp = jax.nn.log_softmax(gm_cls, axis=-1)
    ce = -jnp.take_along_axis(logp, gt_cls[..., None], axis=-1)[..., 0]
    return {
        f"gm_certainty_loss_{scale}": _bce_with_logits(gm_certainty, prob),
        f"gm_cls_loss_{scale}": _masked_mean(ce, prob > 0.99),
    }


def regression_loss(x1, prob, flow, certainty, scale, alpha=0.5, c=1e-4):
    """Generalised-Charbonnier flow loss plus certainty BCE at one scale.

    Args:
      x1: ``[B, h, w, 2]`` GT warp; prob: ``[B, h, w]``; flow: ``[B, h, w, 2]`` predicted warp (normalized);
      certainty: ``[B, h, w]`` logits; scale: stride ``s`` of this level; ``cs = c * s``.

    Returns:
      ``{delta_certainty_loss_{s}: BCE, delta_regression_loss_{s}: mean over prob > 0.99 of
      cs^a ((epe / cs)^2 + 1)^(a/2)}`` with ``epe = ||flow - x1||`` in normalized units.
    """
    # Only epe^2 is needed, so skip the sqrt: its gradient is NaN at a perfect prediction.
    epe_sq = jnp.sum((flow - x1) ** 2, axis=-1)
    cs = c * scale
    reg = cs**alpha * (epe_sq / cs**2 + 1) ** (alpha / 2)
    return {
        f"delta_certainty_loss_{scale}": _bce_with_logits(certainty, prob),
        f"delta_regression_loss_{scale}": _masked_mean(reg, prob > 0.99),
    }


def _epe(flow, x1):
    """Stop-gradient end-point error ``[B, h, w]`` in normalized units."""
    return jnp.linalg.norm(jax.lax.stop_gradient(flow) - x1, axis=-1)


def warp_loss_from_gt(corresps, gt, config=ROMA_CONFIG):
    """``RobustLosses.forward`` given the GT warps, coarse to fine.

    Args:
      corresps: ``{s: {'flow': [B, h, w, 2], 'certainty': [B, h, w], ('gm_cls': [B, h, w, C],
        'gm_certainty': [B, h, w])}}``; ``gm_*`` only at the coarsest scale.
      gt: ``{s: (x1 [B, h, w, 2], prob [B, h, w])}`` for the same scales (portrait swap already applied).
      config: :class:`WarpLossConfig`.

    Returns:
      ``(total, details)``; details holds ``warp_loss`` (the total) and every term by the reference's name.
    """
    local_dist = dict(config.local_dist)
    total, details, prev_epe = 0.0, {}, None
    # Scales are visited from coarse to fine; jax pytrees sort dict keys, so order explicitly.
    for s in sorted(corresps, reverse=True):
        out = corresps[s]
        x1, prob = gt[s]
        h, w = prob.shape[1:]
        if prev_epe is not None and s <= config.local_largest_scale:
            up = resize_nearest_exact(prev_epe[..., None], (h, w))[..., 0]
            prob = prob * (up < (2 / 512) * local_dist[s] * s)
        if "gm_cls" in out:
            gm = gm_cls_loss(x1, prob, out["gm_cls"], out["gm_certainty"], s)
            total = total + config.ce_weight * gm[f"gm_certainty_loss_{s}"] + gm[f"gm_cls_loss_{s}"]
            details.update(gm)
        reg = regression_loss(x1, prob, out["flow"], out["certainty"], s, config.alpha, config.c)
        reg_term = config.ce_weight * reg[f"delta_certainty_loss_{s}"] + reg[f"delta_regression_loss_{s}"]
        total = total + reg_term
        details.update(reg)
        prev_epe = _epe(out["flow"], x1)
    return total, {"warp_loss": total, **details}


# size: mirrors official RobustLosses: the GT-warp geometry of both views (get_gt_warp's depth, pose, K) + its settings
def robust_losses(corresps, depth0, depth1, T0_c2w, T1_c2w, K0, K1, config=ROMA_CONFIG, portrait1=None):
    """Full warp-head loss: GT warp per scale (:func:`get_gt_warp`) then :func:`warp_loss_from_gt`.

    Args:
      corresps: model outputs, see :func:`warp_loss_from_gt`.
      depth0, depth1, T0_c2w, T1_c2w, K0, K1: as in :func:`get_gt_warp` (OpenCV intrinsics).
      config: :class:`WarpLossConfig`.
      portrait1: optional ``[B]`` bool; where view 1 is portrait the predicted flow is in its real
        orientation, so x and y of the GT warp are swapped (``RobustLosses.forward``, ``spider/losses.py``).

    Returns:
      ``(total, details)`` as :func:`warp_loss_from_gt`.
    """
    gt = {}
    for s, out in corresps.items():
        h, w = out["certainty"].shape[1:]
        x1, prob = get_gt_warp(depth0, depth1, T0_c2w, T1_c2w, K0, K1, h, w, config.rel_depth_thresh)
        if portrait1 is not None:
            x1 = jnp.where(portrait1[:, None, None, None], x1[..., ::-1], x1)
        gt[s] = (x1, prob)
    return warp_loss_from_gt(corresps, gt, config)


# ----------------------------------------------------------------------------------------------------------
# Descriptor-head loss (MASt3R ``mast3r/losses.py``: ``InfoNCE``, ``MatchingLoss``, ``ConfMatchingLoss``)
# ----------------------------------------------------------------------------------------------------------


def infonce(desc0, desc1, valid=None, mode="proper", temperature=0.05, reduction="mean", eps=1e-8):
    """MASt3R's ``InfoNCE`` with the positives on the diagonal.

    Args:
      desc0, desc1: ``[B, N, D]`` descriptors; row ``i`` of both is a (putative) match.
      valid: ``[B, N]`` bool, True for positives. Invalid rows and columns stay in the denominators
        (distractors) but return no loss. ``None`` = all valid.
      mode: ``'proper'`` (symmetric: column and row softmax), ``'all'`` (softmax over all N^2 pairs) or
        ``'dual'`` (dual softmax); each ratio is clipped at ``eps`` as in the reference.
      reduction: ``'mean'`` / ``'sum'`` over the positives, or ``'none'`` -> ``[B, N]`` (0 at invalid rows;
        the reference returns the 1-D ``loss[valid]``).

    Returns:
      the reduced loss (a mean over no positive is 0).
    """
    sim = jnp.einsum("bnd,bmd->bnm", desc0.astype(jnp.float32), desc1.astype(jnp.float32)) / temperature
    pos = jnp.diagonal(sim, axis1=-2, axis2=-1)
    # log(S_ii / sum S) = s_ii - logsumexp(s): the same ratio without overflowing exp.
    lse_col = jax.nn.logsumexp(sim, axis=-2)  # sum over k of S_ki
    lse_row = jax.nn.logsumexp(sim, axis=-1)  # sum over k of S_ik
    log_eps = jnp.log(eps)
    if mode == "all":
        lse_all = jax.nn.logsumexp(sim, axis=(-2, -1))[:, None]
        loss = -jnp.maximum(pos - lse_all, log_eps)
    elif mode == "proper":
        loss = -(jnp.maximum(pos - lse_col, log_eps) + jnp.maximum(pos - lse_row, log_eps))
    elif mode == "dual":
        loss = -jnp.maximum(2 * pos - lse_row - lse_col, log_eps)
    else:
        raise ValueError(f"unknown InfoNCE mode {mode!r}")
    mask = jnp.ones(loss.shape, bool) if valid is None else valid
    if reduction == "none":
        return jnp.where(mask, loss, 0.0)
    if reduction == "sum":
        return jnp.sum(jnp.where(mask, loss, 0.0))
    if reduction == "mean":
        return _masked_mean(loss, mask)
    raise ValueError(f"unknown reduction {reduction!r}")


def _gather_xy(fmap, corres):
    """``fmap [B, H, W, ...]`` at integer ``corres [B, N, 2]`` ``(x, y)`` -> ``[B, N, ...]``."""
    B, H, W = fmap.shape[:3]
    flat = fmap.reshape(B, H * W, *fmap.shape[3:])
    idx = corres[..., 1].astype(jnp.int32) * W + corres[..., 0].astype(jnp.int32)
    return jax.vmap(lambda f, i: f[i])(flat, idx)


def matching_loss(desc0, desc1, corres0, corres1, valid, mode="proper", temperature=0.05, reduction="mean"):
    """MASt3R ``MatchingLoss`` (one block: ``N <= blocksize``, no negative padding).

    Args:
      desc0, desc1: ``[B, H, W, D]`` dense descriptors of view 0 / view 1.
      corres0, corres1: ``[B, N, 2]`` integer ``(x, y)`` pixel indices of the GT correspondences.
      valid: ``[B, N]`` bool, True for positives (negatives act as distractors only).

    Returns:
      InfoNCE over the ``N`` gathered pairs of each image pair, reduced over all positives of the batch.
    """
    d0, d1 = _gather_xy(desc0, corres0), _gather_xy(desc1, corres1)
    return infonce(d0, d1, valid, mode, temperature, reduction)


# size: mirrors official MASt3R ConfMatchingLoss(InfoNCE): both views' descriptors, matches, confidences + 4 settings
def conf_matching_loss(
    desc0,
    desc1,
    corres0,
    corres1,
    valid,
    conf0,
    conf1,
    alpha=10.0,
    confmode="mean",
    mode="proper",
    temperature=0.05,
):
    """MASt3R ``ConfMatchingLoss``: ``mean over positives of (l_i c_i - alpha log c_i)``.

    Args:
      desc0, desc1, corres0, corres1, valid: as in :func:`matching_loss`.
      conf0, conf1: ``[B, H, W]`` positive descriptor confidences; ``c_i`` aggregates them at the match
        (``'mean'``: ``(c0 + c1) / 2``; ``'prod'``: ``c0 c1``).

    Returns:
      scalar loss (0 when there is no positive).
    """
    loss = matching_loss(desc0, desc1, corres0, corres1, valid, mode, temperature, reduction="none")
    c0, c1 = _gather_xy(conf0, corres0), _gather_xy(conf1, corres1)
    if confmode == "mean":
        conf = 0.5 * (c0 + c1)
    elif confmode == "prod":
        conf = c0 * c1
    else:
        raise ValueError(f"unknown confmode {confmode!r}")
    # Invalid rows may carry arbitrary confidences; keep their log finite before masking.
    conf = jnp.where(valid, conf, 1.0)
    return _masked_mean(loss * conf - alpha * jnp.log(conf), valid)
