"""Warp -> dense match field -> balanced sparse matches (``spider/utils/utils.py``).

Coordinates are normalized (``[-1, 1]``, pixel centres at ``-1 + (2 i + 1) / N``, ``(x, y)`` order, see
:mod:`spider_jax.geometry.coords`). A dense warp has the column order ``[x0, y0, x1, y1]``: image 0 first in
both directions.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from spider_jax.geometry.coords import normalized_grid
from spider_jax.ops.sampling import resize_bilinear

_HIGHEST = jax.lax.Precision.HIGHEST


@partial(jax.jit, static_argnames=("inverse",))
def match_single(flow, certainty, cert16, inverse: bool = False):
    """Dense warp and match probability from the finest flow (official ``match_single``).

    1. ``cert -= 0.5 * lr * (lr < 0)`` with ``lr`` = cert16 bilinearly up-sampled (align_corners=False);
    2. ``prob = sigmoid(cert)``, zeroed where ``|flow_x| > 1`` or ``|flow_y| > 1``;
    3. flow clamped to ``[-1, 1]`` and paired with the pixel-centre grid of the flow's own image.

    Args:
      flow: ``[B, h, w, 2]`` normalized positions in the other image of every pixel of this one.
      certainty: ``[B, h, w]`` logits at the same resolution.
      cert16: ``[B, h16, w16]`` logits at scale 16 (in hi-res mode: those of the 512 pass).
      inverse: False for the warp 0 -> 1 (``[grid_0, flow]``), True for the warp 1 -> 0, which is then
        written image 0 first (``[flow, grid_1]``).

    Returns:
      warp ``[B, h, w, 4]`` as ``[x0, y0, x1, y1]`` and certainty ``[B, h, w]`` in ``[0, 1]``.
    """
    b, h, w, _ = flow.shape
    low = resize_bilinear(cert16[..., None], (h, w))[..., 0]
    certainty = certainty - 0.5 * low * (low < 0)
    prob = jax.nn.sigmoid(certainty)
    prob = jnp.where(jnp.any(jnp.abs(flow) > 1, axis=-1), 0.0, prob)
    flow = jnp.clip(flow, -1, 1)
    grid = jnp.broadcast_to(normalized_grid(h, w), (b, h, w, 2)).astype(flow.dtype)
    warp = jnp.concatenate([flow, grid] if inverse else [grid, flow], axis=-1)
    return warp, prob


@partial(jax.jit, static_argnames=("chunk",))
def kde(x, std: float = 0.1, chunk: int = 512):
    """Gaussian kernel density ``d_i = sum_j exp(-||x_i - x_j||^2 / (2 std^2))`` (self included).

    Precision: SPIDER calls ``kde(..., half=False)``, i.e. float32 (RoMa's default, float16, is 0.07 off the
    fp32 fixture and is not what SPIDER runs). The squared distances use the same matmul expansion
    ``|a|^2 + |b|^2 - 2 a.b`` as ``torch.cdist`` beyond 25 points (and the fixture), in float32; its
    rounding noise makes a point's self-term 0.99999 instead of 1 in places, so results agree to ~1e-5
    relative, not bit for bit. Rows are processed ``chunk`` at a time: 20000 points need ``chunk x 20000``
    floats at once, not 20000^2.

    Args:
      x: ``[N, D]`` points. std: kernel width.

    Returns:
      ``[N]`` float32 densities.
    """
    x = x.astype(jnp.float32)
    n = x.shape[0]
    sq = jnp.sum(x * x, axis=-1)
    pad = -n % chunk
    rows = jnp.pad(x, ((0, pad), (0, 0))).reshape(-1, chunk, x.shape[-1])
    rows_sq = jnp.pad(sq, (0, pad)).reshape(-1, chunk)

    def chunk_density(args):
        xc, sqc = args
        d2 = jnp.maximum(sqc[:, None] + sq[None, :] - 2 * jnp.dot(xc, x.T, precision=_HIGHEST), 0.0)
        return jnp.exp(-d2 / (2 * std**2)).sum(-1)

    return jax.lax.map(chunk_density, (rows, rows_sq)).reshape(-1)[:n]


def _sample_without_replacement(key, weights, num: int):
    """Indices of ``num`` draws without replacement, probability proportional to ``weights`` (Gumbel top-k,
    the same distribution as ``torch.multinomial(replacement=False)``). Zero weights come last; torch would
    raise if fewer than ``num`` weights are positive."""
    gumbel = jax.random.gumbel(key, weights.shape, jnp.float32)
    return jax.lax.top_k(jnp.log(weights) + gumbel, num)[1]


@partial(jax.jit, static_argnames=("num",))
def sample_threshold_balanced(key, warp_0to1, cert_0to1, warp_1to0, cert_1to0, num: int = 5000, thr: float = 0.05):
    """Balanced sampling of both warp directions (official ``sample_symmetric``, mode
    ``threshold_balanced``).

    Certainties above ``thr`` are set to 1; ``min(4 num, N)`` candidates are drawn without replacement from
    both fields together with weight = certainty; each gets a KDE density (std 0.1, 4-D normalized) and a
    weight ``1 / (density + 1)`` (``1e-7`` when density < 10); ``min(num, 4 num)`` of them are kept.

    Args:
      key: ``jax.random`` key.
      warp_0to1, cert_0to1: ``[h0, w0, 4]``, ``[h0, w0]`` from ``match_single(..., inverse=False)`` (batch
        dropped).
      warp_1to0, cert_1to0: ``[h1, w1, 4]``, ``[h1, w1]`` from ``match_single(..., inverse=True)`` (image 0
        first).

    Returns:
      matches ``[num', 4]`` normalized ``[x0, y0, x1, y1]`` and their thresholded certainty ``[num']``.
    """
    matches = jnp.concatenate([warp_0to1.reshape(-1, 4), warp_1to0.reshape(-1, 4)])
    cert = jnp.concatenate([cert_0to1.reshape(-1), cert_1to0.reshape(-1)])
    cert = jnp.where(cert > thr, 1.0, cert)
    key_good, key_balanced = jax.random.split(key)
    good = _sample_without_replacement(key_good, cert, min(4 * num, cert.shape[0]))
    good_matches, good_cert = matches[good], cert[good]
    density = kde(good_matches, std=0.1)
    p = jnp.where(density < 10, 1e-7, 1 / (density + 1))
    balanced = _sample_without_replacement(key_balanced, p, min(num, good.shape[0]))
    return good_matches[balanced], good_cert[balanced]
