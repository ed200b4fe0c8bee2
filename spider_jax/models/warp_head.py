"""Warp head: RoMa-style coarse-to-fine dense matcher (``spider/heads.py: WarpHead``, ``spider/roma.py``).

At scale 16 a Gaussian-process match embedding + a transformer classify every pixel of view 0 (the first
image of the ordered pair) into one of ``cls_res^2`` anchors of view 1; conv refiners with local correlation
then refine the warp at scales 16, 8, 4, 2, 1. Conventions: maps are NHWC; ``flow [B, h, w, 2]`` holds
normalized ``(x, y)`` coordinates in view 1 (``spider_jax/geometry/coords.py``); ``certainty [B, h, w]`` is
a cumulative logit. Between scales flow and certainty are bilinearly resized and carry no gradient.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from spider_jax.config import SCALES, SpiderConfig
from spider_jax.geometry.coords import linspace_centres, normalized_grid
from spider_jax.models import layers as L
from spider_jax.models.layers import BatchNorm, at_least_f32, attention, call, conv, gelu, make_stack, scan_stack
from spider_jax.ops.correlation import local_correlation
from spider_jax.ops.linalg import METHODS, spd_solve
from spider_jax.ops.sampling import grid_sample, resize_bilinear

REFINE_INIT = 4.0  # flow += s * delta / (4 * W): one output unit is s / 8 full-resolution pixels
GP_TEMPERATURE = 0.2
GP_NOISE = 0.1


class ProjBN(nnx.Module):
    """1x1 conv (with bias) + BatchNorm: the per-scale projection ``proj.{s}``."""

    def __init__(self, cin: int, cout: int, *, rngs: nnx.Rngs):
        self.conv = conv(cin, cout, 1, rngs=rngs)
        self.bn = BatchNorm(cout)

    def __call__(self, x):
        return self.bn(self.conv(x))


def set_gp_solver(model: nnx.Module, solver: str = "cholesky", iterations: int = 0) -> None:
    """Every :class:`GP` of ``model`` solves with ``solver`` (``'cholesky'`` or ``'cg'`` with ``iterations``
    steps, :func:`spider_jax.ops.linalg.spd_solve`); a graphdef attribute, so it travels into jit/export."""
    if solver not in METHODS or (solver == "cg" and iterations < 1):
        raise ValueError(f"solver must be one of {METHODS} (cg with iterations >= 1), got {solver!r}, {iterations}")
    for _, m in nnx.iter_graph(model):
        if isinstance(m, GP):
            m.solver, m.cg_iterations = solver, iterations


def cos_kernel(x, y):
    """``exp((cos(x, y) - 1) / T)`` for ``x [B, N, D]``, ``y [B, M, D]`` → ``[B, N, M]``."""
    c = jnp.einsum("bnd,bmd->bnm", x, y)
    c = c / (jnp.linalg.norm(x, axis=-1)[..., None] * jnp.linalg.norm(y, axis=-1)[:, None] + 1e-6)
    return jnp.exp((c - 1.0) / GP_TEMPERATURE)


class GP(nnx.Module):
    """GP posterior mean of view 1's Fourier coordinate embedding, evaluated at view 0's features (no covariance)."""

    def __init__(self, gp_dim: int, *, rngs: nnx.Rngs):
        self.pos_conv = conv(2, gp_dim, 1, rngs=rngs)
        # The solve of K_yy alpha = basis (``spider_jax.ops.linalg.spd_solve``): 'cholesky', or 'cg' with
        # ``cg_iterations`` steps (the ONNX export, where a Cholesky factorisation has no operator).
        self.solver, self.cg_iterations = "cholesky", 0

    def __call__(self, f0, f1):
        """``f0 [B, h0, w0, C]``, ``f1 [B, h1, w1, C]`` → ``mu [B, h0, w0, gp_dim]`` (float32)."""
        b, h0, w0, c = f0.shape
        h1, w1 = f1.shape[1:3]
        basis = jnp.cos(8 * math.pi * self.pos_conv(normalized_grid(h1, w1)[None]))
        basis = basis.reshape(1, h1 * w1, -1)
        dt = jnp.promote_types(f0.dtype, jnp.float32)  # the GP solve always runs in >= float32
        x = f0.reshape(b, h0 * w0, c).astype(dt)
        y = f1.reshape(b, h1 * w1, c).astype(dt)
        k_yy = cos_kernel(y, y) + GP_NOISE * jnp.eye(h1 * w1, dtype=dt)
        # K_yy + sigma*I is symmetric positive definite: a Cholesky solve replaces the explicit inverse.
        rhs = jnp.broadcast_to(basis, (b, *basis.shape[1:])).astype(dt)
        alpha = spd_solve(k_yy, rhs, method=self.solver, iterations=self.cg_iterations)
        return (cos_kernel(x, y) @ alpha).reshape(b, h0, w0, -1)


class MatchBlock(nnx.Module):
    """DINOv2-style block of the anchor classifier: LN eps 1e-5, qkv without bias, no LayerScale."""

    def __init__(self, dim: int, heads: int, *, rngs: nnx.Rngs):
        self.heads = heads
        self.norm1 = nnx.LayerNorm(dim, epsilon=1e-5, rngs=rngs)
        self.qkv = L.linear(dim, 3 * dim, use_bias=False, rngs=rngs)
        self.proj = L.linear(dim, dim, rngs=rngs)
        self.norm2 = nnx.LayerNorm(dim, epsilon=1e-5, rngs=rngs)
        self.fc1 = L.linear(dim, 4 * dim, rngs=rngs)
        self.fc2 = L.linear(4 * dim, dim, rngs=rngs)

    def __call__(self, x):
        b, n, c = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, c // self.heads)
        x = x + self.proj(attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]))
        return x + self.fc2(gelu(self.fc1(self.norm2(x))))


class EmbeddingDecoder(nnx.Module):
    """Transformer over ``concat(gp posterior, view-0 features)`` tokens → anchor logits + certainty logit."""

    def __init__(self, cfg: SpiderConfig, *, rngs: nnx.Rngs):
        dim = cfg.gp_dim + cfg.proj_dims[0]
        self.blocks = make_stack(lambda r: MatchBlock(dim, cfg.tf_heads, rngs=r), cfg.tf_depth, rngs)
        self.to_out = L.linear(dim, cfg.cls_res**2 + 1, rngs=rngs)
        self.remat = False  # recompute each block in the backward pass (spider_jax.models.policy)

    def __call__(self, gp_posterior, feats):
        b, h, w, _ = feats.shape
        tokens = jnp.concatenate([gp_posterior, feats.astype(gp_posterior.dtype)], axis=-1).reshape(b, h * w, -1)
        z, _ = scan_stack(self.blocks, lambda blk, t: blk(t).astype(t.dtype), tokens, remat=self.remat)
        out = at_least_f32(self.to_out(z).reshape(b, h, w, -1))
        return out[..., :-1], out[..., -1]


def cls_to_flow_refine(cls):
    """Anchor logits ``[B, h, w, res^2]`` → flow ``[B, h, w, 2]``: probability-weighted mean of the
    argmax anchor and its 4 neighbours (indices ±1, ±res clamped to the range, with RoMa's row wrap:
    ±1 at a row end spills into the adjacent row). No gradient, as in the official code."""
    cls = jax.lax.stop_gradient(cls)
    n = cls.shape[-1]
    res = round(math.sqrt(n))
    g = linspace_centres(res)
    gy, gx = jnp.meshgrid(g, g, indexing="ij")
    anchors = jnp.stack([gx, gy], axis=-1).reshape(n, 2)
    p = jax.nn.softmax(cls, axis=-1)
    mode = jnp.argmax(p, axis=-1)
    index = jnp.clip(jnp.stack([mode - 1, mode, mode + 1, mode - res, mode + res], axis=-1), 0, n - 1)
    neighbours = jnp.take_along_axis(p, index, axis=-1)[..., None]
    return jnp.sum(neighbours * anchors[index], axis=-2) / jnp.sum(neighbours, axis=-2)


class RefineBlock(nnx.Module):
    """Depthwise 5x5 conv → BatchNorm (torch momentum 0.01) → ReLU → 1x1 conv."""

    def __init__(self, dim: int, kernel: int, *, rngs: nnx.Rngs):
        self.dw = conv(dim, dim, kernel, groups=dim, rngs=rngs)
        self.bn = BatchNorm(dim, momentum=0.01)
        self.pw = conv(dim, dim, 1, rngs=rngs)
        self.remat = False  # recompute in the backward pass (spider_jax.models.policy)

    def __call__(self, x):
        return call(self, RefineBlock._forward, x)

    def _forward(self, x):
        return self.pw(jax.nn.relu(self.bn(self.dw(x))))


class ConvRefiner(nnx.Module):
    """Predicts a flow delta (2) and a certainty delta (1) at one scale from
    ``concat(f0, f1(flow), disp_emb(flow - grid), local_corr)`` (blocks in series, no residuals)."""

    def __init__(self, cfg: SpiderConfig, scale: int, *, rngs: nnx.Rngs):
        i = SCALES.index(scale)
        dim = cfg.refiner_dims(scale)
        self.radius = cfg.corr_radius[i]
        self.block1 = RefineBlock(dim, cfg.refiner_kernel, rngs=rngs)
        self.hidden_blocks = nnx.List(
            [RefineBlock(dim, cfg.refiner_kernel, rngs=rngs) for _ in range(cfg.hidden_blocks)]
        )
        self.out_conv = conv(dim, 3, 1, rngs=rngs)
        self.disp_emb = conv(2, cfg.disp_dims[i], 1, rngs=rngs)
        self.remat = False  # recompute in the backward pass (spider_jax.models.policy)

    def __call__(self, f0, f1, flow):
        return call(self, ConvRefiner._forward, f0, f1, flow)

    def _forward(self, f0, f1, flow):
        b, h, w, _ = f0.shape
        flow = jax.lax.stop_gradient(flow)
        x_hat = grid_sample(jax.lax.stop_gradient(f1), flow)
        # 40/32 is RoMa's displacement scaling; SPIDER always passes scale_factor = 1
        # (``SPIDER_two._downstream_headwarp`` leaves ``WarpHead.forward``'s default).
        emb = self.disp_emb(1.25 * (flow - normalized_grid(h, w)[None]))
        parts = [f0, x_hat, emb]
        if self.radius:
            parts.append(local_correlation(f0, f1, flow, self.radius))
        d = jnp.concatenate([p.astype(f0.dtype) for p in parts], axis=-1)
        x = self.block1(d)
        for blk in self.hidden_blocks:
            x = blk(x)
        out = at_least_f32(self.out_conv(x))  # flow and certainty deltas accumulate in float32
        return out[..., :2], out[..., 2], d


class WarpHead(nnx.Module):
    def __init__(self, cfg: SpiderConfig, *, rngs: nnx.Rngs):
        dims = cfg.pyramid_dims()
        self.proj = nnx.Dict({f"s{s}": ProjBN(dims[s], cfg.proj_dims[i], rngs=rngs) for i, s in enumerate(SCALES)})
        self.gp = GP(cfg.gp_dim, rngs=rngs)
        self.embedding_decoder = EmbeddingDecoder(cfg, rngs=rngs)
        self.refiners = nnx.Dict({f"s{s}": ConvRefiner(cfg, s, rngs=rngs) for s in SCALES})

    def project(self, scale: int, feats):
        """Per-image projection of one pyramid level ``[B, h, w, C_s]`` (shared by both directions)."""
        return self.proj[f"s{scale}"](feats)

    def decode(self, p0: dict, p1: dict, init: dict | None = None) -> dict:
        """Coarse-to-fine warp view 0 → view 1 from the projected pyramids ``{s: [B, h_s, w_s, C]}`` of both views.

        ``init`` (high-resolution mode, the official ``two_symmetric_inference_upsample``): a low-resolution
        pass's ``{'flow': [B, h, w, 2], 'certainty': [B, h, w]}``, resized to scale 8; then only refiners 8, 4,
        2, 1 run.
        Returns ``{s: {'flow', 'certainty', 'delta_flow', 'delta_certainty', 'refiner_input'}}`` plus
        ``'gm_cls' [B, h, w, res^2]``, ``'gm_certainty'``, ``'gp_posterior'`` at ``s = 16``.
        """
        h, w = p0[1].shape[1:3]  # scale 1
        scales = SCALES if init is None else SCALES[1:]
        if init is not None:
            size = p0[8].shape[1:3]
            flow = resize_bilinear(init["flow"], size)
            cert = resize_bilinear(init["certainty"][..., None], size)[..., 0]
        out = {}
        for s in scales:
            f0, f1 = p0[s], p1[s]
            rec = {}
            if s == 16:
                post = self.gp(f0, f1)
                gm_cls, gm_cert = self.embedding_decoder(post, f0)
                flow, cert = cls_to_flow_refine(gm_cls), gm_cert
                rec.update(gm_cls=gm_cls, gm_certainty=gm_cert, gp_posterior=post)
            delta, dcert, d = self.refiners[f"s{s}"](f0, f1, flow)
            flow = flow + s * delta / (REFINE_INIT * jnp.array([w, h], jnp.float32))
            cert = cert + dcert
            rec.update(flow=flow, certainty=cert, delta_flow=delta, delta_certainty=dcert, refiner_input=d)
            out[s] = rec
            if s != 1:
                size = p0[s // 2].shape[1:3]
                flow = jax.lax.stop_gradient(resize_bilinear(flow, size))
                cert = jax.lax.stop_gradient(resize_bilinear(cert[..., None], size)[..., 0])
        return out
