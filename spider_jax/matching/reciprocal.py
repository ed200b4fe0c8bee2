"""Reciprocal nearest-neighbour descriptor matching (MASt3R ``fast_nn.fast_reciprocal_NNs`` and
``sparse_ga.extract_correspondences``).

Outputs are integer pixel indices ``(x, y)`` (column, row), **not** ``+0.5``-centred.

Speed: every nearest-neighbour query is an exact brute-force scan of the other image's descriptors, jitted
with static shapes. The scan keeps only each block's maximum score (a plain max-reduce, which fuses with
the matmul on XLA:CPU, unlike a variadic argmax over every block) and re-scores only the winning block to
find the index. Unlike MASt3R, each query step runs only the seeds that have not converged, de-duplicated and
padded to a size bucket (16, 24, 32, 48, 64, ...), so that only a handful of shapes get compiled. The work
is still ~Q x N x D multiply-adds per step (29 GFLOP for 3072 seeds at 384x512x24); see the tests' timing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_HIGHEST = jax.lax.Precision.HIGHEST
# Database rows per scan step (chosen by measurement: docs/SCALING.md, "Measurements behind code choices").
_BLOCK = 256


@jax.jit
def _nearest_kernel(table, query_idx, db, bias):
    """``argmax_j table[q] . db[j] + bias[j]`` for every ``q`` in ``query_idx`` -> ``[Q]`` int32.

    First index wins ties (strictly greater block maxima, then ``argmax``), like a blockwise torch.max.
    """
    queries = table[query_idx]
    db_blocks = db.reshape(-1, _BLOCK, db.shape[-1])
    bias_blocks = bias.reshape(-1, _BLOCK)

    def block_max(_, blk):
        d, bb = blk
        return None, jnp.max(jnp.dot(queries, d.T, precision=_HIGHEST) + bb, axis=1)

    _, maxima = jax.lax.scan(block_max, None, (db_blocks, bias_blocks))  # [n_blocks, Q]
    best = jnp.argmax(maxima, axis=0)
    scores = jnp.einsum("qd,qkd->qk", queries, db_blocks[best], precision=_HIGHEST) + bias_blocks[best]
    return (best * _BLOCK + jnp.argmax(scores, axis=1)).astype(jnp.int32)


class _Database:
    """One image's descriptors ``[N, D]`` on device, padded, with the score bias of ``dist``.

    ``dist='dot'``: score = q.x (MASt3R's setting). ``dist='l2'``: score = q.x - |x|^2 / 2, whose argmax is
    the Euclidean nearest neighbour. Padding rows get a bias of ``-inf`` so that they never win.
    """

    def __init__(self, desc, dist: str):
        flat = jnp.asarray(desc, jnp.float32).reshape(-1, desc.shape[-1])
        n = flat.shape[0]
        if dist == "dot":
            bias = jnp.zeros(n, jnp.float32)
        elif dist == "l2":
            bias = -0.5 * jnp.sum(flat * flat, axis=-1)
        else:
            raise ValueError(f"unknown dist {dist!r}; use 'dot' or 'l2'")
        pad = -n % _BLOCK
        self.table = flat
        self.db = jnp.pad(flat, ((0, pad), (0, 0)))
        self.bias = jnp.pad(bias, (0, pad), constant_values=-jnp.inf)


def _bucket(n: int) -> int:
    """Padded query count: the smallest of 16, 24, 32, 48, 64, 96, ... that holds ``n`` (<= 1/3 waste)."""
    if n <= 16:
        return 16
    pow2 = 1 << (n - 1).bit_length()
    return pow2 * 3 // 4 if pow2 * 3 // 4 >= n else pow2


def _nearest(src: _Database, query_idx: np.ndarray, dst: _Database) -> np.ndarray:
    """Nearest neighbours in ``dst`` of the ``src`` descriptors at flat indices ``query_idx`` (host ints)."""
    unique, inverse = np.unique(query_idx, return_inverse=True)
    padded = np.zeros(_bucket(len(unique)), np.int32)
    padded[: len(unique)] = unique
    nn = np.asarray(_nearest_kernel(src.table, padded, dst.db, dst.bias))
    return nn[: len(unique)][inverse]


def grid_seeds(h: int, w: int, subsample: int) -> np.ndarray:
    """Sorted flat indices ``y * w + x`` of the seed grid ``y, x = S//2, S//2 + S, ...``."""
    ys, xs = np.mgrid[subsample // 2 : h : subsample, subsample // 2 : w : subsample]
    return np.unique(xs.ravel() + w * ys.ravel()).astype(np.int64)


def _reciprocal_flat(db0: _Database, db1: _Database, seeds: np.ndarray, max_iter: int):
    """MASt3R's alternating NN iterations from ``seeds`` (flat indices of image 0, ``db0``'s).

    A seed converges when its match stops moving (then ``(idx0, idx1)`` is a mutual NN pair); the others
    are dropped after ``max_iter`` rounds. Returns the converged ``(idx0, idx1)``, unsorted.
    """
    idx0 = seeds.copy()
    idx1 = np.full_like(idx0, -1)
    old0, old1 = idx0.copy(), idx1.copy()
    active = np.ones(len(idx0), bool)
    for _ in range(max_iter):
        if not active.any():
            break
        idx1[active] = _nearest(db0, idx0[active], db1)
        active &= old1 != idx1
        if active.any():
            idx0[active] = _nearest(db1, idx1[active], db0)
        active &= old0 != idx0
        old0[:], old1[:] = idx0, idx1
    return idx0[~active], idx1[~active]


def unique_pairs(idx0: np.ndarray, idx1: np.ndarray, n1: int):
    """Unique ``(idx0, idx1)`` pairs sorted by ``idx0`` then ``idx1``, and the index of each pair's first
    occurrence (MASt3R's ``merge_corres``; ``n1`` = number of pixels of image 1)."""
    keys, first = np.unique(np.asarray(idx0, np.int64) * n1 + idx1, return_index=True)
    return keys // n1, keys % n1, first


def _to_xy(flat: np.ndarray, w: int) -> np.ndarray:
    """Flat ``y * w + x`` -> ``[N, 2]`` int64 ``(x, y)``."""
    return np.stack([flat % w, flat // w], axis=-1).astype(np.int64)


def fast_reciprocal_nns(desc0, desc1, subsample: int = 8, max_iter: int = 10, dist: str = "dot", ret_xy=True):
    """Mutual nearest neighbours reached from a seed grid (MASt3R ``fast_reciprocal_NNs``).

    Args:
      desc0: ``[H0, W0, D]`` descriptors of image 0 (seeds live here). desc1: ``[H1, W1, D]``, image 1's.
      subsample: seed stride S (16 at low resolution, 8 in the hi-res coarse pass).
      max_iter: alternating NN rounds. dist: ``'dot'`` (SPIDER/MASt3R) or ``'l2'``.
      ret_xy: return ``(x, y)`` pixel indices; otherwise flat indices ``y * W + x``.

    Returns:
      ``xy0 [M, 2]``, ``xy1 [M, 2]`` int64 (or ``idx0 [M]``, ``idx1 [M]``): unique converged pairs sorted
      by flat index in image 0, then in image 1.
    """
    (h0, w0, _), (h1, w1, _) = desc0.shape, desc1.shape
    seeds = grid_seeds(h0, w0, subsample)
    idx0, idx1 = _reciprocal_flat(_Database(desc0, dist), _Database(desc1, dist), seeds, max_iter)
    idx0, idx1, _ = unique_pairs(idx0, idx1, h1 * w1)
    if not ret_xy:
        return idx0, idx1
    return _to_xy(idx0, w0), _to_xy(idx1, w1)


# size: MASt3R's extract_correspondences(feats, qonfs, subsample): its 4 descriptor and 4 confidence maps
def extract_correspondences(
    desc0_0to1,
    desc1_0to1,
    desc0_1to0,
    desc1_1to0,
    conf0_0to1,
    conf1_0to1,
    conf0_1to0,
    conf1_1to0,
    subsample: int = 8,
    max_iter: int = 10,
):
    """Descriptor matches of a pair in both orders (MASt3R ``sparse_ga.extract_correspondences``).

    Naming as :class:`~spider_jax.models.spider.BothOrders`: ``descK_0to1`` describes image ``K`` in the
    order (0, 1), ``descK_1to0`` in the order (1, 0). The pairs of each order, (``desc0_0to1``,
    ``desc1_0to1``) and (``desc0_1to0``, ``desc1_1to0``), are matched both ways with MASt3R's iterations
    (dot product); the four lists are merged into unique pairs, and the first occurrence in the order
    (0, 1) then (1, 0) provides ``conf = sqrt(q0 q1)``.

    Args:
      desc0_*: ``[H0, W0, D]``; desc1_*: ``[H1, W1, D]``; conf*: ``[H, W]`` matching maps of the same names.

    Returns:
      ``xy0 [M, 2]``, ``xy1 [M, 2]`` int64 pixel indices ``(x, y)`` and ``conf [M]`` float32.
    """
    (h0, w0), (h1, w1) = desc0_0to1.shape[:2], desc1_0to1.shape[:2]
    idx0, idx1, q0, q1 = [], [], [], []
    orders = [(desc0_0to1, desc1_0to1, conf0_0to1, conf1_0to1), (desc0_1to0, desc1_1to0, conf0_1to0, conf1_1to0)]
    for d0, d1, c0, c1 in orders:
        db0, db1 = _Database(d0, "dot"), _Database(d1, "dot")
        a0, a1 = _reciprocal_flat(db0, db1, grid_seeds(h0, w0, subsample), max_iter)
        b1, b0 = _reciprocal_flat(db1, db0, grid_seeds(h1, w1, subsample), max_iter)
        idx0.append(np.r_[a0, b0])
        idx1.append(np.r_[a1, b1])
        q0.append(np.asarray(c0, np.float32).ravel()[idx0[-1]])
        q1.append(np.asarray(c1, np.float32).ravel()[idx1[-1]])
    idx0, idx1, first = unique_pairs(np.concatenate(idx0), np.concatenate(idx1), h1 * w1)
    conf = np.sqrt(np.concatenate(q0)[first] * np.concatenate(q1)[first])
    return _to_xy(idx0, w0), _to_xy(idx1, w1), conf
