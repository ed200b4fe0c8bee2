"""Ground truth from depth and poses: the dense GT warp of the warp-head loss (LoFTR's ``warp_kpts`` as
RoMa's ``get_gt_warp``) and MASt3R's reciprocal GT correspondences of the matching loss.

Conventions (see :mod:`spider_jax.geometry.coords`): warps are normalized ``(x, y)`` in ``[-1, 1]`` with pixel
centres at ``-1 + (2 i + 1) / N``; poses are 4x4 camera-to-world; intrinsics are 3x3 in the OpenCV convention
(pixel ``i``'s centre at coordinate ``i``) unless a name says otherwise. :func:`get_gt_warp` is jitted;
:func:`gt_correspondences` is host-side numpy, as in MASt3R's data loader.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from spider_jax.geometry.coords import normalized_grid, opencv_to_colmap_intrinsics
from spider_jax.ops.sampling import grid_sample

# ----------------------------------------------------------------------------------------------------------
# Ground-truth warp from depth and poses (RoMa ``romatch/utils/utils.py``: ``get_gt_warp``, ``warp_kpts``)
# ----------------------------------------------------------------------------------------------------------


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
    """Dense GT warp of the ``h x w`` pixel-centre grid of image 1 into image 2 (RoMa ``get_gt_warp``), float32.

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
