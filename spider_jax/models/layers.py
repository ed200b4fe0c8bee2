"""Shared building blocks: BatchNorm with SPIDER's three modes, attention, 2-D RoPE, block stacking, and
the two per-module switches of :mod:`spider_jax.models.policy` (compute ``dtype``, ``remat``).

All maps are NHWC and all token sequences ``[B, N, C]`` (row-major over the token grid). Parameters are
always float32; a module's compute ``dtype`` (``None`` = float32) casts its inputs and weights for the
matmul or convolution only. Normalisation statistics, softmax and everything the losses read stay in
float32.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

BN_MODES = ("eval", "official", "train")


class BatchNorm(nnx.Module):
    """``torch.nn.BatchNorm2d`` on NHWC maps, with an explicit statistics mode.

    ``mode`` (set for a whole model with :func:`set_bn_mode`):

    * ``'eval'`` — running statistics (normal inference).
    * ``'official'`` — statistics of the call, as the released evaluation code produces them (it never
      calls ``model.eval()``). Statistics are taken **per sample** (over H, W), or pooled over
      ``groups`` equal segments of the batch (sample ``i`` with ``i + B/groups``, …) — this is the
      official grouping for one pair at a time and makes every pair independent of what else is in
      the batch. Running statistics are not touched.
    * ``'train'`` — statistics of the whole batch; running statistics are updated with ``momentum``
      (PyTorch convention: ``new = (1 - m) * old + m * batch``, unbiased variance).

    The default is ``'official'``: the released checkpoint was evaluated (and the paper's numbers
    produced) with per-call statistics, so that is what "the paper's matches" means. ``'eval'`` is the
    textbook alternative; the two differ a lot (fine flows by several pixels, descriptors by up to 0.9
    on the random-weight fixtures), which is why both are tested against the reference.
    """

    def __init__(self, num_features: int, *, momentum: float = 0.1, eps: float = 1e-5):
        self.scale = nnx.Param(jnp.ones((num_features,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((num_features,), jnp.float32))
        self.mean = nnx.BatchStat(jnp.zeros((num_features,), jnp.float32))
        self.var = nnx.BatchStat(jnp.ones((num_features,), jnp.float32))
        self.momentum = momentum
        self.eps = eps
        self.mode = "official"

    def __call__(self, x, groups: int = 1):
        out_dtype, x = x.dtype, at_least_f32(x)  # statistics in float32 (or wider)
        if self.mode == "eval":
            mean, var = self.mean[...], self.var[...]
        elif self.mode == "official":
            n = x.shape[0]
            xs = x.reshape(groups, n // groups, *x.shape[1:])
            mean = jnp.mean(xs, axis=(0, 2, 3), keepdims=True)
            var = jnp.mean(jnp.square(xs - mean), axis=(0, 2, 3), keepdims=True)
            mean = jnp.broadcast_to(mean, (groups, *mean.shape[1:])).reshape(n, 1, 1, -1)
            var = jnp.broadcast_to(var, (groups, *var.shape[1:])).reshape(n, 1, 1, -1)
        elif self.mode == "train":
            mean = jnp.mean(x, axis=(0, 1, 2))
            var = jnp.mean(jnp.square(x - mean), axis=(0, 1, 2))
            count = x.size // x.shape[-1]
            unbiased = var * count / max(count - 1, 1)
            m = self.momentum
            self.mean[...] = (1 - m) * self.mean[...] + m * jax.lax.stop_gradient(mean)
            self.var[...] = (1 - m) * self.var[...] + m * jax.lax.stop_gradient(unbiased)
        else:
            raise ValueError(f"unknown BatchNorm mode {self.mode!r}; expected one of {BN_MODES}")
        inv = jax.lax.rsqrt(var + self.eps) * self.scale[...]
        return ((x - mean) * inv + self.bias[...]).astype(out_dtype)


def at_least_f32(x):
    """``x`` in float32, or kept in float64 (``--x64`` runs): what outputs and accumulators are kept in."""
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def set_bn_mode(model: nnx.Module, mode: str) -> None:
    """Set the statistics mode of every :class:`BatchNorm` in ``model`` (see its docstring)."""
    if mode not in BN_MODES:
        raise ValueError(f"unknown BatchNorm mode {mode!r}; expected one of {BN_MODES}")
    for _, module in nnx.iter_graph(model):
        if isinstance(module, BatchNorm):
            module.mode = mode


_LECUN_NORMAL = jax.nn.initializers.lecun_normal()
_TRUNCATED_STD = 0.87962566103423978  # the stddev of a standard normal truncated to (-2, 2), as jax's


@functools.partial(jax.jit, static_argnums=2)
def _first(draw, stddev, shape):
    return draw[: math.prod(shape)].reshape(shape) * stddev


def lecun_normal_init(key, shape, dtype=jnp.float32):
    """``jax.nn.initializers.lecun_normal()(key, shape, dtype)`` (flax's default kernel initialiser), value
    for value, in a fraction of the compilations. Outside ``jit`` jax compiles the truncated-normal draw once
    per parameter shape (~0.27 s each on XLA:CPU: ~40 s for the ~150 shapes of the tiny model, in every
    process that builds one). With the partitionable threefry (jax's default), element ``i`` of a draw
    depends on the key and ``i`` only, so the ``n`` values of a shape are the first ``n`` of a draw of the
    next power of two: one compiled draw per power of two (checked bit for bit against jax's in
    ``tests/test_init.py``). One module-level function, so that modules built with it compare equal."""
    shape = tuple(int(d) for d in shape)
    n = math.prod(shape)
    if len(shape) < 2 or n == 0 or not jax.config.jax_threefry_partitionable:
        return _LECUN_NORMAL(key, shape, dtype)
    # jax's variance_scaling(1.0, "fan_in", "truncated_normal", in_axis=-2, out_axis=-1), same arithmetic
    fan_in = shape[-2] * (n / shape[-2] / shape[-1] / 1)
    stddev = jnp.sqrt(jnp.array(1.0 / fan_in, dtype=dtype)) / jnp.array(_TRUNCATED_STD, dtype)
    draw = jax.random.truncated_normal(key, -2, 2, (1 << (n - 1).bit_length(),), dtype)
    return _first(draw, stddev, shape)


def linear(din: int, dout: int, *, rngs: nnx.Rngs, use_bias: bool = True) -> nnx.Linear:
    """``nnx.Linear`` with its default initialisation, drawn by :func:`lecun_normal_init`."""
    return nnx.Linear(din, dout, use_bias=use_bias, kernel_init=lecun_normal_init, rngs=rngs)


class Conv2d(nnx.Module):
    """2-D convolution on NHWC maps with ``kernel [kh, kw, cin / groups, cout]`` (Flax layout).

    Three cases get a faster formulation than XLA's generic convolution (measured on CPU at SPIDER's
    shapes): 1x1 convolutions are an einsum (2–3x), depthwise convolutions a sum of shifted products
    (~10x: XLA:CPU has no fast grouped-conv kernel), and the non-overlapping patch embedding a reshape +
    einsum. Results equal ``lax.conv_general_dilated`` up to float rounding.
    """

    def __init__(self, cin: int, cout: int, k: int, *, rngs: nnx.Rngs, bias: bool = True, groups: int = 1,
                 stride: int = 1):  # fmt: skip
        if groups not in (1, cin) or (groups == cin and cout != cin):
            raise ValueError("only dense or depthwise (groups == cin == cout) convolutions are supported")
        self.kernel = nnx.Param(lecun_normal_init(rngs.params(), (k, k, cin // groups, cout), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((cout,), jnp.float32)) if bias else None
        self.k, self.groups, self.stride = k, groups, stride
        self.dtype = None  # compute dtype (spider_jax.models.policy); None = float32

    def __call__(self, x):
        w = self.kernel[...]
        if self.dtype is not None:
            x, w = x.astype(self.dtype), w.astype(self.dtype)
        if self.stride == self.k and self.k > 1:  # non-overlapping patches ("VALID")
            b, h, wd, c = x.shape
            p = self.k
            x = x.reshape(b, h // p, p, wd // p, p, c)
            y = jnp.einsum("bhiwjc,ijcd->bhwd", x, w)
        elif self.k == 1:
            y = jnp.einsum("bhwc,cd->bhwd", x, w[0, 0])
        elif self.groups > 1:
            y = _depthwise_same(x, w[:, :, 0, :])
        else:
            y = jax.lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y if self.bias is None else y + self.bias[...].astype(y.dtype)


def _depthwise_same(x, w):
    """Depthwise 'same' convolution as a sum of ``k^2`` shifted, per-channel-scaled copies."""
    k = w.shape[0]
    pad = k // 2
    _, h, wd, _ = x.shape
    xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    out = jnp.zeros_like(x)
    for i in range(k):
        for j in range(k):
            out = out + xp[:, i : i + h, j : j + wd, :] * w[i, j]
    return out


def conv(cin: int, cout: int, k: int, *, rngs: nnx.Rngs, bias: bool = True, groups: int = 1) -> Conv2d:
    """Stride-1 'same' convolution (PyTorch ``padding=k // 2`` for odd ``k``), NHWC."""
    return Conv2d(cin, cout, k, rngs=rngs, bias=bias, groups=groups)


def gelu(x):
    """Exact (erf) GELU, as ``torch.nn.GELU()``."""
    return jax.nn.gelu(x, approximate=False)


def attention(q, k, v):
    """Softmax attention. ``q [B, N, H, D]``, ``k, v [B, M, H, D]`` → ``[B, N, H * D]`` in ``v``'s dtype.

    Logits and softmax are float32 whatever the inputs' dtype. On GPU this is
    ``jax.nn.dot_product_attention`` (cuDNN flash attention where it applies; the same function, checked
    against this one in ``tests/test_model.py``); elsewhere the einsum form, ~20 % faster on XLA:CPU.
    """
    b, n, h, d = q.shape
    if jax.default_backend() == "gpu":
        return jax.nn.dot_product_attention(q, k, v).reshape(b, n, h * d)
    return _einsum_attention(q, k, v).reshape(b, n, h * d)


def _einsum_attention(q, k, v):
    d = q.shape[-1]
    logits = jnp.einsum("bnhd,bmhd->bhnm", q * jnp.asarray(d**-0.5, q.dtype), k, preferred_element_type=jnp.float32)
    weights = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bhnm,bmhd->bnhd", weights, v)


def rope_tables(h: int, w: int, head_dim: int, base: float) -> tuple[np.ndarray, np.ndarray]:
    """cos/sin tables ``[N, head_dim]`` of CroCo's RoPE2D for an ``h x w`` token grid, as numpy constants.

    The first half of each head encodes the row ``y``, the second half the column ``x``; inside each
    half the rotate-half convention with ``inv_freq_j = base^(-j / (D/4))``, ``j < D/4``. The grid is
    static, so the tables are computed in numpy (float64, cast to float32) at trace time: a jitted or
    exported pass holds them as constants (no Range/Pow/Cos/Sin in an exported or ONNX graph).
    """
    h, w, head_dim = int(h), int(w), int(head_dim)
    if head_dim % 4:
        raise ValueError(f"rope_tables: head_dim must be a multiple of 4 (two axes, rotate-half), got {head_dim}")
    quarter = head_dim // 4
    inv_freq = 1.0 / (float(base) ** (np.arange(quarter, dtype=np.float64) / quarter))
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    ty = ys.reshape(-1, 1) * inv_freq
    tx = xs.reshape(-1, 1) * inv_freq
    theta = np.concatenate([ty, ty, tx, tx], axis=-1)
    return np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)


def apply_rope(t, tables):
    """Rotate ``t [B, N, H, D]`` with ``tables = rope_tables(...)`` (each ``[N, D]``)."""
    cos, sin = tables
    t1, t2, t3, t4 = jnp.split(t, 4, axis=-1)
    rotated = jnp.concatenate([-t2, t1, -t4, t3], axis=-1)
    return t * cos[:, None, :] + rotated * sin[:, None, :]


def make_stack(make: Callable[[nnx.Rngs], nnx.Module], depth: int, rngs: nnx.Rngs) -> nnx.Module:
    """``depth`` modules built by ``make(rngs)``, as one module whose arrays have a leading ``[depth]`` axis.

    The blocks are initialised under ``jax.vmap`` (one batched init, no per-block copies to stack); run
    the result with :func:`scan_stack`. One scanned block compiles in a fraction of the time of
    ``depth`` unrolled ones (24 ViT-L blocks: ~0.3 s instead of ~6 s).
    """
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: make(nnx.Rngs(0))))
    keys = jax.random.split(rngs.params(), depth)
    state = jax.vmap(lambda k: nnx.state(make(nnx.Rngs(k))))(keys)
    return nnx.merge(graphdef, state)


def scan_stack(stack: nnx.Module, step: Callable, carry, *, collect: bool = False, remat: bool = False):
    """``carry = step(block_i, carry)`` for every block of a :func:`make_stack` module, in order.

    Returns ``(carry, per_block)`` where ``per_block`` stacks each step's carry when ``collect``. ``remat``
    recomputes each block in the backward pass instead of keeping its activations (the blocks must not
    update state, which holds for the attention blocks stacked here).
    """
    graphdef, state = nnx.split(stack)

    def body(c, s):
        c = step(nnx.merge(graphdef, s), c)
        return c, (c if collect else None)

    return jax.lax.scan(jax.checkpoint(body) if remat else body, carry, state)


def call(module: nnx.Module, method: Callable, *args):
    """``method(module, *args)``, rematerialised (``nnx.remat``: activations recomputed in the backward
    pass, BatchNorm statistics still updated) when ``module.remat`` is set (:mod:`spider_jax.models.policy`)."""
    if getattr(module, "remat", False):
        return nnx.remat(method)(module, *args)
    return method(module, *args)
