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
from spider_jax.geometry.pose import relative_pose_c2w
from spider_jax.ops.sampling import grid_sample

# ----------------------------------------------------------------------------------------------------------
# Ground-truth warp from depth and poses (RoMa ``romatch/utils/utils.py``: ``get_gt_warp``, ``warp_kpts``)
# ----------------------------------------------------------------------------------------------------------


def _sample_depth(depth, x):
    """Bilinear, zero-padded depth ``[B, H, W]`` at normalized points ``x [B, N, 2]`` -> ``[B, N]``."""
    return grid_sample(depth[..., None], x)[..., 0]


@jax.jit
def warp_points(x0, depth0, depth1, R_0to1, t_0to1, K0_colmap, K1_colmap, rel_depth_thresh=0.05):
    """Warp normalized points of image 0 into image 1 with depth (LoFTR's ``warp_kpts``, bilinear depth).

    Args:
      x0: ``[B, N, 2]`` normalized ``(x, y)`` points of image 0.
      depth0, depth1: ``[B, H0, W0]``, ``[B, H1, W1]`` z-depth (0 = invalid), full resolution.
      R_0to1, t_0to1: ``[B, 3, 3]``, ``[B, 3]`` rigid transform camera 0 -> camera 1.
      K0_colmap, K1_colmap: ``[B, 3, 3]`` upper-triangular intrinsics, COLMAP convention (centres at i + 0.5).
      rel_depth_thresh: depth-consistency threshold on ``|z1 - z_proj| / z1``.

    Returns:
      ``(x1 [B, N, 2] normalized in image 1, valid [B, N] bool)``: valid = nonzero depth, strictly inside
      ``0 < u < W1 - 1, 0 < v < H1 - 1`` (LoFTR's range, in pixels), and depth-consistent.
    """
    _, H0, W0 = depth0.shape
    _, H1, W1 = depth1.shape
    z0 = _sample_depth(depth0, x0)
    u = W0 / 2 * (x0[..., 0] + 1)
    v = H0 / 2 * (x0[..., 1] + 1)
    # Closed-form K^-1 of [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: no float32 matrix inverse.
    fx, s, cx = K0_colmap[:, 0, 0, None], K0_colmap[:, 0, 1, None], K0_colmap[:, 0, 2, None]
    fy, cy = K0_colmap[:, 1, 1, None], K0_colmap[:, 1, 2, None]
    yn = (v - cy) / fy
    xn = (u - cx - s * yn) / fx
    X0 = jnp.stack([xn, yn, jnp.ones_like(xn)], axis=-1) * z0[..., None]
    X1 = jnp.einsum("bij,bnj->bni", R_0to1, X0) + t_0to1[:, None]
    p = jnp.einsum("bij,bnj->bni", K1_colmap, X1)
    uv1 = p[..., :2] / (p[..., 2:] + 1e-4)
    covisible = (uv1[..., 0] > 0) & (uv1[..., 0] < W1 - 1) & (uv1[..., 1] > 0) & (uv1[..., 1] < H1 - 1)
    x1 = jnp.stack([2 * uv1[..., 0] / W1 - 1, 2 * uv1[..., 1] / H1 - 1], axis=-1)
    z1 = _sample_depth(depth1, x1)
    # A zero z1 gives +-inf / NaN in the reference, i.e. "inconsistent"; guard the division instead.
    rel_err = jnp.abs((z1 - X1[..., 2]) / jnp.where(z1 != 0, z1, 1.0))
    consistent = (rel_err < rel_depth_thresh) & (z1 != 0)
    return x1, (z0 != 0) & covisible & consistent


# Jitted here (h, w static) because data pipelines and tests call it eagerly, where op-by-op dispatch of
# its ~100 primitives costs seconds on first use.
# size: RoMa's get_gt_warp signature: two views' depth, pose and intrinsics, the grid size and the threshold
@functools.partial(jax.jit, static_argnames=("h", "w", "rel_depth_thresh"))
def get_gt_warp(depth0, depth1, T0_c2w, T1_c2w, K0, K1, h, w, rel_depth_thresh=0.05):
    """Dense GT warp of the ``h x w`` pixel-centre grid of image 0 into image 1 (RoMa ``get_gt_warp``), float32.

    Args:
      depth0, depth1: ``[B, H, W]`` full-resolution z-depth (0 = invalid), stored (landscape) frame.
      T0_c2w, T1_c2w: ``[B, 4, 4]`` camera-to-world poses.
      K0, K1: ``[B, 3, 3]`` intrinsics of the full-resolution depth maps, **OpenCV** convention; shifted by
        +0.5 here to match the centres-at-i+0.5 pixel mapping.
      h, w: output grid size (the supervised scale's resolution).

    Returns:
      ``x1 [B, h, w, 2]`` normalized ``(x, y)`` in image 1 and ``prob [B, h, w]`` float 0/1 validity;
      both stop-gradient.
    """
    B = depth0.shape[0]
    f32 = jnp.float32
    depth0, depth1 = jnp.asarray(depth0, f32), jnp.asarray(depth1, f32)
    R, t = relative_pose_c2w(jnp.asarray(T0_c2w, f32), jnp.asarray(T1_c2w, f32))
    K0c = opencv_to_colmap_intrinsics(jnp.asarray(K0, f32))
    K1c = opencv_to_colmap_intrinsics(jnp.asarray(K1, f32))
    x0 = jnp.broadcast_to(normalized_grid(h, w).reshape(1, h * w, 2), (B, h * w, 2))
    x1, valid = warp_points(x0, depth0, depth1, R, t, K0c, K1c, rel_depth_thresh)
    x1, prob = x1.reshape(B, h, w, 2), valid.astype(f32).reshape(B, h, w)
    return jax.lax.stop_gradient(x1), jax.lax.stop_gradient(prob)


# ----------------------------------------------------------------------------------------------------------
# GT correspondences for the matching loss (host side)
# ----------------------------------------------------------------------------------------------------------


def _project_to_index(depth0, T0_c2w, T1_c2w, K0, K1, shape1):
    """Flat index (``y W1 + x``) of the nearest view-1 pixel of each view-0 pixel, ``-1`` where undefined.

    Pixels use the OpenCV convention (pixel ``(x, y)`` at coordinate ``(x, y)``), as MASt3R's ``pts3d``.
    """
    H0, W0 = depth0.shape
    H1, W1 = shape1
    v, u = np.mgrid[:H0, :W0].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K0).T
    X_w = (rays * depth0[..., None]) @ T0_c2w[:3, :3].T + T0_c2w[:3, 3]
    T1_w2c = np.linalg.inv(T1_c2w)
    p = (X_w @ T1_w2c[:3, :3].T + T1_w2c[:3, 3]) @ K1.T
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.round(p[..., :2] / p[..., 2:])
    # MASt3R clips out-of-image projections to the border; marking them undefined instead avoids rare
    # spurious border "positives" and the single spurious one from all depth-0 pixels (camera centre).
    inside = (q[..., 0] >= 0) & (q[..., 0] < W1) & (q[..., 1] >= 0) & (q[..., 1] < H1)
    ok = (depth0 > 0) & (p[..., 2] > 0) & inside
    idx = np.where(ok, np.nan_to_num(q[..., 1]) * W1 + np.nan_to_num(q[..., 0]), -1)
    return idx.astype(np.int64).ravel()


def _reciprocal(c_ab, c_ba):
    """``[N_a]`` bool: pixel ``i`` of view a maps to ``j`` and ``j`` maps back to ``i``."""
    safe = np.where(c_ab >= 0, c_ab, 0)
    return (c_ab >= 0) & (c_ba[safe] == np.arange(len(c_ab)))


# size: get_gt_warp's two views (depth, pose, intrinsics each) plus the sampler's rng, count and negative share
def gt_correspondences(depth0, depth1, T0_c2w, T1_c2w, K0, K1, rng, n=8192, nneg=0.5):
    """MASt3R-style reciprocal GT correspondences with negatives, for one pair (numpy, host side).

    Args:
      depth0, depth1: ``[H0, W0]``, ``[H1, W1]`` z-depth (0 = invalid).
      T0_c2w, T1_c2w: ``[4, 4]`` camera-to-world; K0, K1: ``[3, 3]`` OpenCV intrinsics.
      rng: ``np.random.Generator``; n: number of output rows; nneg: target fraction of negatives.

    Returns:
      ``corres0 [n, 2]``, ``corres1 [n, 2]`` int32 ``(x, y)`` pixel indices and ``valid [n]`` bool: first
      the positives (reciprocal nearest-pixel reprojections, sub-sampled to ``(1 - nneg) n``), then negatives
      (non-reciprocal pixels drawn independently per image without replacement). If the negatives run out,
      more positives fill in (as MASt3R); if both run out, negatives are redrawn with replacement.
    """
    depth0, depth1 = np.asarray(depth0, np.float64), np.asarray(depth1, np.float64)
    c01 = _project_to_index(depth0, T0_c2w, T1_c2w, K0, K1, depth1.shape)
    c10 = _project_to_index(depth1, T1_c2w, T0_c2w, K1, K0, depth0.shape)
    recip0, recip1 = _reciprocal(c01, c10), _reciprocal(c10, c01)
    pos0 = np.flatnonzero(recip0)
    neg0, neg1 = np.flatnonzero(~recip0), np.flatnonzero(~recip1)
    n_neg = min(n - min(len(pos0), int(n * (1 - nneg))), len(neg0), len(neg1))
    n_pos = min(len(pos0), n - n_neg)
    pos0 = pos0[rng.permutation(len(pos0))[:n_pos]]
    n_pad = n - n_pos - n_neg
    if n_pad and (len(neg0) == 0 or len(neg1) == 0):
        raise ValueError(f"cannot build {n} correspondences: no non-reciprocal pixel to pad with")
    idx0 = np.r_[pos0, rng.choice(neg0, n_neg, replace=False), rng.choice(neg0, n_pad)].astype(np.int64)
    idx1 = np.r_[c01[pos0], rng.choice(neg1, n_neg, replace=False), rng.choice(neg1, n_pad)].astype(np.int64)
    W0, W1 = depth0.shape[1], depth1.shape[1]
    corres0 = np.stack([idx0 % W0, idx0 // W0], -1).astype(np.int32)
    corres1 = np.stack([idx1 % W1, idx1 // W1], -1).astype(np.int32)
    return corres0, corres1, np.arange(n) < n_pos
