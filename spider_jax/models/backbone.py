"""CroCo / MASt3R backbone: ViT encoder + two asymmetric cross-attention decoders, RoPE-2D.

Shapes: images ``[B, H, W, 3]`` in ``[-1, 1]`` with ``H, W`` multiples of the patch size; tokens
``[B, N, C]`` in row-major order of the ``(H/16) x (W/16)`` grid; RoPE positions are ``(row, col)``
integers starting at 0 for every image (dust3r's ``PatchEmbedDust3R``, croco's ``RoPE2D``, ``Block`` and
``DecoderBlock``, ``SPIDER_two._encode_image`` / ``_decoder`` in ``spider/model.py``). Parameter names
mirror the PyTorch ones so the checkpoint table stays a list of renames (``spider_jax/convert/mapping.py``).
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.models.layers import Conv2d, apply_rope, attention, gelu, linear, make_stack, rope_tables, scan_stack


def _ln(dim: int, rngs: nnx.Rngs) -> nnx.LayerNorm:
    return nnx.LayerNorm(dim, epsilon=1e-6, rngs=rngs)


class Mlp(nnx.Module):
    def __init__(self, dim: int, hidden: int, *, rngs: nnx.Rngs):
        self.fc1 = linear(dim, hidden, rngs=rngs)
        self.fc2 = linear(hidden, dim, rngs=rngs)

    def __call__(self, x):
        return self.fc2(gelu(self.fc1(x)))


class SelfAttention(nnx.Module):
    def __init__(self, dim: int, heads: int, *, rngs: nnx.Rngs):
        self.heads = heads
        self.qkv = linear(dim, 3 * dim, rngs=rngs)
        self.proj = linear(dim, dim, rngs=rngs)

    def __call__(self, x, rope):
        b, n, c = x.shape
        q, k, v = jnp.split(self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads), 3, axis=2)
        q, k, v = q[:, :, 0], k[:, :, 0], v[:, :, 0]
        return self.proj(attention(apply_rope(q, rope), apply_rope(k, rope), v))


class CrossAttention(nnx.Module):
    def __init__(self, dim: int, heads: int, *, rngs: nnx.Rngs):
        self.heads = heads
        self.projq = linear(dim, dim, rngs=rngs)
        self.projk = linear(dim, dim, rngs=rngs)
        self.projv = linear(dim, dim, rngs=rngs)
        self.proj = linear(dim, dim, rngs=rngs)

    def __call__(self, x, mem, rope_x, rope_mem):
        b, n, c = x.shape
        m = mem.shape[1]
        q = self.projq(x).reshape(b, n, self.heads, c // self.heads)
        k = self.projk(mem).reshape(b, m, self.heads, c // self.heads)
        v = self.projv(mem).reshape(b, m, self.heads, c // self.heads)
        return self.proj(attention(apply_rope(q, rope_x), apply_rope(k, rope_mem), v))


class EncoderBlock(nnx.Module):
    """Pre-norm ViT block: ``x += Attn(LN(x))``, ``x += MLP(LN(x))``."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, *, rngs: nnx.Rngs):
        self.norm1 = _ln(dim, rngs)
        self.attn = SelfAttention(dim, heads, rngs=rngs)
        self.norm2 = _ln(dim, rngs)
        self.mlp = Mlp(dim, dim * mlp_ratio, rngs=rngs)

    def __call__(self, x, rope):
        x = x + self.attn(self.norm1(x), rope)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nnx.Module):
    """CroCo decoder block (``norm_mem=True``): self-attn, cross-attn to the normalised memory, MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, *, rngs: nnx.Rngs):
        self.norm1 = _ln(dim, rngs)
        self.attn = SelfAttention(dim, heads, rngs=rngs)
        self.cross_attn = CrossAttention(dim, heads, rngs=rngs)
        self.norm2 = _ln(dim, rngs)
        self.norm3 = _ln(dim, rngs)
        self.mlp = Mlp(dim, dim * mlp_ratio, rngs=rngs)
        self.norm_y = _ln(dim, rngs)

    def __call__(self, x, mem, rope_x, rope_mem):
        x = x + self.attn(self.norm1(x), rope_x)
        y = self.norm_y(mem)
        x = x + self.cross_attn(self.norm2(x), y, rope_x, rope_mem)
        return x + self.mlp(self.norm3(x))


def features16(enc, dec, grid):
    """The heads' scale-16 features: ``concat(encoder, decoder)`` tokens ``[B, N, enc + dec]`` as a map
    ``[B, h, w, enc + dec]`` of the ``grid = (h, w)`` token grid."""
    return jnp.concatenate([enc, dec], -1).reshape(enc.shape[0], *grid, -1)


# The backbone's trainable parts (``TrainConfig.train_backbone``): part -> its submodules.
BACKBONE_PARTS = {
    "encoder": ("patch_embed", "enc_blocks", "enc_norm"),
    "decoder": ("decoder_embed", "dec_blocks", "dec_blocks2", "dec_norm"),
}


class Backbone(nnx.Module):
    """CroCo/MASt3R ViT: ``encode`` one image batch, ``decode`` a pair of token batches. ``remat``
    recomputes each scanned encoder / decoder block in the backward pass (:mod:`spider_jax.models.policy`)."""

    def __init__(self, cfg: SpiderConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        p = cfg.patch_size
        self.patch_embed = Conv2d(3, cfg.enc_dim, p, stride=p, rngs=rngs)
        self.enc_blocks = make_stack(
            lambda r: EncoderBlock(cfg.enc_dim, cfg.enc_heads, cfg.mlp_ratio, rngs=r), cfg.enc_depth, rngs
        )
        self.enc_norm = _ln(cfg.enc_dim, rngs)
        self.decoder_embed = linear(cfg.enc_dim, cfg.dec_dim, rngs=rngs)

        def dec_block(r):
            return DecoderBlock(cfg.dec_dim, cfg.dec_heads, cfg.mlp_ratio, rngs=r)

        self.dec_blocks = make_stack(dec_block, cfg.dec_depth, rngs)
        self.dec_blocks2 = make_stack(dec_block, cfg.dec_depth, rngs)
        self.dec_norm = _ln(cfg.dec_dim, rngs)
        self.remat = False

    def _rope(self, grid_hw, dim: int, heads: int):
        return rope_tables(*grid_hw, dim // heads, self.cfg.rope_base)

    def encode(self, img, *, collect: bool = False):
        """``img [B, H, W, 3]`` → ``enc_norm`` tokens ``[B, N, enc_dim]`` (+ per-block outputs)."""
        x = self.patch_embed(img)
        b, gh, gw, c = x.shape
        tokens = x.reshape(b, gh * gw, c)
        rope = self._rope((gh, gw), c, self.cfg.enc_heads)
        out, per_block = scan_stack(self.enc_blocks, lambda blk, t: blk(t, rope), tokens, collect=collect,
                                     remat=self.remat)  # fmt: skip
        return {"patch_tokens": tokens, "out": self.enc_norm(out), "blocks": per_block}

    def decode(self, enc0, enc1, grid0, grid1, *, collect: bool = False):
        """Run both decoders for the ordered pair (view 0, view 1).

        View 0 goes through ``dec_blocks`` and view 1 through ``dec_blocks2``; each layer reads both
        previous outputs. ``grid{k}`` is the ``(h, w)`` token grid of view ``k``. Returns the
        ``dec_norm``-ed last outputs ``[B, N_k, dec_dim]`` (and the per-block ones when ``collect``).
        """
        dim, heads = self.cfg.dec_dim, self.cfg.dec_heads
        rope0, rope1 = self._rope(grid0, dim, heads), self._rope(grid1, dim, heads)
        f0, f1 = self.decoder_embed(enc0), self.decoder_embed(enc1)
        pair = nnx.List([self.dec_blocks, self.dec_blocks2])  # both stacks share the depth axis

        def step(blocks, carry):
            x0, x1 = carry
            return blocks[0](x0, x1, rope0, rope1), blocks[1](x1, x0, rope1, rope0)

        (d0, d1), per_block = scan_stack(pair, step, (f0, f1), collect=collect, remat=self.remat)
        return {"embed": (f0, f1), "out": (self.dec_norm(d0), self.dec_norm(d1)), "blocks": per_block}
