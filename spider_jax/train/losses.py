"""SPIDER training losses: the warp-head ``RobustLosses`` (RoMa) and the descriptor matching loss (MASt3R).

Conventions (see :mod:`spider_jax.geometry.coords`): warps and flows are normalized ``(x, y)`` in ``[-1, 1]``
with pixel centres at ``-1 + (2 i + 1) / N``; maps are NHWC; poses are 4x4 camera-to-world; intrinsics are
3x3 in the OpenCV convention (pixel ``i``'s centre at coordinate ``i``) unless a name says otherwise.

Everything except :func:`gt_correspondences` (host-side numpy, as in MASt3R's data loader) is jittable: masks
are applied with masked means instead of boolean indexing, and an empty mask gives a loss of 0, never NaN.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from spider_jax.geometry.coords import normalized_grid
from spider_jax.ops.sampling import grid_sample, resize_nearest_exact

# ----------------------------------------------------------------------------------------------------------
# Ground-truth warp from depth and poses (spec 5.1)
# ----------------------------------------------------------------------------------------------------------


def opencv_to_colmap_intrinsics(K):
    """Principal point +0.5 px, ``[..., 3, 3]``: OpenCV (centre of pixel 0 at 0) -> COLMAP (at 0.5)."""
    return K.at[..., 0, 2].add(0.5).at[..., 1, 2].add(0.5)


def relative_pose(T1_c2w, T2_c2w):
    """``T_1to2 = T2^-1 T1`` for camera-to-world ``[B, 4, 4]`` poses, returned as ``(R [B, 3, 3], t [B, 3])``.

    Uses the rigid inverse ``(R^T, -R^T t)`` rather than a general 4x4 inverse, which keeps float32 accurate.
    """
    R1, t1 = T1_c2w[:, :3, :3], T1_c2w[:, :3, 3]
    R2, t2 = T2_c2w[:, :3, :3], T2_c2w[:, :3, 3]
    R2t = jnp.swapaxes(R2, -1, -2)
    return R2t @ R1, jnp.einsum("bij,bj->bi", R2t, t1 - t2)


def _sample_depth(depth, x):
    """Bilinear, zero-padded depth ``[B, H, W]`` at normalized points ``x [B, N, 2]`` -> ``[B, N]``."""
    return grid_sample(depth[..., None], x)[..., 0]


@jax.jit
def warp_points(x1, depth1, depth2, R_1to2, t_1to2, K1_colmap, K2_colmap, rel_depth_thresh=0.05):
    """Warp normalized points of image 1 into image 2 with depth (LoFTR's ``warp_kpts``, bilinear depth).

    Args:
      x1: ``[B, N, 2]`` normalized ``(x, y)`` points of image 1.
      depth1, depth2: ``[B, H1, W1]``, ``[B, H2, W2]`` z-depth (0 = invalid), full resolution.
      R_1to2, t_1to2: ``[B, 3, 3]``, ``[B, 3]`` rigid transform camera 1 -> camera 2.
      K1_colmap, K2_colmap: ``[B, 3, 3]`` upper-triangular intrinsics, COLMAP convention (centres at i + 0.5).
      rel_depth_thresh: depth-consistency threshold on ``|z2 - z_proj| / z2``.

    Returns:
      ``(x2 [B, N, 2] normalized in image 2, valid [B, N] bool)``: valid = nonzero depth, strictly inside
      ``0 < u < W2 - 1, 0 < v < H2 - 1`` (LoFTR's range, in pixels), and depth-consistent.
    """
    _, H1, W1 = depth1.shape
    _, H2, W2 = depth2.shape
    z1 = _sample_depth(depth1, x1)
    u = W1 / 2 * (x1[..., 0] + 1)
    v = H1 / 2 * (x1[..., 1] + 1)
    # Closed-form K^-1 of [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: no float32 matrix inverse.
    fx, s, cx = K1_colmap[:, 0, 0, None], K1_colmap[:, 0, 1, None], K1_colmap[:, 0, 2, None]
    fy, cy = K1_colmap[:, 1, 1, None], K1_colmap[:, 1, 2, None]
    yn = (v - cy) / fy
    xn = (u - cx - s * yn) / fx
    X1 = jnp.stack([xn, yn, jnp.ones_like(xn)], axis=-1) * z1[..., None]
    X2 = jnp.einsum("bij,bnj->bni", R_1to2, X1) + t_1to2[:, None]
    p = jnp.einsum("bij,bnj->bni", K2_colmap, X2)
    uv2 = p[..., :2] / (p[..., 2:] + 1e-4)
    covisible = (uv2[..., 0] > 0) & (uv2[..., 0] < W2 - 1) & (uv2[..., 1] > 0) & (uv2[..., 1] < H2 - 1)
    x2 = jnp.stack([2 * uv2[..., 0] / W2 - 1, 2 * uv2[..., 1] / H2 - 1], axis=-1)
    z2 = _sample_depth(depth2, x2)
    # A zero z2 gives +-inf / NaN in the reference, i.e. "inconsistent"; guard the division instead.
    rel_err = jnp.abs((z2 - X2[..., 2]) / jnp.where(z2 != 0, z2, 1.0))
    consistent = (rel_err < rel_depth_thresh) & (z2 != 0)
    return x2, (z1 != 0) & covisible & consistent


# Jitted here (h, w static) because data pipelines and tests call it eagerly, where op-by-op dispatch of
# its ~100 primitives costs seconds on first use.
@functools.partial(jax.jit, static_argnames=("h", "w", "rel_depth_thresh"))
def get_gt_warp(depth1, depth2, T1_c2w, T2_c2w, K1, K2, h, w, rel_depth_thresh=0.05):
    """Dense GT warp of the ``h x w`` pixel-centre grid of image 1 into image 2 (spec 5.1), float32.

    Args:
      depth1, depth2: ``[B, H, W]`` full-resolution z-depth (0 = invalid), stored (landscape) frame.
      T1_c2w, T2_c2w: ``[B, 4, 4]`` camera-to-world poses.
      K1, K2: ``[B, 3, 3]`` intrinsics of the full-resolution depth maps, **OpenCV** convention; shifted by
        +0.5 here to match the centres-at-i+0.5 pixel mapping.
      h, w: output grid size (the supervised scale's resolution).

    Returns:
      ``x2 [B, h, w, 2]`` normalized ``(x, y)`` in image 2 and ``prob [B, h, w]`` float 0/1 validity;
      both stop-gradient.
    """
    B = depth1.shape[0]
    f32 = jnp.float32
    depth1, depth2 = jnp.asarray(depth1, f32), jnp.asarray(depth2, f32)
    R, t = relative_pose(jnp.asarray(T1_c2w, f32), jnp.asarray(T2_c2w, f32))
    K1c = opencv_to_colmap_intrinsics(jnp.asarray(K1, f32))
    K2c = opencv_to_colmap_intrinsics(jnp.asarray(K2, f32))
    x1 = jnp.broadcast_to(normalized_grid(h, w).reshape(1, h * w, 2), (B, h * w, 2))
    x2, valid = warp_points(x1, depth1, depth2, R, t, K1c, K2c, rel_depth_thresh)
    x2, prob = x2.reshape(B, h, w, 2), valid.astype(f32).reshape(B, h, w)
    return jax.lax.stop_gradient(x2), jax.lax.stop_gradient(prob)


# ----------------------------------------------------------------------------------------------------------
# Warp-head loss (spec 5.2)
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


def nearest_anchor(x2, res):
    """Index (``row * res + col``) of the nearest of the ``res x res`` anchor centres to ``x2 [..., 2]``.

    The anchors form a regular grid, so the Euclidean argmin separates per axis: ``floor((x + 1) res / 2)``.
    """
    ix = jnp.clip(jnp.floor((x2[..., 0] + 1) * res / 2), 0, res - 1).astype(jnp.int32)
    iy = jnp.clip(jnp.floor((x2[..., 1] + 1) * res / 2), 0, res - 1).astype(jnp.int32)
    return iy * res + ix


def gm_cls_loss(x2, prob, gm_cls, gm_certainty, scale=16):
    """Coarse anchor classification loss.

    Args:
      x2: ``[B, h, w, 2]`` GT warp (normalized); prob: ``[B, h, w]`` 0/1 GT validity.
      gm_cls: ``[B, h, w, C]`` logits over ``C = res^2`` anchors; gm_certainty: ``[B, h, w]`` logits.

    Returns:
      ``{gm_certainty_loss_{s}: BCE over all pixels, gm_cls_loss_{s}: CE over prob > 0.99 (0 if none)}``.
    """
    res = round(gm_cls.shape[-1] ** 0.5)
    gt_cls = jax.lax.stop_gradient(nearest_anchor(x2, res))
    logp = jax.nn.log_softmax(gm_cls, axis=-1)
    ce = -jnp.take_along_axis(logp, gt_cls[..., None], axis=-1)[..., 0]
    return {
        f"gm_certainty_loss_{scale}": _bce_with_logits(gm_certainty, prob),
        f"gm_cls_loss_{scale}": _masked_mean(ce, prob > 0.99),
    }


def regression_loss(x2, prob, flow, certainty, scale, alpha=0.5, c=1e-4):
    """Generalised-Charbonnier flow loss plus certainty BCE at one scale.

    Args:
      x2: ``[B, h, w, 2]`` GT warp; prob: ``[B, h, w]``; flow: ``[B, h, w, 2]`` predicted warp (normalized);
      certainty: ``[B, h, w]`` logits; scale: stride ``s`` of this level; ``cs = c * s``.

    Returns:
      ``{delta_certainty_loss_{s}: BCE, delta_regression_loss_{s}: mean over prob > 0.99 of
      cs^a ((epe / cs)^2 + 1)^(a/2)}`` with ``epe = ||flow - x2||`` in normalized units.
    """
    # Only epe^2 is needed, so skip the sqrt: its gradient is NaN at a perfect prediction.
    epe_sq = jnp.sum((flow - x2) ** 2, axis=-1)
    cs = c * scale
    reg = cs**alpha * (epe_sq / cs**2 + 1) ** (alpha / 2)
    return {
        f"delta_certainty_loss_{scale}": _bce_with_logits(certainty, prob),
        f"delta_regression_loss_{scale}": _masked_mean(reg, prob > 0.99),
    }


def _epe(flow, x2):
    """Stop-gradient end-point error ``[B, h, w]`` in normalized units."""
    return jnp.linalg.norm(jax.lax.stop_gradient(flow) - x2, axis=-1)


def warp_loss(corresps, gt, config=ROMA_CONFIG):
    """``RobustLosses.forward`` given the GT warps, coarse to fine.

    Args:
      corresps: ``{s: {'flow': [B, h, w, 2], 'certainty': [B, h, w], ('gm_cls': [B, h, w, C],
        'gm_certainty': [B, h, w])}}``; ``gm_*`` only at the coarsest scale.
      gt: ``{s: (x2 [B, h, w, 2], prob [B, h, w])}`` for the same scales (portrait swap already applied).
      config: :class:`WarpLossConfig`.

    Returns:
      ``(total, details)``; details holds ``warp_loss`` (the total) and every term by the reference's name.
    """
    local_dist = dict(config.local_dist)
    total, details, prev_epe = 0.0, {}, None
    # Scales are visited from coarse to fine; jax pytrees sort dict keys, so order explicitly.
    for s in sorted(corresps, reverse=True):
        out = corresps[s]
        x2, prob = gt[s]
        h, w = prob.shape[1:]
        if prev_epe is not None and s <= config.local_largest_scale:
            up = resize_nearest_exact(prev_epe[..., None], (h, w))[..., 0]
            prob = prob * (up < (2 / 512) * local_dist[s] * s)
        if "gm_cls" in out:
            gm = gm_cls_loss(x2, prob, out["gm_cls"], out["gm_certainty"], s)
            total = total + config.ce_weight * gm[f"gm_certainty_loss_{s}"] + gm[f"gm_cls_loss_{s}"]
            details.update(gm)
        reg = regression_loss(x2, prob, out["flow"], out["certainty"], s, config.alpha, config.c)
        reg_term = config.ce_weight * reg[f"delta_certainty_loss_{s}"] + reg[f"delta_regression_loss_{s}"]
        total = total + reg_term
        details.update(reg)
        prev_epe = _epe(out["flow"], x2)
    return total, {"warp_loss": total, **details}


def robust_losses(corresps, depth1, depth2, T1_c2w, T2_c2w, K1, K2, config=ROMA_CONFIG, portrait2=None):
    """Full warp-head loss: GT warp per scale (:func:`get_gt_warp`) then :func:`warp_loss`.

    Args:
      corresps: model outputs, see :func:`warp_loss`.
      depth1, depth2, T1_c2w, T2_c2w, K1, K2: as in :func:`get_gt_warp` (OpenCV intrinsics).
      config: :class:`WarpLossConfig`.
      portrait2: optional ``[B]`` bool; where view 2 is portrait the predicted flow is in its real
        orientation, so x and y of the GT warp are swapped (spec 3.10).

    Returns:
      ``(total, details)`` as :func:`warp_loss`.
    """
    gt = {}
    for s, out in corresps.items():
        h, w = out["certainty"].shape[1:]
        x2, prob = get_gt_warp(depth1, depth2, T1_c2w, T2_c2w, K1, K2, h, w, config.rel_depth_thresh)
        if portrait2 is not None:
            x2 = jnp.where(portrait2[:, None, None, None], x2[..., ::-1], x2)
        gt[s] = (x2, prob)
    return warp_loss(corresps, gt, config)


# ----------------------------------------------------------------------------------------------------------
# Descriptor-head loss (spec 5.3)
# ----------------------------------------------------------------------------------------------------------


def infonce(desc1, desc2, valid=None, mode="proper", temperature=0.05, reduction="mean", eps=1e-8):
    """MASt3R's ``InfoNCE`` with the positives on the diagonal.

    Args:
      desc1, desc2: ``[B, N, D]`` descriptors; row ``i`` of both is a (putative) match.
      valid: ``[B, N]`` bool, True for positives. Invalid rows and columns stay in the denominators
        (distractors) but return no loss. ``None`` = all valid.
      mode: ``'proper'`` (symmetric: column and row softmax), ``'all'`` (softmax over all N^2 pairs) or
        ``'dual'`` (dual softmax); each ratio is clipped at ``eps`` as in the reference.
      reduction: ``'mean'`` / ``'sum'`` over the positives, or ``'none'`` -> ``[B, N]`` (0 at invalid rows;
        the reference returns the 1-D ``loss[valid]``).

    Returns:
      the reduced loss (a mean over no positive is 0).
    """
    sim = jnp.einsum("bnd,bmd->bnm", desc1.astype(jnp.float32), desc2.astype(jnp.float32)) / temperature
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


def matching_loss(desc1, desc2, corres1, corres2, valid, mode="proper", temperature=0.05, reduction="mean"):
    """MASt3R ``MatchingLoss`` (one block: ``N <= blocksize``, no negative padding).

    Args:
      desc1, desc2: ``[B, H, W, D]`` dense descriptors of view 1 / view 2.
      corres1, corres2: ``[B, N, 2]`` integer ``(x, y)`` pixel indices of the GT correspondences.
      valid: ``[B, N]`` bool, True for positives (negatives act as distractors only).

    Returns:
      InfoNCE over the ``N`` gathered pairs of each image pair, reduced over all positives of the batch.
    """
    d1, d2 = _gather_xy(desc1, corres1), _gather_xy(desc2, corres2)
    return infonce(d1, d2, valid, mode, temperature, reduction)


def conf_matching_loss(
    desc1,
    desc2,
    corres1,
    corres2,
    valid,
    conf1,
    conf2,
    alpha=10.0,
    confmode="mean",
    mode="proper",
    temperature=0.05,
):
    """MASt3R ``ConfMatchingLoss``: ``mean over positives of (l_i c_i - alpha log c_i)``.

    Args:
      desc1, desc2, corres1, corres2, valid: as in :func:`matching_loss`.
      conf1, conf2: ``[B, H, W]`` positive descriptor confidences; ``c_i`` aggregates them at the match
        (``'mean'``: ``(c1 + c2) / 2``; ``'prod'``: ``c1 c2``).

    Returns:
      scalar loss (0 when there is no positive).
    """
    loss = matching_loss(desc1, desc2, corres1, corres2, valid, mode, temperature, reduction="none")
    c1, c2 = _gather_xy(conf1, corres1), _gather_xy(conf2, corres2)
    if confmode == "mean":
        conf = 0.5 * (c1 + c2)
    elif confmode == "prod":
        conf = c1 * c2
    else:
        raise ValueError(f"unknown confmode {confmode!r}")
    # Invalid rows may carry arbitrary confidences; keep their log finite before masking.
    conf = jnp.where(valid, conf, 1.0)
    return _masked_mean(loss * conf - alpha * jnp.log(conf), valid)


# ----------------------------------------------------------------------------------------------------------
# GT correspondences for the matching loss (host side)
# ----------------------------------------------------------------------------------------------------------


def _project_to_index(depth1, T1_c2w, T2_c2w, K1, K2, shape2):
    """Flat index (``y W2 + x``) of the nearest view-2 pixel of each view-1 pixel, ``-1`` where undefined.

    Pixels use the OpenCV convention (pixel ``(x, y)`` at coordinate ``(x, y)``), as MASt3R's ``pts3d``.
    """
    H1, W1 = depth1.shape
    H2, W2 = shape2
    v, u = np.mgrid[:H1, :W1].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K1).T
    X_w = (rays * depth1[..., None]) @ T1_c2w[:3, :3].T + T1_c2w[:3, 3]
    T2_w2c = np.linalg.inv(T2_c2w)
    p = (X_w @ T2_w2c[:3, :3].T + T2_w2c[:3, 3]) @ K2.T
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.round(p[..., :2] / p[..., 2:])
    # MASt3R clips out-of-image projections to the border; marking them undefined instead avoids rare
    # spurious border "positives" and the single spurious one from all depth-0 pixels (camera centre).
    inside = (q[..., 0] >= 0) & (q[..., 0] < W2) & (q[..., 1] >= 0) & (q[..., 1] < H2)
    ok = (depth1 > 0) & (p[..., 2] > 0) & inside
    idx = np.where(ok, np.nan_to_num(q[..., 1]) * W2 + np.nan_to_num(q[..., 0]), -1)
    return idx.astype(np.int64).ravel()


def _reciprocal(c_ab, c_ba):
    """``[N_a]`` bool: pixel ``i`` of view a maps to ``j`` and ``j`` maps back to ``i``."""
    safe = np.where(c_ab >= 0, c_ab, 0)
    return (c_ab >= 0) & (c_ba[safe] == np.arange(len(c_ab)))


def gt_correspondences(depth1, depth2, T1_c2w, T2_c2w, K1, K2, rng, n=8192, nneg=0.5):
    """MASt3R-style reciprocal GT correspondences with negatives, for one pair (numpy, host side).

    Args:
      depth1, depth2: ``[H1, W1]``, ``[H2, W2]`` z-depth (0 = invalid).
      T1_c2w, T2_c2w: ``[4, 4]`` camera-to-world; K1, K2: ``[3, 3]`` OpenCV intrinsics.
      rng: ``np.random.Generator``; n: number of output rows; nneg: target fraction of negatives.

    Returns:
      ``corres1 [n, 2]``, ``corres2 [n, 2]`` int32 ``(x, y)`` pixel indices and ``valid [n]`` bool: first
      the positives (reciprocal nearest-pixel reprojections, sub-sampled to ``(1 - nneg) n``), then negatives
      (non-reciprocal pixels drawn independently per image without replacement). If the negatives run out,
      more positives fill in (as MASt3R); if both run out, negatives are redrawn with replacement.
    """
    depth1, depth2 = np.asarray(depth1, np.float64), np.asarray(depth2, np.float64)
    c12 = _project_to_index(depth1, T1_c2w, T2_c2w, K1, K2, depth2.shape)
    c21 = _project_to_index(depth2, T2_c2w, T1_c2w, K2, K1, depth1.shape)
    recip1, recip2 = _reciprocal(c12, c21), _reciprocal(c21, c12)
    pos1 = np.flatnonzero(recip1)
    neg1, neg2 = np.flatnonzero(~recip1), np.flatnonzero(~recip2)
    n_neg = min(n - min(len(pos1), int(n * (1 - nneg))), len(neg1), len(neg2))
    n_pos = min(len(pos1), n - n_neg)
    pos1 = pos1[rng.permutation(len(pos1))[:n_pos]]
    n_pad = n - n_pos - n_neg
    if n_pad and (len(neg1) == 0 or len(neg2) == 0):
        raise ValueError(f"cannot build {n} correspondences: no non-reciprocal pixel to pad with")
    idx1 = np.r_[pos1, rng.choice(neg1, n_neg, replace=False), rng.choice(neg1, n_pad)].astype(np.int64)
    idx2 = np.r_[c12[pos1], rng.choice(neg2, n_neg, replace=False), rng.choice(neg2, n_pad)].astype(np.int64)
    W1, W2 = depth1.shape[1], depth2.shape[1]
    corres1 = np.stack([idx1 % W1, idx1 // W1], -1).astype(np.int32)
    corres2 = np.stack([idx2 % W2, idx2 // W2], -1).astype(np.int32)
    return corres1, corres2, np.arange(n) < n_pos
