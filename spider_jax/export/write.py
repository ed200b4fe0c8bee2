"""Write an artefact of :mod:`spider_jax.export.artifact`: ``SpiderMatcher``'s both-orders 512 pass for one
input shape, lowered with ``jax.export`` (StableHLO) for several platforms, the weights beside it.

The exported function is ``f(weights, img0, img1)``: ``weights`` the matcher's parameters as a flat
``name -> array`` dict (arguments, so none is embedded in the module), ``img0``/``img1`` uint8
``[B, H, W, 3]``. In the graph the images are normalised (:func:`spider_jax.preprocess.normalize`, the
matcher's own float32 ops) and fed to the pass the matcher jits (``low_pass``: both orders, the dense warps
of ``match_single`` and the descriptors), so on inputs of exactly ``H x W`` the artefact computes the same
program as ``SpiderMatcher(coarse_size=max(H, W)).match``.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import platform as platform_module
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spider_jax.api import SpiderMatcher
from spider_jax.config import config_from_name
from spider_jax.export.artifact import (
    _BIT_VIEWS,
    FORMAT,
    MANIFEST_FILE,
    MODULE_FILE,
    OUTPUTS,
    WEIGHTS_FILE,
    serialization_version,
)
from spider_jax.fixtures import fixture_matcher
from spider_jax.inference import low_pass
from spider_jax.io import atomic_write_json, check_output_dir, staged_dir
from spider_jax.preprocess import normalize

PLATFORMS = ("cpu", "cuda", "tpu")
PREPROCESSING = (
    "uint8 RGB [B, H, W, 3] at exactly the export size HxW; resizing is the caller's job: "
    "spider_jax.preprocess.resize_image_with_intrinsics(img, max(H, W)) (Pillow bicubic, long side to "
    "max(H, W), each side floored to a multiple of 16) gives HxW for images of that aspect ratio. "
    "Normalised in the graph: (x / 255 - 0.5) / 0.5 in float32."
)


class ExportError(ValueError):
    """A setting this tool cannot export (size, platform that does not lower, ...)."""


def _key(k) -> str:
    return str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k))))


def split_weights(model) -> tuple[nnx.GraphDef, jax.tree_util.PyTreeDef, dict[str, jax.Array]]:
    """``(graphdef, treedef, weights)``: the model's structure and its state as a flat ``'a/b/c' -> array``
    dict (every Variable of ``nnx.state``: parameters and BatchNorm statistics)."""
    graphdef, state = nnx.split(model)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(state)
    names = ["/".join(_key(k) for k in path) for path, _ in leaves]
    if len(set(names)) != len(names):
        raise ExportError("two weights of the model flatten to the same name")
    return graphdef, treedef, dict(zip(names, (leaf for _, leaf in leaves)))


def pass_function(graphdef, treedef, names: Sequence[str]):
    """``f(weights, img0, img1)`` of the artefact (module docstring); ``names`` in ``treedef``'s leaf order."""

    def f(weights: dict, img0, img1) -> dict:
        model = nnx.merge(graphdef, jax.tree_util.tree_unflatten(treedef, [weights[n] for n in names]))
        out = low_pass(model, normalize(img0, jnp), normalize(img1, jnp))
        return {k: out[k] for k in OUTPUTS}

    return f


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ExportError(f"--size must be HxW (e.g. 384x512), got {text!r}") from None
    if h <= 0 or w <= 0 or h % 16 or w % 16:
        raise ExportError(f"--size {h}x{w}: H and W must be positive multiples of 16 (the patch size)")
    return h, w


def export_pass(matcher: SpiderMatcher, size: tuple[int, int], batch: int = 1, platforms=PLATFORMS):
    """``(exported, weights)``: ``jax.export`` of the matcher's pass at ``[batch, *size, 3]`` for ``platforms``."""
    graphdef, treedef, weights = split_weights(matcher.model)
    fn = jax.jit(pass_function(graphdef, treedef, list(weights)))
    image = jax.ShapeDtypeStruct((batch, *size, 3), jnp.uint8)
    abstract = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in weights.items()}
    try:
        exported = jax.export.export(fn, platforms=tuple(platforms))(abstract, image, image)
    except Exception as err:
        raise ExportError(f"lowering for {tuple(platforms)} failed: {type(err).__name__}: {err}") from err
    return exported, weights


def try_platforms(matcher: SpiderMatcher, size, batch: int, platforms) -> dict[str, str | None]:
    """Lower for each platform alone: ``platform -> None`` (lowers) or the error's first line."""
    out = {}
    for p in platforms:
        try:
            export_pass(matcher, size, batch, (p,))
            out[p] = None
        except ExportError as err:
            out[p] = str(err).splitlines()[0][:500]
    return out


def _versions(exported) -> dict:
    from jaxlib import version as jaxlib_version

    def dist(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    return {
        "jax": jax.__version__,
        "jaxlib": jaxlib_version.__version__,
        "calling_convention": exported.calling_convention_version,
        "serialization": serialization_version(),
        "flax": dist("flax"),
        "numpy": np.__version__,
        "python": platform_module.python_version(),
        "spider_jax": dist("spider_jax") or dist("spider-jax"),
    }


def _storable(arr) -> np.ndarray:
    arr = np.asarray(arr)
    view = _BIT_VIEWS.get(str(arr.dtype))
    return arr.view(view) if view else arr


def check_out(out, overwrite: bool = False) -> None:
    """Raise :class:`spider_jax.io.OutputExistsError` before any work unless ``out`` is new, or (``overwrite``)
    an earlier artefact (:func:`spider_jax.io.check_output_dir`: a file or a foreign folder is never replaced)."""
    check_output_dir(out, overwrite=overwrite, marker=MANIFEST_FILE, fmt=FORMAT, what="export artefact")


def write(
    out,
    matcher: SpiderMatcher,
    size,
    *,
    batch: int = 1,
    platforms=PLATFORMS,
    source: dict | None = None,
    overwrite: bool = False,
):
    """Export ``matcher``'s pass at ``size`` into the new folder ``out``; returns the manifest.

    An existing ``out`` is refused (:class:`spider_jax.io.OutputExistsError`) unless ``overwrite`` and it is an
    earlier artefact, which is replaced only once the new one is complete (:func:`check_out`)."""
    check_out(out, overwrite)
    exported, weights = export_pass(matcher, size, batch, platforms)
    # the rule is checked again at the swap: ``out`` may have appeared (or changed) while we exported
    rule = {"overwrite": overwrite, "marker": MANIFEST_FILE, "fmt": FORMAT, "what": "export artefact"}
    with staged_dir(out, **rule) as tmp:
        tmp = Path(tmp)
        module = exported.serialize()
        (tmp / MODULE_FILE).write_bytes(module)
        np.savez(tmp / WEIGHTS_FILE, **{k: _storable(v) for k, v in weights.items()})
        manifest = _manifest(exported, weights, matcher, size, batch, source)
        manifest["module"] = {"file": MODULE_FILE, "bytes": len(module)}
        manifest["weights"]["bytes"] = (tmp / WEIGHTS_FILE).stat().st_size
        atomic_write_json(tmp / MANIFEST_FILE, manifest, default=str)
    return manifest


def _manifest(exported, weights: dict, matcher: SpiderMatcher, size, batch: int, source: dict | None) -> dict:
    """The manifest's fields, in file order; ``module`` and the weights' ``bytes`` are filled by :func:`write`."""
    spec = lambda a: {"shape": list(a.shape), "dtype": str(a.dtype)}  # noqa: E731
    outs = jax.tree.leaves(exported.out_avals)
    out_tree = jax.tree_util.tree_unflatten(exported.out_tree, outs)
    cfg = matcher.model.cfg
    return {
        "format": FORMAT,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "size": list(size),
        "batch": batch,
        "platforms": list(exported.platforms),
        "precision": matcher.precision,
        "bn_mode": matcher.bn_mode,
        "function": "f(weights, img0, img1) -> dict of outputs (spider_jax.api.MatchResult's dense fields)",
        "inputs": {"img0": spec(exported.in_avals[-2]), "img1": spec(exported.in_avals[-1])},
        "preprocessing": PREPROCESSING,
        "outputs": {k: spec(out_tree[k]) for k in OUTPUTS},
        "module": None,
        "weights": {
            "file": WEIGHTS_FILE,
            "bytes": None,
            "count": len(weights),
            "arrays": {k: spec(v) for k, v in weights.items()},
        },
        "model": {"config": json.loads(cfg.to_json()), "source": source or {}},
        "versions": _versions(exported),
    }


def make_matcher(
    *, weights=None, fixture=None, config: str | None = None, seed: int = 0, precision: str = "float32", size
) -> tuple[SpiderMatcher, dict]:
    """The matcher to export and a record of where its weights came from (exactly one source)."""
    given = [x is not None for x in (weights, fixture, config)]
    if sum(given) != 1:
        raise ExportError("give exactly one of --weights DIR, --fixture JSON, --random-weights --config NAME")
    kw = {"coarse_size": max(size), "precision": precision}
    if weights is not None:
        return SpiderMatcher.from_pretrained(weights, **kw), {"weights": str(weights)}
    if fixture is not None:
        return fixture_matcher(fixture, **kw), {"fixture": str(fixture)}
    try:
        cfg = config_from_name(config)
    except ValueError as err:
        raise ExportError(f"--config: {err}") from None
    return SpiderMatcher.from_config(cfg, seed=seed, **kw), {"random_weights": config, "seed": seed}
