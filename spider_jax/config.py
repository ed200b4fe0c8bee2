"""Architecture configuration of SPIDER, derivable from a checkpoint's tensor shapes.

The released model (``SPIDER_two`` on a MASt3R ViT-Large / ViT-Base backbone) is ``SpiderConfig()``.
Every width is a field so that reduced models (the ``micro`` and ``tiny`` parity fixtures, the CPU
training configs) are the same code. ``config_from_shapes`` derives a config from a PyTorch
state_dict's key → shape table, so a checkpoint defines its own architecture.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path

SCALES = (16, 8, 4, 2, 1)  # warp-head scales, coarse to fine


@dataclasses.dataclass(frozen=True)
class SpiderConfig:
    # CroCo / MASt3R backbone
    patch_size: int = 16
    enc_dim: int = 1024
    enc_depth: int = 24
    enc_heads: int = 16
    dec_dim: int = 768
    dec_depth: int = 12
    dec_heads: int = 12
    mlp_ratio: int = 4
    rope_base: float = 100.0
    # VGG19-BN fine encoders: widths of the blocks tapped at scales 1, 2, 4, 8
    vgg_widths: tuple[int, ...] = (64, 128, 256, 512)
    # warp head (RoMa-style); per-scale tuples are ordered like SCALES = (16, 8, 4, 2, 1)
    gp_dim: int = 512
    tf_depth: int = 5
    tf_heads: int = 8
    cls_res: int = 64
    proj_dims: tuple[int, ...] = (512, 512, 256, 64, 9)
    disp_dims: tuple[int, ...] = (128, 64, 32, 16, 6)
    corr_radius: tuple[int, ...] = (7, 3, 2, 0, 0)
    hidden_blocks: int = 8
    refiner_kernel: int = 5
    # descriptor heads (MultiscaleFeatureRefiner); per-scale tuples ordered (16, 8, 4, 2, 1)
    msfr_proj_dims: tuple[int, ...] = (256, 128, 128, 64, 64)
    msfr_hidden: int = 128
    desc_dim: int = 24

    @property
    def feat16_dim(self) -> int:
        return self.enc_dim + self.dec_dim

    def pyramid_dims(self) -> dict[int, int]:
        """Channels of each fine-pyramid level, ``{1: 64, 2: 128, 4: 256, 8: 512, 16: 1792}``."""
        dims = {1 << i: w for i, w in enumerate(self.vgg_widths)}
        dims[16] = self.feat16_dim
        return dims

    def refiner_dims(self, scale: int) -> int:
        """Input (= hidden) channels of the refiner at ``scale``: ``2 * proj + disp + (2r + 1)^2``."""
        i = SCALES.index(scale)
        r = self.corr_radius[i]
        return 2 * self.proj_dims[i] + self.disp_dims[i] + ((2 * r + 1) ** 2 if r else 0)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_json(cls, text: str) -> SpiderConfig:
        data = json.loads(text)
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - fields
        if unknown:
            raise ValueError(f"unknown SpiderConfig fields: {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


MICRO_MODEL = SpiderConfig(
    enc_dim=64, enc_depth=2, enc_heads=4, dec_dim=48, dec_depth=2, dec_heads=4,
    vgg_widths=(8, 16, 32, 64), gp_dim=32, tf_depth=2, cls_res=8,
    proj_dims=(32, 32, 16, 8, 3), disp_dims=(16, 8, 4, 2, 2), hidden_blocks=1,
    msfr_proj_dims=(32, 16, 16, 8, 8), msfr_hidden=16,
)  # fmt: skip
"""The widths of the ``micro`` parity fixture (``tests/data/micro.json``, 1.2 M parameters): CPU training,
random-weight smoke runs of the matchers and the benchmarks."""


def config_from_meta(meta: Mapping) -> SpiderConfig:
    """The :class:`SpiderConfig` of a JSON object: ``SpiderConfig.to_json``'s fields, or a fixture's
    ``{"config": <official constructor string>, "manifest": {key: [shape, ...]}}``."""
    if "manifest" in meta:
        return config_from_shapes({k: v[0] for k, v in meta["manifest"].items()}, meta.get("config"))
    return SpiderConfig.from_json(json.dumps(dict(meta)))


def load_model_config(path) -> SpiderConfig:
    """:func:`config_from_meta` of a JSON file (``--config`` of ``eval.py``, ``calibrate.py``, the demo)."""
    return config_from_meta(json.loads(Path(path).read_text()))


MODEL_NAMES = {"released": SpiderConfig(), "micro": MICRO_MODEL}
"""The architectures a name gives (:func:`config_from_name`): the released model and the micro fixture's."""
NAME_ALIASES = {"full": "released", "tiny": "micro"}
"""Other spellings :func:`config_from_name` accepts (``bench --model full``, ``--config tiny``)."""


def config_from_name(name) -> SpiderConfig:
    """The :class:`SpiderConfig` that ``name`` gives: one already; ``None`` or ``"released"`` (alias
    ``"full"``) the released architecture; ``"micro"`` (alias ``"tiny"``: the micro fixture's widths, not the
    tiny fixture's) :data:`MICRO_MODEL`; else a ``SpiderConfig``/fixture JSON path (:func:`load_model_config`).
    Raises ``ValueError`` listing the valid names when ``name`` is none of these."""
    if name is None or isinstance(name, SpiderConfig):
        return name or SpiderConfig()
    key = NAME_ALIASES.get(str(name), str(name))
    if key in MODEL_NAMES:
        return MODEL_NAMES[key]
    if Path(name).is_file():
        return load_model_config(name)
    aliases = ", ".join(f"{a} = {n}" for a, n in NAME_ALIASES.items())
    raise ValueError(
        f"unknown model {str(name)!r}: use one of {', '.join(MODEL_NAMES)} ({aliases}) "
        "or the path of a SpiderConfig/fixture JSON file"
    )


def _count(shapes: Mapping[str, Sequence[int]], pattern: str) -> int:
    rx = re.compile(pattern)
    return len({m.group(1) for k in shapes if (m := rx.match(k))})


def _shape(shapes: Mapping[str, Sequence[int]], key: str, what: str) -> tuple[int, ...]:
    if key not in shapes:
        raise KeyError(f"expected checkpoint key {key!r} is missing; is this a {what} checkpoint?")
    return tuple(shapes[key])


_CTOR_VALUES = {int: r"(\d+)", str: r"['\"]([^'\"]*)['\"]"}


def ctor_value(ctor: str | None, name: str, kind: type = int):
    """The value of the keyword ``name`` in an official constructor string (``args.model`` of a checkpoint,
    e.g. ``SPIDER_two(enc_num_heads=16, pos_embed='RoPE100', ...)``) as ``kind``: ``int`` (digits) or
    ``str`` (a quoted string); ``None`` when ``ctor`` is ``None`` or does not set it."""
    m = re.search(rf"\b{name}\s*=\s*{_CTOR_VALUES[kind]}", ctor or "")
    return kind(m[1]) if m else None


def rope_base(ctor: str | None, default: float) -> float:
    """The RoPE base of ``pos_embed='RoPE<base>'`` in ``ctor`` (``default`` when unset). ``ValueError`` for
    any other position encoding: spider_jax implements RoPE2D only."""
    pos_embed = ctor_value(ctor, "pos_embed", str)
    if pos_embed is None:
        return default
    rope = re.fullmatch(r"RoPE(\d+(?:\.\d+)?)", pos_embed)
    if rope is None:
        raise ValueError(
            f"pos_embed={pos_embed!r}: spider_jax implements only RoPE2D ('RoPE<base>') position encodings"
        )
    return float(rope[1])


def backbone_config(base: SpiderConfig, shapes: Mapping[str, Sequence[int]], ctor: str | None) -> SpiderConfig:
    """``base`` with the ViT backbone fields taken from a CroCo / MASt3R / SPIDER state_dict's ``key -> shape``
    table and its constructor string ``ctor``.

    Head counts are not visible in shapes: they come from ``enc_num_heads`` / ``dec_num_heads`` in ``ctor``
    when given, else from ``head_dim = 64`` (CroCo's); the RoPE base from ``pos_embed`` (:func:`rope_base`).
    Raises ``KeyError`` naming the first missing key, ``ValueError`` for a position encoding other than RoPE.
    """

    def shape(key: str) -> tuple[int, ...]:
        return _shape(shapes, key, "MASt3R / SPIDER")

    enc_dim, dec_dim = shape("patch_embed.proj.weight")[0], shape("decoder_embed.weight")[0]
    return dataclasses.replace(
        base,
        patch_size=shape("patch_embed.proj.weight")[-1],
        enc_dim=enc_dim,
        enc_depth=_count(shapes, r"enc_blocks\.(\d+)\."),
        enc_heads=ctor_value(ctor, "enc_num_heads") or max(enc_dim // 64, 1),
        dec_dim=dec_dim,
        dec_depth=_count(shapes, r"dec_blocks\.(\d+)\."),
        dec_heads=ctor_value(ctor, "dec_num_heads") or max(dec_dim // 64, 1),
        mlp_ratio=shape("enc_blocks.0.mlp.fc1.weight")[0] // enc_dim,
        rope_base=rope_base(ctor, base.rope_base),
    )


def config_from_shapes(shapes: Mapping[str, Sequence[int]], ctor: str | None = None) -> SpiderConfig:
    """Derive the architecture from a SPIDER_two state_dict's ``key -> shape`` table: the backbone with
    :func:`backbone_config` (head counts and RoPE base from the constructor string ``ctor``), the VGG
    trunks and both heads from their shapes. Raises ``KeyError`` naming the first missing key when the
    table is not a SPIDER checkpoint, ``ValueError`` for shapes or a ``ctor`` spider_jax cannot build.
    """

    def shape(key: str) -> tuple[int, ...]:
        return _shape(shapes, key, "SPIDER_two")

    backbone = backbone_config(SpiderConfig(), shapes, ctor)
    w = "downstream_headwarp.decoder."
    to_out = shape(w + "embedding_decoder.to_out.weight")
    cls_res = round((to_out[0] - 1) ** 0.5)
    proj_dims = tuple(shape(f"{w}proj.{s}.0.weight")[0] for s in SCALES)
    disp_dims = tuple(shape(f"{w}conv_refiner.{s}.disp_emb.weight")[0] for s in SCALES)
    corr = []
    for s, p, d in zip(SCALES, proj_dims, disp_dims):
        extra = shape(f"{w}conv_refiner.{s}.block1.0.weight")[0] - 2 * p - d
        r = (round(extra**0.5) - 1) // 2 if extra else 0
        if (2 * r + 1) ** 2 != extra and extra:
            raise ValueError(f"refiner {s}: {extra} extra input channels is not a (2r+1)^2 correlation")
        corr.append(r)
    vgg = tuple(shape(f"cnn1.layers.{i}.weight")[0] for i in (0, 7, 14, 27))
    msfr = tuple(shape(f"downstream_head1.proj_blocks.{i}.conv2.weight")[0] for i in range(5))
    return dataclasses.replace(
        backbone,
        vgg_widths=vgg,
        gp_dim=shape(w + "gps.16.pos_conv.weight")[0],
        tf_depth=_count(shapes, re.escape(w) + r"embedding_decoder\.blocks\.(\d+)\."),
        tf_heads=8,
        cls_res=cls_res,
        proj_dims=proj_dims,
        disp_dims=disp_dims,
        corr_radius=tuple(corr),
        hidden_blocks=_count(shapes, re.escape(w) + r"conv_refiner\.16\.hidden_blocks\.(\d+)\."),
        refiner_kernel=shape(f"{w}conv_refiner.16.block1.0.weight")[-1],
        msfr_proj_dims=msfr,
        msfr_hidden=shape("downstream_head1.to_hidden.0.weight")[0],
        desc_dim=shape("downstream_head1.head_desc.2.weight")[0],
    )
