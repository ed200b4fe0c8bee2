"""Convert official PyTorch checkpoints into spider_jax checkpoints (``convert_weights.py`` is the CLI).

Three kinds of source, detected from the keys and ``args.model`` (:func:`detect_kind`):

* ``spider_two`` — the released SPIDER_two ``{'model': state_dict, 'args': Namespace}``. Every key is
  mapped; the config comes from the tensor shapes and the constructor string.
* ``mast3r`` — a MASt3R / Aerial-MASt3R checkpoint. Its backbone fills SPIDER's backbone (config from
  its shapes, heads from ``config`` or the defaults); its DPT and local-feature heads are ignored; the
  VGG trunks, warp head and descriptor heads are initialised, as expected for this kind.
* ``vgg19_bn`` — a torchvision ``vgg19_bn`` state_dict (``features.N.*``, or ``N.*`` of ``features[:40]``).
  It fills ``cnn1`` and ``cnn2`` (or those in ``vgg_into``); everything else is initialised unless
  ``backbone_from`` names a MASt3R / SPIDER_two checkpoint to take the backbone from.

When a checkpoint has no ``dec_blocks2`` they are duplicated from ``dec_blocks``, as the official
loader (CroCo's ``AsymmetricCroCo3DStereo.load_state_dict``) does. Tensors are streamed from the
memory-mapped file one at a time and converted straight into jax arrays, and each tensor's file pages
are released once it is converted, so the peak memory stays near one copy of the model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import mmap
import re
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from pathlib import Path

import jax
import numpy as np

from spider_jax import checkpoint
from spider_jax.config import SpiderConfig, backbone_config, config_from_shapes, rope_base
from spider_jax.convert.load import (
    MODULES,
    LoadReport,
    MappingError,
    check_shapes,
    torch_to_pure_dict,
)
from spider_jax.convert.mapping import ignored_reason
from spider_jax.convert.pth import load_pth
from spider_jax.models.params import flatten, init_leaves, nest, shape_table

KINDS = ("spider_two", "mast3r", "vgg19_bn")
BACKBONE_KEYS = re.compile(r"(patch_embed|enc_blocks|enc_norm|decoder_embed|dec_blocks2?|dec_norm)\..*|mask_token")
_VGG_KEY = re.compile(r"(?:features\.)?(\d+)\.(\w+)")
_SKIP = {  # prefixes the stream gives to keys it drops on purpose when two checkpoints are combined
    "backbone_from.": "not a backbone tensor: backbone_from supplies only the backbone",
    "replaced.": "backbone replaced by the backbone_from checkpoint",
}


@dataclasses.dataclass(frozen=True)
class Recipe:
    """How one conversion routes its source(s): shared by the shapes-only check and the real run."""

    kind: str
    cfg: SpiderConfig
    may_initialise: tuple[str, ...]
    vgg_into: tuple[str, ...]
    notes: tuple[str, ...]

    def ignore(self, key: str) -> str | None:
        for prefix, why in _SKIP.items():
            if key.startswith(prefix):
                return why
        return ignored_reason(key, self.kind)

    def items(self, state: Mapping, backbone: Mapping | None = None) -> Iterator[tuple[str, object]]:
        """``(torch key, value)`` pairs for the loader; values are arrays, or shapes for a dry run."""
        main = _vgg_items(state, self.vgg_into) if self.kind == "vgg19_bn" else _with_dec_blocks2(state)
        for key, value in main:
            yield (f"replaced.{key}" if backbone is not None and BACKBONE_KEYS.fullmatch(key) else key), value
        if backbone is not None:
            for key, value in _with_dec_blocks2(backbone):
                yield (key if BACKBONE_KEYS.fullmatch(key) else f"backbone_from.{key}"), value


@dataclasses.dataclass
class ConvertResult:
    out_dir: Path
    kind: str
    cfg: SpiderConfig
    report: LoadReport
    source_tensors: int
    timings: dict


def _with_dec_blocks2(state: Mapping) -> Iterator[tuple[str, object]]:
    """The state_dict, plus ``dec_blocks2.*`` copies of ``dec_blocks.*`` when it has none (official loader)."""
    duplicate = not any(k.startswith("dec_blocks2.") for k in state)
    for key, value in state.items():
        yield key, value
        if duplicate and key.startswith("dec_blocks."):
            yield "dec_blocks2." + key[len("dec_blocks.") :], value


def _dec_blocks2_note(state: Mapping, label: str) -> list[str]:
    if any(k.startswith("dec_blocks2.") for k in state):
        return []
    n = sum(k.startswith("dec_blocks.") for k in state)
    return (
        [f"{label}dec_blocks2 absent: filled from dec_blocks ({n} tensors), as the official loader does"] if n else []
    )


def _vgg_items(state: Mapping, vgg_into: tuple[str, ...]) -> Iterator[tuple[str, object]]:
    """torchvision ``features.N.leaf`` as ``cnnK.layers.N.leaf`` for each trunk; other keys pass unchanged
    (so they are ignored with their reason, or reported as unmapped)."""
    for key, value in state.items():
        m = _VGG_KEY.fullmatch(key)
        if m is None or ignored_reason(key, "vgg19_bn") is not None:
            yield key, value
            continue
        for cnn in vgg_into:
            yield f"{cnn}.layers.{m[1]}.{m[2]}", value


def read_state_dict(path: str | Path) -> tuple[Mapping[str, np.ndarray], str | None]:
    """``(state_dict, constructor string or None)`` of a ``.pth``: ``{'model': sd, 'args': ...}`` or a bare sd."""
    obj = load_pth(path)
    if isinstance(obj, Mapping) and isinstance(obj.get("model"), Mapping):
        state, args = obj["model"], obj.get("args")
    elif isinstance(obj, Mapping) and obj and all(isinstance(v, np.ndarray) for v in obj.values()):
        state, args = obj, None
    else:
        top = list(obj)[:8] if isinstance(obj, Mapping) else type(obj).__name__
        raise MappingError(f"{path}: no state_dict found (top level: {top}); expected {{'model': state_dict}} "
                           "or a bare state_dict")  # fmt: skip
    odd = [f"{k} ({type(v).__name__})" for k, v in state.items() if not isinstance(v, np.ndarray)]
    if odd:
        raise MappingError(f"{path}: state_dict entries that are not tensors: {', '.join(odd[:4])}")
    ctor = args.get("model") if isinstance(args, Mapping) else getattr(args, "model", None)
    return state, ctor if isinstance(ctor, str) else None


def detect_kind(keys, args=None) -> str:
    """'spider_two' | 'mast3r' | 'vgg19_bn' from the state_dict keys and ``args`` (a Namespace or its
    ``model`` constructor string); raises :class:`MappingError` when it cannot tell."""
    ctor = args if isinstance(args, str) else getattr(args, "model", None)
    name = ctor.split("(")[0].strip() if isinstance(ctor, str) else ""
    keys = list(keys)
    if name.startswith("SPIDER") and name != "SPIDER_two":
        raise MappingError(f"checkpoint model {name!r}: only SPIDER_two checkpoints are supported")
    if name == "SPIDER_two" or any(k.startswith("downstream_headwarp.") for k in keys):
        return "spider_two"
    if "patch_embed.proj.weight" in keys and any(k.startswith("dec_blocks.") for k in keys):
        return "mast3r"
    if keys and all(_VGG_KEY.fullmatch(k) or k.startswith("classifier.") for k in keys):
        return "vgg19_bn"
    raise MappingError(f"cannot tell which checkpoint this is (model {name or '?'}, keys {keys[:3]} ...); "
                       f"pass kind= / --kind one of {', '.join(KINDS)}")  # fmt: skip


def _architecture(shapes: Mapping[str, tuple], ctor: str | None, base: SpiderConfig | None = None) -> SpiderConfig:
    """``config.config_from_shapes`` (``base`` None) or ``config.backbone_config(base, ...)``; a checkpoint
    they cannot read (a missing key, a position encoding other than RoPE) is a :class:`MappingError`."""
    try:
        rope_base(ctor, 0.0)
    except ValueError as e:
        raise MappingError(str(e)) from None
    try:
        return config_from_shapes(shapes, ctor) if base is None else backbone_config(base, shapes, ctor)
    except KeyError as e:
        raise MappingError(str(e.args[0])) from None


def _config(kind: str, shapes: Mapping, ctor: str | None, config: SpiderConfig | None) -> SpiderConfig:
    if kind == "spider_two":
        if config is not None:
            raise ValueError("a SPIDER_two checkpoint defines its own configuration; config is for mast3r / vgg19_bn")
        return _architecture(shapes, ctor)
    base = config or SpiderConfig()
    return _architecture(shapes, ctor, base) if kind == "mast3r" else base


def make_recipe(
    kind: str,
    shapes: Mapping[str, tuple],
    ctor: str | None = None,
    *,
    config: SpiderConfig | None = None,
    vgg_into: tuple[str, ...] = ("cnn1", "cnn2"),
    backbone: tuple[Mapping[str, tuple], str | None] | None = None,
) -> Recipe:
    """The conversion plan for a source of ``kind`` (``backbone``: shapes and constructor of backbone_from)."""
    if kind not in KINDS:
        raise ValueError(f"unknown checkpoint kind {kind!r}; expected one of {', '.join(KINDS)}")
    vgg_into = tuple(vgg_into)
    if not vgg_into or set(vgg_into) - {"cnn1", "cnn2"}:
        raise ValueError(f"vgg_into must name cnn1 and/or cnn2, got {vgg_into}")
    cfg = _config(kind, shapes, ctor, config)
    filled = {"spider_two": set(MODULES), "mast3r": {"backbone"}, "vgg19_bn": set(vgg_into)}[kind]
    notes = _dec_blocks2_note(shapes, "")
    if backbone is not None:
        if kind == "mast3r":
            raise ValueError("backbone_from is for spider_two / vgg19_bn sources; a MASt3R checkpoint is a backbone")
        cfg, filled = _architecture(*backbone, cfg), filled | {"backbone"}
        notes += [
            "backbone taken from the backbone_from checkpoint",
            *_dec_blocks2_note(backbone[0], "backbone_from: "),
        ]
    if kind == "vgg19_bn":
        notes.append(f"each features.N tensor fills {' and '.join(vgg_into)}")
    may_initialise = tuple(m for m in MODULES if m not in filled)
    return Recipe(kind, cfg, may_initialise, vgg_into, tuple(notes))


def _shapes(state: Mapping[str, np.ndarray]) -> dict[str, tuple]:
    return {k: tuple(v.shape) for k, v in state.items()}


def dry_run(
    shapes: Mapping[str, tuple],
    *,
    kind: str | None = None,
    ctor: str | None = None,
    allow_missing: bool = False,
    allow_unmapped: bool = False,
    backbone: tuple[Mapping[str, tuple], str | None] | None = None,
    **recipe_options,
) -> tuple[Recipe, LoadReport]:
    """Dry run of :func:`convert` on ``key -> PyTorch shape`` only: every mapping, shape and coverage
    check, nothing allocated (a 663 M-parameter manifest is checked in seconds)."""
    recipe = make_recipe(kind or detect_kind(shapes, ctor), shapes, ctor, backbone=backbone, **recipe_options)
    report = check_shapes(
        recipe.cfg,
        recipe.items(shapes, backbone[0] if backbone else None),
        ignore=recipe.ignore,
        may_initialise=recipe.may_initialise,
        allow_missing=allow_missing,
        allow_unmapped=allow_unmapped,
    )
    report.notes = list(recipe.notes)
    return recipe, report


def _drop_pages(array: np.ndarray) -> None:
    """Let the kernel drop the file pages behind a converted tensor of a memory-mapped ``.pth``: they are
    clean and re-readable, but would otherwise count in this process's RSS until the end of the run."""
    base = array
    while isinstance(base, np.ndarray):
        base = base.base
    if not (isinstance(base, memoryview) and isinstance(base.obj, mmap.mmap)) or array.size == 0:
        return
    origin = np.frombuffer(base, np.uint8).ctypes.data
    lo, hi = np.lib.array_utils.byte_bounds(array)
    start = (lo - origin) // mmap.PAGESIZE * mmap.PAGESIZE
    base.obj.madvise(mmap.MADV_DONTNEED, start, hi - origin - start)


def _releasing(items: Iterator[tuple[str, object]]) -> Iterator[tuple[str, object]]:
    """The items; each tensor's pages are released once the consumer has asked for the next one."""
    for key, value in items:
        yield key, value
        if isinstance(value, np.ndarray):
            _drop_pages(value)


@contextlib.contextmanager
def _timed(timings: dict, phase: str):
    start = time.perf_counter()
    yield
    timings[phase] = time.perf_counter() - start


# size: the source and output, then keyword-only options: one per convert_weights.py flag, and the init seed
def convert(
    pth_path: str | Path,
    out_dir: str | Path,
    *,
    kind: str | None = None,
    dtype: str = "float32",
    vgg_into: tuple[str, ...] = ("cnn1", "cnn2"),
    allow_missing: bool = False,
    allow_unmapped: bool = False,
    config: SpiderConfig | None = None,
    backbone_from: str | Path | None = None,
    overwrite: bool = False,
    seed: int = 0,
) -> ConvertResult:
    """Convert ``pth_path`` into the spider_jax checkpoint directory ``out_dir`` (see the module docstring).

    ``kind`` overrides detection; ``config`` is the base configuration for the fields a mast3r /
    vgg19_bn checkpoint does not determine; initialised parameters are drawn with ``seed``. Raises
    :class:`MappingError` (unmapped key, missing parameter, shape mismatch — before anything is
    written), ``PthError`` for an unreadable file and ``FileExistsError`` for an existing ``out_dir``.
    """
    checkpoint.check_out(out_dir, overwrite)  # before anything is read
    timings: dict = {}
    opts = {"allow_missing": allow_missing, "allow_unmapped": allow_unmapped}
    with _timed(timings, "read"):
        state, ctor = read_state_dict(pth_path)
        backbone = read_state_dict(backbone_from) if backbone_from else None
    with _timed(timings, "plan"):  # every check on shapes first: fail before any tensor is touched
        b_shapes = (_shapes(backbone[0]), backbone[1]) if backbone else None
        recipe, _ = dry_run(
            _shapes(state), kind=kind, ctor=ctor, config=config, vgg_into=vgg_into, backbone=b_shapes, **opts
        )
    with _timed(timings, "convert"):
        items = _releasing(recipe.items(state, backbone[0] if backbone else None))
        pure, report = torch_to_pure_dict(
            recipe.cfg,
            items,
            ignore=recipe.ignore,
            may_initialise=recipe.may_initialise,
            dtype=dtype,
            as_jax=True,
            **opts,
        )
        report.notes = list(recipe.notes)
    with _timed(timings, "initialise"):
        leaves = dict(flatten(pure))
        missing = [p for p in shape_table(recipe.cfg) if p not in leaves]
        leaves |= dict(flatten(jax.device_put(init_leaves(recipe.cfg, missing, seed=seed, dtype=dtype))))
    with _timed(timings, "save"):
        options = {"dtype": dtype, "vgg_into": recipe.vgg_into, "seed": seed, **opts}
        extra = (backbone_from, backbone[1], backbone[0]) if backbone else None
        meta = _metadata(recipe, report, options, (pth_path, ctor, state), extra)
        checkpoint.save(out_dir, nest(leaves), recipe.cfg, dtype=dtype, metadata=meta, overwrite=overwrite)
    n_source = len(state) + (len(backbone[0]) if backbone else 0)
    return ConvertResult(Path(out_dir), recipe.kind, recipe.cfg, report, n_source, timings)


def _source_info(path: str | Path, ctor: str | None, state: Mapping) -> dict:
    path = Path(path).resolve()
    return {"path": str(path), "bytes": path.stat().st_size, "model": ctor, "tensors": len(state)}


def _metadata(recipe: Recipe, report: LoadReport, options: dict, source: tuple, backbone: tuple | None) -> dict:
    """Provenance stored in the checkpoint's metadata.json (``source``/``backbone``: path, ctor, state)."""
    return {
        "kind": recipe.kind,
        "source": _source_info(*source),
        "backbone_from": _source_info(*backbone) if backbone else None,
        "converter": {"options": options, "report": report.to_dict()},
    }


def summary(result: ConvertResult) -> str:
    """The end-of-run report: what happened to the source tensors and to each module's parameters."""
    r = result.report
    reasons = Counter(r.ignored.values())
    arrays = sum(m["arrays"] for m in r.modules.values())
    return "\n".join([
        f"converted a {result.kind} checkpoint into {result.out_dir}",
        f"  source: {result.source_tensors} tensors; {r.mapped} mapped, {len(r.ignored)} ignored, "
        f"{len(r.unmapped)} unmapped" + (" (allowed by allow_unmapped)" if r.unmapped else ""),
        *(f"    ignored {n:4d}: {why}" for why, n in reasons.most_common()),
        *(f"    unmapped: {key}" for key in list(r.unmapped)[:10]),
        *(f"  note: {note}" for note in r.notes),
        f"  model: {arrays} parameter arrays, {arrays - len(r.initialised)} filled, {len(r.initialised)} initialised",
        r.table(),
        "  time: " + ", ".join(f"{phase} {t:.1f} s" for phase, t in result.timings.items()),
    ])  # fmt: skip
