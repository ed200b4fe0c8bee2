"""The one table from PyTorch SPIDER state_dict keys to spider_jax parameters.

Each rule maps a PyTorch *module path* (the key without its last component) to a Flax module path;
``(?P<i>\\d+)`` marks a block index that becomes the leading axis of a stacked (``lax.scan``-ed)
parameter. The leaf is renamed and transposed by :func:`convert_leaf`:

=================  ==============================  ==========================================
PyTorch leaf        Flax leaf                       layout change
=================  ==============================  ==========================================
``weight`` (4-D)    ``kernel``                      conv ``(O, I/g, kh, kw)`` → ``(kh, kw, I/g, O)``
``weight`` (2-D)    ``kernel``                      linear ``(out, in)`` → ``(in, out)``
``weight`` (1-D)    ``scale``                       LayerNorm / BatchNorm affine weight
``bias``            ``bias``                        —
``running_mean``    ``mean``                        BatchNorm statistics (``BatchStat``)
``running_var``     ``var``
=================  ==============================  ==========================================

Keys in :data:`IGNORED` are dropped on purpose (and reported as such); any other key without a rule is
an error. The same table serves the fixture weight rule (``spider_jax/convert/rule.py``) and the
checkpoint converter, so it is exercised by every parity test.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

_BB = "backbone"
_WH = r"downstream_headwarp\.decoder\."
_ENC_SUB = r"(?P<sub>norm1|norm2|attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)"
_DEC_SUB = (
    r"(?P<sub>norm1|norm2|norm3|norm_y|attn\.qkv|attn\.proj|cross_attn\.projq|cross_attn\.projk|"
    r"cross_attn\.projv|cross_attn\.proj|mlp\.fc1|mlp\.fc2)"
)
_FUSE = {"fuse16_8": 0, "fuse8_4": 1, "fuse4_2": 2, "fuse2_1": 3}
_GATE = {"0": "gate_conv1", "1": "gate_bn", "3": "gate_conv2"}
_REF = {"0": "dw", "1": "bn", "3": "pw"}
_MATCH = {"norm1": "norm1", "attn.qkv": "qkv", "attn.proj": "proj", "norm2": "norm2",
          "mlp.fc1": "fc1", "mlp.fc2": "fc2"}  # fmt: skip


def _vgg_path(m: re.Match) -> str:
    from spider_jax.models.vgg import torch_layer_indices

    idx = torch_layer_indices()
    j = int(m["j"])
    if j in idx:
        return f"cnn{m['k']}.convs.{idx.index(j)}"
    if j - 1 in idx:
        return f"cnn{m['k']}.bns.{idx.index(j - 1)}"
    raise KeyError(f"cnn{m['k']}.layers.{j} is neither a conv nor a BatchNorm of VGG19-BN features[:40]")


# (PyTorch module-path regex, Flax module path: a format string over the groups, or a callable)
RULES: list[tuple[str, object]] = [
    (r"patch_embed\.proj", f"{_BB}.patch_embed"),
    (rf"enc_blocks\.(?P<i>\d+)\.{_ENC_SUB}", f"{_BB}.enc_blocks.{{sub}}"),
    (r"enc_norm", f"{_BB}.enc_norm"),
    (r"decoder_embed", f"{_BB}.decoder_embed"),
    (rf"(?P<d>dec_blocks2?)\.(?P<i>\d+)\.{_DEC_SUB}", f"{_BB}.{{d}}.{{sub}}"),
    (r"dec_norm", f"{_BB}.dec_norm"),
    (r"cnn(?P<k>[12])\.layers\.(?P<j>\d+)", _vgg_path),
    (rf"{_WH}proj\.(?P<s>\d+)\.0", "warp_head.proj.s{s}.conv"),
    (rf"{_WH}proj\.(?P<s>\d+)\.1", "warp_head.proj.s{s}.bn"),
    (rf"{_WH}gps\.16\.pos_conv", "warp_head.gp.pos_conv"),
    (
        rf"{_WH}embedding_decoder\.blocks\.(?P<i>\d+)\.(?P<sub>norm1|attn\.qkv|attn\.proj|norm2|mlp\.fc1|mlp\.fc2)",
        lambda m: f"warp_head.embedding_decoder.blocks.{_MATCH[m['sub']]}",
    ),
    (rf"{_WH}embedding_decoder\.to_out", "warp_head.embedding_decoder.to_out"),
    (
        rf"{_WH}conv_refiner\.(?P<s>\d+)\.block1\.(?P<l>[013])",
        lambda m: f"warp_head.refiners.s{m['s']}.block1.{_REF[m['l']]}",
    ),
    (
        rf"{_WH}conv_refiner\.(?P<s>\d+)\.hidden_blocks\.(?P<b>\d+)\.(?P<l>[013])",
        lambda m: f"warp_head.refiners.s{m['s']}.hidden_blocks.{m['b']}.{_REF[m['l']]}",
    ),
    (rf"{_WH}conv_refiner\.(?P<s>\d+)\.(?P<sub>out_conv|disp_emb)", "warp_head.refiners.s{s}.{sub}"),
    (
        r"downstream_head(?P<h>[12])\.proj_blocks\.(?P<b>\d+)\.(?P<sub>conv1|bn1|conv2|bn2|short)",
        "head{h}.proj_blocks.{b}.{sub}",
    ),
    (r"downstream_head(?P<h>[12])\.to_hidden\.(?P<b>\d+)", "head{h}.to_hidden.{b}"),
    (
        r"downstream_head(?P<h>[12])\.(?P<f>fuse16_8|fuse8_4|fuse4_2|fuse2_1)\.gate\.(?P<l>[013])",
        lambda m: f"head{m['h']}.fuse.{_FUSE[m['f']]}.{_GATE[m['l']]}",
    ),
    (
        r"downstream_head(?P<h>[12])\.(?P<f>fuse16_8|fuse8_4|fuse4_2|fuse2_1)\.refine",
        lambda m: f"head{m['h']}.fuse.{_FUSE[m['f']]}.refine",
    ),
    (
        r"downstream_head(?P<h>[12])\.head_(?P<n>desc|conf)\.(?P<l>[02])",
        lambda m: f"head{m['h']}.head_{m['n']}{1 if m['l'] == '0' else 2}",
    ),
]
_COMPILED = [(re.compile(rx + "$"), target) for rx, target in RULES]

# Keys that exist in official checkpoints but have no counterpart, each with the reason.
IGNORED: list[tuple[str, str]] = [
    (r"mask_token", "CroCo pre-training mask token, unused by SPIDER"),
    (r".*\.num_batches_tracked", "BatchNorm step counter (only used when momentum=None)"),
    (r"downstream_head[12]\.(dpt|head_local_features)\..*", "MASt3R's DPT / local-feature heads"),
    (r"downstream_head[12]\.(?!proj_blocks|to_hidden|fuse|head_desc|head_conf).*", "MASt3R head keys"),
]
_IGNORED = [(re.compile(rx + "$"), why) for rx, why in IGNORED]

_LEAVES = {"bias": "bias", "running_mean": "mean", "running_var": "var"}


@dataclasses.dataclass(frozen=True)
class Target:
    path: tuple  # Flax pure-dict path (str / int components)
    index: int | None  # block index of a stacked parameter, else None


def ignored_reason(key: str) -> str | None:
    """Why ``key`` is deliberately dropped, or ``None`` when it must be mapped."""
    for rx, why in _IGNORED:
        if rx.match(key):
            return why
    return None


def map_key(key: str, ndim: int) -> Target:
    """The Flax target of PyTorch ``key`` (a tensor of ``ndim`` dims). Raises ``KeyError`` if unmapped."""
    module, _, leaf = key.rpartition(".")
    if leaf == "weight":
        flax_leaf = "scale" if ndim == 1 else "kernel"
    elif leaf in _LEAVES:
        flax_leaf = _LEAVES[leaf]
    else:
        raise KeyError(f"checkpoint key {key!r}: unknown parameter kind {leaf!r}")
    for rx, target in _COMPILED:
        m = rx.match(module)
        if m:
            path = target(m) if callable(target) else target.format(**m.groupdict())
            parts = tuple(int(p) if p.isdigit() else p for p in path.split("."))
            index = int(m["i"]) if "i" in m.groupdict() else None
            return Target(parts + (flax_leaf,), index)
    raise KeyError(f"checkpoint key {key!r} has no rule in spider_jax/convert/mapping.py")


def convert_leaf(array: np.ndarray) -> np.ndarray:
    """PyTorch layout → Flax layout (see the module table); 0-d/1-d arrays pass through."""
    if array.ndim == 4:
        return np.transpose(array, (2, 3, 1, 0))
    if array.ndim == 2:
        return array.T
    return array
