"""Precision and rematerialisation policies of a SPIDER model, set like the BatchNorm mode: as static
attributes of its modules, so they travel in the graphdef that training and inference compile.

Precision (``set_precision``):

============  ==========================================================================================
``float32``   everything in float32 (the parity-tested default)
``official``  encoder and decoders in float32, the warp head and both descriptor heads in bfloat16: what
              the released CUDA inference does with ``torch.autocast`` around the heads (the VGG trunks,
              computed before it, stay float32)
``bfloat16``  every matmul and convolution in bfloat16 (ViT, VGG trunks, heads)
============  ==========================================================================================

In every policy parameters, optimizer state, normalisation statistics, softmax, the GP (its Fourier
embedding ``cos(8 pi x)`` and its Cholesky solve), the flow / certainty accumulators, the descriptors'
normalisation and the losses are float32; only the inputs of matmuls and convolutions are cast.

Rematerialisation (``set_remat``) trades compute for memory in the backward pass of training:

=========  =============================================================================================
``none``   keep every activation (fastest)
``heads``  recompute each warp refiner (only its inputs are kept; while it is recomputed, only the
           inputs of its conv blocks), the anchor classifier's transformer blocks, and the descriptor
           heads' bottleneck and fusion-gate blocks (``jax.checkpoint``, nothing saved inside a unit)
``full``   ``heads`` plus every conv + BatchNorm + ReLU layer of both VGG19-BN trunks (trained with the
           heads; only each layer's input is kept)
``all``    ``full`` plus every scanned ViT block of the backbone (encoder and both decoders: only each
           block's input is kept), for training the backbone (``TrainConfig.train_backbone``)
=========  =============================================================================================

A frozen backbone has no backward pass (it is not differentiated), so only ``all`` rematerialises it, and
only a trained one has anything to recompute.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from spider_jax.models.backbone import Backbone
from spider_jax.models.desc_head import FusionGate, ResidualBottleneck
from spider_jax.models.layers import Conv2d
from spider_jax.models.vgg import VGG19BN
from spider_jax.models.warp_head import GP, ConvRefiner, EmbeddingDecoder, RefineBlock

PRECISIONS = ("float32", "official", "bfloat16")
REMATS = ("none", "heads", "full", "all")
_BF16_PARTS = {
    "float32": (),
    "official": ("warp_head", "head1", "head2"),
    "bfloat16": ("backbone", "cnn1", "cnn2", "warp_head", "head1", "head2"),
}
_REMAT_TYPES = {
    "none": (),
    "heads": (ConvRefiner, RefineBlock, EmbeddingDecoder, ResidualBottleneck, FusionGate),
    "full": (ConvRefiner, RefineBlock, EmbeddingDecoder, ResidualBottleneck, FusionGate, VGG19BN),
    "all": (ConvRefiner, RefineBlock, EmbeddingDecoder, ResidualBottleneck, FusionGate, VGG19BN, Backbone),
}


def validate(precision: str | None = None, remat: str | None = None) -> None:
    """Raise ``ValueError`` naming the choices for an unknown policy name."""
    if precision is not None and precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
    if remat is not None and remat not in REMATS:
        raise ValueError(f"unknown remat policy {remat!r}; expected one of {REMATS}")


def _compute_modules(module: nnx.Module):
    """``(path, m)`` of every matmul / convolution module under ``module``, except the GP's (float32 always)."""
    skip = {id(m) for _, gp in nnx.iter_graph(module) if isinstance(gp, GP) for _, m in nnx.iter_graph(gp)}
    return [(p, m) for p, m in nnx.iter_graph(module) if id(m) not in skip and isinstance(m, Conv2d | nnx.Linear)]


def _set_dtype(path, m: nnx.Module, dtype) -> None:
    """``m.dtype = dtype``; ``ValueError`` where its kernel is stored narrower than that (rounded for inference
    by :func:`store_weights_in_compute_dtype`): float32 compute from rounded weights would pass for the
    float32 model."""
    want, have = jnp.dtype(dtype or jnp.float32), m.kernel[...].dtype
    if jnp.finfo(have).bits < jnp.finfo(want).bits:
        name = "/".join(map(str, path)) or type(m).__name__
        raise ValueError(f"{name}: its kernel is stored in {have} (inference-only weights); load the model again "
                         f"to compute in {want}")  # fmt: skip
    m.dtype = dtype


def _bf16_modules(model: nnx.Module, precision: str) -> set[int]:
    """``id`` of every module under the parts that ``precision`` computes in bfloat16."""
    validate(precision=precision)
    return {id(m) for name in _BF16_PARTS[precision] for _, m in nnx.iter_graph(getattr(model, name))}


def bf16_kernel_paths(model: nnx.Module, precision: str) -> frozenset[tuple]:
    """Pure-dict paths of the kernels that ``precision`` computes in bfloat16 (those
    :func:`store_weights_in_compute_dtype` rounds). Reads only the module graph, so an abstract model
    (``nnx.eval_shape``) answers it without allocating a parameter (``params.inference_dtypes``)."""
    bf16 = _bf16_modules(model, precision)
    return frozenset((*path, "kernel") for path, m in _compute_modules(model) if id(m) in bf16)


def set_precision(model: nnx.Module, precision: str) -> None:
    """Apply a precision policy (module docstring) to a :class:`~spider_jax.models.spider.SPIDER`."""
    bf16 = _bf16_modules(model, precision)
    for path, m in _compute_modules(model):
        _set_dtype(path, m, jnp.bfloat16 if id(m) in bf16 else None)


def store_weights_in_compute_dtype(model: nnx.Module) -> int:
    """Keep each matmul / convolution kernel in its module's compute dtype (set by :func:`set_precision`):
    under ``bfloat16`` the released model's weights take half the memory (1.33 instead of 2.65 GB).

    For inference only (training keeps a float32 master copy). This casts a built model, which held its
    float32 kernels until now; to build one in these dtypes from the start, leaf by leaf, pass
    ``params.inference_dtypes(cfg, precision)`` to ``params.random_model`` or ``precision`` to
    ``checkpoint.load`` (``SpiderMatcher`` does). Each such kernel is cast to that dtype before
    its matmul anyway, so the outputs stay within the policy's measured deviation from float32; they are not
    bit for bit those of the float32-stored model (XLA:CPU rounds the two programs differently from the VGG
    trunks' scale 4 on, ``tests/test_policy.py``). The float32 weights are gone: setting a wider precision
    afterwards raises. Biases, normalisation parameters and statistics stay float32. Returns the bytes saved."""
    saved = 0
    for _, m in _compute_modules(model):
        w = m.kernel[...]
        if m.dtype is not None and w.dtype != m.dtype:
            m.kernel = nnx.Param(w.astype(m.dtype))
            saved += w.nbytes - m.kernel[...].nbytes
    return saved


def set_remat(model: nnx.Module, remat: str) -> None:
    """Apply a rematerialisation policy (module docstring) to a SPIDER model."""
    validate(remat=remat)
    for _, m in nnx.iter_graph(model):
        if isinstance(m, _REMAT_TYPES["all"]):
            m.remat = isinstance(m, _REMAT_TYPES[remat])


def apply_policy(model: nnx.Module, *, precision: str = "float32", remat: str = "none") -> nnx.Module:
    """``set_precision`` and ``set_remat`` in one call; returns ``model``."""
    set_precision(model, precision)
    set_remat(model, remat)
    return model
