"""Training configuration: frozen dataclasses, built by ``get_config()`` of a ``spider_jax.configs`` module
(``spider_jax.configs.load(name)``; train/ never imports configs).

Command-line overrides are ``key=value`` strings with dotted paths into the nested dataclasses (tuple
elements by index): ``steps=200``, ``optim.lr=3e-4``, ``data.batch_size=4``, ``data.sources.0.root=/data``.
Values are Python literals (``ast.literal_eval``), anything else is taken as a string.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import json
from typing import Any

from spider_jax.config import SpiderConfig
from spider_jax.data.pipeline import DataConfig, SourceConfig
from spider_jax.models import policy
from spider_jax.models.backbone import BACKBONE_PARTS
from spider_jax.models.spider import HEADS
from spider_jax.train.losses import ROMA_CONFIG, WarpLossConfig


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up then cosine decay to ``min_lr_ratio * lr`` (the paper's recipe, as croco's
    ``adjust_learning_rate``).

    Betas and weight decay are dust3r/croco's (``(0.9, 0.95)``, 0.05, none on biases and norms);
    ``fine_lr_mult`` scales the learning rate of a trained VGG trunk (RoMa: head lr / 20);
    ``encoder_lr_mult`` / ``decoder_lr_mult`` those of a trained backbone's encoder / decoders
    (``TrainConfig.train_backbone``), and ``layer_decay`` (1 = off) scales the encoder's ViT block ``i`` of
    ``L`` by a further ``layer_decay ** (L - i)`` (``patch_embed``: ``** (L + 1)``; :mod:`spider_jax.train.optim`).
    """

    lr: float = 1e-4
    warmup_steps: int = 1000
    min_lr_ratio: float = 0.01
    weight_decay: float = 0.05
    b1: float = 0.9
    b2: float = 0.95
    clip_norm: float = 1.0
    fine_lr_mult: float = 0.05
    encoder_lr_mult: float = 0.1
    decoder_lr_mult: float = 0.1
    layer_decay: float = 1.0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. ``head``: ``'warp'`` (warp head on ``cnn1``) or ``'desc'`` (the descriptor heads
    ``head1``/``head2`` on ``cnn2``; a ``config.json`` written when it was called ``'feature'`` reads as
    ``'desc'``). ``init``: a converted checkpoint (``spider_jax.checkpoint.load``) for the frozen backbone,
    ``init_vgg`` one for the VGG trunks ('' = random init). ``train_backbone``: the backbone parts that train
    too (:data:`~spider_jax.models.backbone.BACKBONE_PARTS`: ``'encoder'``, ``'decoder'``; ``()`` = the frozen
    backbone), each at its ``optim`` learning-rate multiplier. ``precision``: ``'float32'``, ``'official'``
    (heads in bfloat16) or ``'bfloat16'`` (every matmul and convolution), and ``remat``: ``'none'``,
    ``'heads'`` or ``'full'`` (:mod:`spider_jax.models.policy`). ``grad_accum``: run each batch
    of ``data.batch_size`` pairs as that many micro-batches, one optimizer update per batch (the batch must
    split into micro-batches that are a multiple of the devices). ``eval_bn_mode``: BatchNorm mode
    of periodic evaluation (``'official'`` = released inference), ``eval_size`` its image size ``(h, w)``.
    ``warp_loss``: the warp head's ``RobustLosses`` settings (default RoMa's training config,
    :data:`spider_jax.train.losses.ROMA_CONFIG`)."""

    head: str
    model: SpiderConfig
    data: DataConfig
    eval_source: SourceConfig
    optim: OptimConfig = OptimConfig()
    warp_loss: WarpLossConfig = ROMA_CONFIG
    steps: int = 1000
    train_fine_encoder: bool = True
    train_backbone: tuple[str, ...] = ()
    init: str = ""
    init_vgg: str = ""
    precision: str = "float32"
    remat: str = "none"
    grad_accum: int = 1
    seed: int = 0
    log_every: int = 50
    ckpt_every: int = 1000
    keep_ckpts: int = 3
    eval_every: int = 1000
    eval_pairs: int = 16
    eval_size: tuple[int, int] = (384, 512)
    eval_batch: int = 4
    eval_bn_mode: str = "official"

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        policy.validate(self.precision, self.remat)
        unknown = set(self.train_backbone) - set(BACKBONE_PARTS)
        if unknown or len(set(self.train_backbone)) != len(self.train_backbone):
            parts = tuple(BACKBONE_PARTS)
            raise ValueError(f"train_backbone={self.train_backbone!r}: name each of {parts} at most once")
        if self.grad_accum < 1 or self.data.batch_size % self.grad_accum:
            raise ValueError(
                f"grad_accum={self.grad_accum} must be >= 1 and divide data.batch_size={self.data.batch_size}"
            )
        if self.head == "desc" and self.data.n_corres <= 0:
            raise ValueError("the desc head needs data.n_corres > 0 correspondences per pair")


SIZE_ORDER = "hw"
"""The order of every image size in a config (``data.resolutions``, ``eval_size``, ``render_hw``): ``(h, w)``.
:func:`to_json` writes it as ``size_order``; a ``config.json`` without that key was written when
``data.resolutions`` and ``eval_size`` were ``(w, h)``, and :func:`from_json` swaps them."""


def to_json(cfg: TrainConfig) -> str:
    return json.dumps({**dataclasses.asdict(cfg), "size_order": SIZE_ORDER}, indent=1, sort_keys=True)


def from_json(text: str) -> TrainConfig:
    """Inverse of :func:`to_json` (a workdir's ``config.json``): JSON lists become tuples again, and the
    ``(w, h)`` sizes of a file written before :data:`SIZE_ORDER` become ``(h, w)``."""

    def tup(v):
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    def build(cls, values: dict):
        return cls(**{k: tup(v) for k, v in values.items()})

    d = json.loads(text)
    if d.get("head") == "feature":  # workdirs written before the descriptor head was called 'desc' everywhere
        d["head"] = "desc"
    if "compute_dtype" in d:  # workdirs written before the precision policies: backbone dtype only
        d.setdefault("precision", d.pop("compute_dtype"))
    size_order = d.pop("size_order", "wh")
    if size_order not in ("wh", SIZE_ORDER):
        raise ValueError(f"unknown size_order {size_order!r} in config.json (expected {SIZE_ORDER!r})")
    if size_order == "wh":  # written when resolutions and eval_size were (w, h); render_hw always was (h, w)
        d = {**d, "data": {**d["data"], "resolutions": [r[::-1] for r in d["data"]["resolutions"]]}}
        if "eval_size" in d:
            d["eval_size"] = d["eval_size"][::-1]
    data = {**d["data"], "sources": tuple(build(SourceConfig, s) for s in d["data"]["sources"])}
    return build(
        TrainConfig,
        {
            **d,
            "model": SpiderConfig.from_json(json.dumps(d["model"])),
            "data": build(DataConfig, data),
            "eval_source": build(SourceConfig, d["eval_source"]),
            "optim": build(OptimConfig, d["optim"]),
            # workdirs written before the loss settings were part of the config used the defaults
            "warp_loss": build(WarpLossConfig, d["warp_loss"]) if "warp_loss" in d else ROMA_CONFIG,
        },
    )


def _parse(text: str, current: Any):
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    if isinstance(current, bool) and not isinstance(value, bool):
        raise ValueError(f"expected True or False, got {text!r}")
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if isinstance(current, tuple) and isinstance(value, list | tuple):
        value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
    if current is not None and not isinstance(value, type(current)):
        raise ValueError(f"expected a {type(current).__name__}, got {text!r}")
    return value


def _unknown_key(obj, head: str, where: str) -> ValueError:
    """An override's key that ``obj`` (at ``where``) lacks: the closest valid key and all of them."""
    names = [f.name for f in dataclasses.fields(obj)]
    close = difflib.get_close_matches(head, names, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ";"
    return ValueError(f"unknown key {head!r} in {where or 'the config'}{hint} valid: {', '.join(names)}")


def _replace(obj, path: list[str], text: str, where: str = ""):
    head, rest = path[0], path[1:]
    here = f"{where}.{head}" if where else head
    if isinstance(obj, tuple):
        if not (head.isdigit() and int(head) < len(obj)):
            valid = f"index 0..{len(obj) - 1}" if obj else "nothing to index"
            raise ValueError(f"{where} has {len(obj)} entries: {valid}, not {head!r}")
        i = int(head)
        return obj[:i] + (_replace(obj[i], rest, text, here) if rest else _parse(text, obj[i]),) + obj[i + 1 :]
    if not dataclasses.is_dataclass(obj):
        raise ValueError(f"{where} is a {type(obj).__name__}, it has no key {head!r}")
    if head not in {f.name for f in dataclasses.fields(obj)}:
        raise _unknown_key(obj, head, where)
    current = getattr(obj, head)
    return dataclasses.replace(obj, **{head: _replace(current, rest, text, here) if rest else _parse(text, current)})


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    """``cfg`` with every ``key=value`` of ``overrides`` applied (module docstring)."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"override {item!r} is not key=value")
        try:
            cfg = _replace(cfg, key.split("."), text)
        except (KeyError, IndexError, ValueError) as err:
            raise ValueError(f"cannot apply override {item!r}: {err}") from None
    return cfg
