"""VGG19-BN fine encoder (torchvision ``vgg19_bn().features[:40]``), tapped before each max-pool.

``img [B, H, W, 3]`` (the same ``[-1, 1]`` tensor as the ViT: ``ImgNorm`` of ``spider/utils/image.py``, no
ImageNet mean/std) → ``[s1, s2, s4, s8]`` maps ``[B, H/s, W/s, C_s]`` with ``C = vgg_widths``. The final
pool (index 39) is discarded, so it is not run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from spider_jax.models.layers import BatchNorm, call, conv

BLOCK_CONVS = (2, 2, 4, 4)  # convs per block of features[:40]


def torch_layer_indices() -> list[int]:
    """``features`` indices of the 12 convs (their BN is at ``i + 1``, ReLU at ``i + 2``)."""
    idx, i = [], 0
    for n in BLOCK_CONVS:
        for _ in range(n):
            idx.append(i)
            i += 3
        i += 1  # max-pool
    return idx


class VGG19BN(nnx.Module):
    def __init__(self, widths: tuple[int, ...], *, rngs: nnx.Rngs):
        convs, bns, cin = [], [], 3
        for n, w in zip(BLOCK_CONVS, widths):
            for _ in range(n):
                convs.append(conv(cin, w, 3, rngs=rngs))
                bns.append(BatchNorm(w))
                cin = w
        self.convs = nnx.List(convs)
        self.bns = nnx.List(bns)
        self.remat = False  # recompute each conv layer in the backward pass (spider_jax.models.policy)

    def __call__(self, img, groups: int = 1):
        """``groups``: BatchNorm 'official' pooling (2 when ``img`` stacks both images of each pair)."""
        feats, x, layer = [], img, 0
        for b, n in enumerate(BLOCK_CONVS):
            if b:
                x = _max_pool2(x)
            for _ in range(n):
                x = call(self, _layer_fn(layer, groups), x)
                layer += 1
            feats.append(x)
        return feats


def _layer_fn(layer: int, groups: int):
    """``(vgg, x) -> ReLU(BN(conv(x)))`` of conv ``layer``; under remat only its input is kept (the ints
    stay static)."""
    return lambda vgg, x: jax.nn.relu(vgg.bns[layer](vgg.convs[layer](x), groups))


def _max_pool2(x):
    """2x2 max-pool, stride 2 (odd last row / column dropped), as ``lax.reduce_window``: the same values as a
    ``jnp.max`` over 2x2 blocks, but its gradient (``select_and_scatter_add``, all of it to one maximum of
    each window, as torch's) needs no tie count. ``jnp.max``'s gradient divides by the number of window
    entries equal to the maximum, and that count came out 0 inside the compiled trunk's backward (XLA:CPU at
    ``--xla_backend_optimization_level=0``: ~30 % of the windows of each pool, although each window's
    maximum equals one of its entries bit for bit), so every ``cnn1`` gradient was inf / NaN in the tiny
    warp-head train step (``tests/test_nan_hazard.py``; the pool alone on the same values was fine)."""
    _, h, w, _ = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")
