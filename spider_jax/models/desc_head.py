"""Descriptor head: MultiscaleFeatureRefiner (MSFR), coarse-to-fine FusionGates (``spider/heads.py``).

Input: one image's pyramid ``{1, 2, 4, 8: VGG maps, 16: feat16}`` as NHWC maps. Output:
``desc [B, H, W, desc_dim]`` (L2-normalised, no eps, as the official code) and
``desc_conf [B, H, W]`` (``exp`` of a logit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from spider_jax.config import SCALES, SpiderConfig
from spider_jax.models.layers import BatchNorm, at_least_f32, call, conv
from spider_jax.ops.sampling import resize_bilinear


class ResidualBottleneck(nnx.Module):
    """``ReLU(BN(conv3x3(ReLU(BN(conv1x1(x))))) + shortcut(x))``, ``mid = max(2 out, min(in, 512))``."""

    def __init__(self, cin: int, cout: int, *, rngs: nnx.Rngs):
        mid = max(2 * cout, min(cin, 512))
        self.conv1 = conv(cin, mid, 1, bias=False, rngs=rngs)
        self.bn1 = BatchNorm(mid)
        self.conv2 = conv(mid, cout, 3, bias=False, rngs=rngs)
        self.bn2 = BatchNorm(cout)
        self.short = conv(cin, cout, 1, bias=False, rngs=rngs) if cin != cout else None
        self.remat = False  # recompute in the backward pass (spider_jax.models.policy)

    def __call__(self, x):
        return call(self, ResidualBottleneck._forward, x)

    def _forward(self, x):
        y = self.bn2(self.conv2(jax.nn.relu(self.bn1(self.conv1(x)))))
        return jax.nn.relu(y + (self.short(x) if self.short is not None else x))


class FusionGate(nnx.Module):
    """``alpha = sigmoid(G([x_up, f]))``; ``out = conv3x3(alpha x_up + (1 - alpha) f)``."""

    def __init__(self, ch: int, *, rngs: nnx.Rngs):
        self.gate_conv1 = conv(2 * ch, ch, 1, bias=False, rngs=rngs)
        self.gate_bn = BatchNorm(ch)
        self.gate_conv2 = conv(ch, 1, 3, rngs=rngs)
        # zero-initialised last gate conv: alpha = 0.5 at the start of training (official init)
        self.gate_conv2.kernel[...] = jnp.zeros_like(self.gate_conv2.kernel[...])
        self.refine = conv(ch, ch, 3, rngs=rngs)
        self.remat = False  # recompute in the backward pass (spider_jax.models.policy)

    def __call__(self, x_up, f):
        return call(self, FusionGate._forward, x_up, f)

    def _forward(self, x_up, f):
        x_up = x_up.astype(f.dtype)
        g = self.gate_conv2(jax.nn.relu(self.gate_bn(self.gate_conv1(jnp.concatenate([x_up, f], -1)))))
        alpha = jax.nn.sigmoid(g)
        return self.refine(alpha * x_up + (1.0 - alpha) * f), alpha[..., 0]


class DescriptorHead(nnx.Module):
    def __init__(self, cfg: SpiderConfig, *, rngs: nnx.Rngs):
        dims = cfg.pyramid_dims()
        hid = cfg.msfr_hidden
        self.proj_blocks = nnx.List(
            [ResidualBottleneck(dims[s], p, rngs=rngs) for s, p in zip(SCALES, cfg.msfr_proj_dims)]
        )
        self.to_hidden = nnx.List([conv(p, hid, 1, bias=False, rngs=rngs) for p in cfg.msfr_proj_dims])
        self.fuse = nnx.List([FusionGate(hid, rngs=rngs) for _ in SCALES[1:]])
        self.head_desc1 = conv(hid, hid, 3, rngs=rngs)
        self.head_desc2 = conv(hid, cfg.desc_dim, 1, rngs=rngs)
        self.head_conf1 = conv(hid, hid, 3, rngs=rngs)
        self.head_conf2 = conv(hid, 1, 1, rngs=rngs)

    def __call__(self, pyramid: dict) -> dict:
        """``pyramid {s: [B, H/s, W/s, C_s]}`` → ``{'desc', 'desc_conf'}`` plus per-stage maps."""
        rec = {}
        proj = []
        for i, s in enumerate(SCALES):
            p = self.proj_blocks[i](pyramid[s])
            rec[f"proj_block{i}"] = p
            proj.append(self.to_hidden[i](p))
            rec[f"to_hidden{i}"] = proj[-1]
        x = proj[0]
        for i, (s, f) in enumerate(zip(SCALES[1:], proj[1:])):
            x, alpha = self.fuse[i](resize_bilinear(x, f.shape[1:3]), f)
            rec[f"fuse{SCALES[i]}_{s}/y"] = x
            rec[f"fuse{SCALES[i]}_{s}/alpha"] = alpha
        desc = at_least_f32(self.head_desc2(jax.nn.relu(self.head_desc1(x))))
        conf = at_least_f32(self.head_conf2(jax.nn.relu(self.head_conf1(x)))[..., 0])
        rec["desc"] = desc / jnp.linalg.norm(desc, axis=-1, keepdims=True)
        rec["desc_conf"] = jnp.exp(conf)
        return rec
