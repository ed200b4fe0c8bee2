"""The one table between PyTorch SPIDER state_dict keys and spider_jax parameters, in both directions.

Each :class:`Rule` pairs a PyTorch *module path* template (the key without its last component) with
a Flax module path template. ``{name}`` placeholders match digits unless the rule lists the values a
placeholder may take (a tuple, or a dict PyTorch value → Flax value for renamed components);
``{i}`` is a block index that becomes the leading axis of a stacked (``lax.scan``-ed) parameter, so
it appears in the PyTorch template only. Because the templates are declarative, the table runs both
ways: :func:`map_key` (PyTorch → Flax, used to load) and :func:`torch_key` (Flax → PyTorch, used to
name the checkpoint key a missing parameter should have come from).

The leaf is renamed and transposed by :func:`convert_leaf` / :func:`flax_shape`:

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

Keys in :data:`IGNORED` are dropped on purpose for every checkpoint, keys in :data:`IGNORED_BY_KIND`
only for that kind of source checkpoint (each with its reason); any other key without a rule is an
error. The same table serves the fixture weight rule (``spider_jax/convert/rule.py``) and the
checkpoint converter, so it is exercised by every parity test.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections.abc import Mapping

import numpy as np

_WH = "downstream_headwarp.decoder."
_ENC_SUB = ("norm1", "norm2", "attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
_DEC_SUB = (*_ENC_SUB, "norm3", "norm_y", "cross_attn.projq", "cross_attn.projk", "cross_attn.projv",
            "cross_attn.proj")  # fmt: skip
_MATCH = {"norm1": "norm1", "attn.qkv": "qkv", "attn.proj": "proj", "norm2": "norm2",
          "mlp.fc1": "fc1", "mlp.fc2": "fc2"}  # fmt: skip
_REF = {"0": "dw", "1": "bn", "3": "pw"}
_FUSE = {"fuse16_8": "0", "fuse8_4": "1", "fuse4_2": "2", "fuse2_1": "3"}
_GATE = {"0": "gate_conv1", "1": "gate_bn", "3": "gate_conv2"}
_HEAD = ("1", "2")


@dataclasses.dataclass(frozen=True)
class Rule:
    """``torch`` module-path template ↔ ``flax`` module-path template (see the module docstring)."""

    torch: str
    flax: str
    values: Mapping[str, tuple | dict] = dataclasses.field(default_factory=dict)


def _vgg_rules() -> list[Rule]:
    """``cnn{k}.layers.{j}``: conv ``j`` of ``features[:40]`` is ``convs.n``, its BatchNorm (``j + 1``) ``bns.n``."""
    from spider_jax.models.vgg import torch_layer_indices  # the layer layout is the model's own

    idx = torch_layer_indices()
    return [
        Rule("cnn{k}.layers.{j}", "cnn{k}.convs.{j}", {"k": _HEAD, "j": {str(j): str(n) for n, j in enumerate(idx)}}),
        Rule("cnn{k}.layers.{j}", "cnn{k}.bns.{j}", {"k": _HEAD, "j": {str(j + 1): str(n) for n, j in enumerate(idx)}}),
    ]


def rules() -> list[Rule]:
    """The mapping table, PyTorch module path → Flax module path."""
    return [
        Rule("patch_embed.proj", "backbone.patch_embed"),
        Rule("enc_blocks.{i}.{sub}", "backbone.enc_blocks.{sub}", {"sub": _ENC_SUB}),
        Rule("enc_norm", "backbone.enc_norm"),
        Rule("decoder_embed", "backbone.decoder_embed"),
        Rule("{d}.{i}.{sub}", "backbone.{d}.{sub}", {"d": ("dec_blocks", "dec_blocks2"), "sub": _DEC_SUB}),
        Rule("dec_norm", "backbone.dec_norm"),
        *_vgg_rules(),
        Rule(_WH + "proj.{s}.{l}", "warp_head.proj.s{s}.{l}", {"l": {"0": "conv", "1": "bn"}}),
        Rule(_WH + "gps.16.pos_conv", "warp_head.gp.pos_conv"),
        Rule(_WH + "embedding_decoder.blocks.{i}.{sub}", "warp_head.embedding_decoder.blocks.{sub}", {"sub": _MATCH}),
        Rule(_WH + "embedding_decoder.to_out", "warp_head.embedding_decoder.to_out"),
        Rule(_WH + "conv_refiner.{s}.block1.{l}", "warp_head.refiners.s{s}.block1.{l}", {"l": _REF}),
        Rule(
            _WH + "conv_refiner.{s}.hidden_blocks.{b}.{l}", "warp_head.refiners.s{s}.hidden_blocks.{b}.{l}", {"l": _REF}
        ),
        Rule(_WH + "conv_refiner.{s}.{sub}", "warp_head.refiners.s{s}.{sub}", {"sub": ("out_conv", "disp_emb")}),
        Rule(
            "downstream_head{h}.proj_blocks.{b}.{sub}",
            "head{h}.proj_blocks.{b}.{sub}",
            {"h": _HEAD, "sub": ("conv1", "bn1", "conv2", "bn2", "short")},
        ),
        Rule("downstream_head{h}.to_hidden.{b}", "head{h}.to_hidden.{b}", {"h": _HEAD}),
        Rule("downstream_head{h}.{f}.gate.{l}", "head{h}.fuse.{f}.{l}", {"h": _HEAD, "f": _FUSE, "l": _GATE}),
        Rule("downstream_head{h}.{f}.refine", "head{h}.fuse.{f}.refine", {"h": _HEAD, "f": _FUSE}),
        Rule(
            "downstream_head{h}.head_{n}.{l}",
            "head{h}.head_{n}{l}",
            {"h": _HEAD, "n": ("desc", "conf"), "l": {"0": "1", "2": "2"}},
        ),
    ]


# Keys that exist in official checkpoints but have no counterpart, each with the reason.
IGNORED: list[tuple[str, str]] = [
    (r"mask_token", "CroCo pre-training mask token, unused by SPIDER"),
    (r".*\.num_batches_tracked", "BatchNorm step counter (only used when momentum=None)"),
]
# Per source kind (see spider_jax.convert.convert); VGG patterns apply to the torchvision key names.
IGNORED_BY_KIND: dict[str, list[tuple[str, str]]] = {
    "mast3r": [
        (r"downstream_head[12]\.dpt\..*", "MASt3R's DPT 3-D point head, not part of SPIDER"),
        (r"downstream_head[12]\.head_local_features\..*", "MASt3R's local-feature MLP head, not part of SPIDER"),
    ],
    "vgg19_bn": [
        (r"(features\.)?(39|[4-9]\d)\..*", "VGG19-BN features[39:] (last pool and block 5), which SPIDER cuts off"),
        (r"classifier\..*", "the ImageNet classifier, unused by SPIDER"),
    ],
}

_LEAVES = {"bias": "bias", "running_mean": "mean", "running_var": "var"}
_TORCH_LEAVES = {"kernel": "weight", "scale": "weight", "bias": "bias", "mean": "running_mean", "var": "running_var"}


@dataclasses.dataclass(frozen=True)
class Target:
    path: tuple  # Flax pure-dict path (str / int components)
    index: int | None  # block index of a stacked parameter, else None


def _pattern(template: str, values: Mapping[str, tuple | dict], side: int) -> re.Pattern:
    """Regex for one side (0 PyTorch, 1 Flax) of a template; placeholders become named groups."""

    def group(m: re.Match) -> str:
        name = m[1]
        allowed = values.get(name)
        if allowed is None:
            return rf"(?P<{name}>\d+)"
        choices = [pair[side] for pair in allowed.items()] if isinstance(allowed, dict) else list(allowed)
        return f"(?P<{name}>{'|'.join(map(re.escape, sorted(choices, key=len, reverse=True)))})"

    parts = re.split(r"(\{\w+\})", template)
    return re.compile("".join(group(re.match(r"\{(\w+)\}", p)) if p.startswith("{") else re.escape(p) for p in parts)
                      + "$")  # fmt: skip


def _translate(groups: dict, values: Mapping[str, tuple | dict], forward: bool) -> dict:
    """Placeholder values of one side expressed for the other side."""
    out = {}
    for name, v in groups.items():
        table = values.get(name)
        if isinstance(table, dict):
            v = table[v] if forward else {f: t for t, f in table.items()}[v]
        out[name] = v
    return out


@functools.cache
def _compiled() -> list[tuple[Rule, re.Pattern, re.Pattern]]:
    return [(r, _pattern(r.torch, r.values, 0), _pattern(r.flax, r.values, 1)) for r in rules()]


def _split_path(path: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in path.split("."))


def ignored_reason(key: str, kind: str | None = None) -> str | None:
    """Why ``key`` is deliberately dropped (for a ``kind`` of source checkpoint), or ``None``."""
    for rx, why in IGNORED + IGNORED_BY_KIND.get(kind, []):
        if re.fullmatch(rx, key):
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
    for rule, torch_rx, _ in _compiled():
        m = torch_rx.match(module)
        if m:
            groups = m.groupdict()
            index = groups.pop("i", None)
            path = rule.flax.format(**_translate(groups, rule.values, forward=True))
            return Target(_split_path(path) + (flax_leaf,), None if index is None else int(index))
    raise KeyError(f"checkpoint key {key!r} has no rule in spider_jax/convert/mapping.py")


def _reverse(path: tuple) -> tuple[Rule, dict]:
    """The rule that produces Flax ``path`` and its placeholder values on the PyTorch side."""
    module, leaf = ".".join(map(str, path[:-1])), path[-1]
    for rule, _, flax_rx in _compiled():
        m = flax_rx.match(module)
        if m and leaf in _TORCH_LEAVES:
            return rule, _translate(m.groupdict(), rule.values, forward=False)
    raise KeyError(f"no rule in spider_jax/convert/mapping.py produces {'/'.join(map(str, path))}")


def torch_key(path: tuple, index: int | None = None) -> str:
    """The PyTorch key that :func:`map_key` sends to Flax ``path`` (block ``index`` of a stacked one)."""
    rule, groups = _reverse(path)
    if ("{i}" in rule.torch) != (index is not None):
        raise KeyError(f"{'/'.join(map(str, path))} is {'' if index is None else 'not '}a stacked parameter")
    return rule.torch.format(i=index, **groups) + "." + _TORCH_LEAVES[path[-1]]


def flax_shape(shape: tuple) -> tuple:
    """The Flax shape of a PyTorch tensor of ``shape`` (the layout change of :func:`convert_leaf`)."""
    shape = tuple(shape)
    if len(shape) == 4:
        return (shape[2], shape[3], shape[1], shape[0])
    return shape[::-1] if len(shape) == 2 else shape


def torch_shape(shape: tuple) -> tuple:
    """Inverse of :func:`flax_shape`."""
    shape = tuple(shape)
    if len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])
    return shape[::-1] if len(shape) == 2 else shape


def convert_leaf(array: np.ndarray) -> np.ndarray:
    """PyTorch layout → Flax layout (see the module table); 0-d/1-d arrays pass through. A view, no copy."""
    if array.ndim == 4:
        return np.transpose(array, (2, 3, 1, 0))
    if array.ndim == 2:
        return array.T
    return array
