"""spider_jax checkpoints: an orbax state directory plus the architecture config and provenance.

Layout of a checkpoint directory::

    DIR/state/          orbax PyTree checkpoint of the model's pure dict (all jax arrays)
    DIR/config.json     the SpiderConfig the state belongs to
    DIR/metadata.json   format version, storage dtype, source checkpoint, converter report, versions

:func:`save` writes everything into a hidden sibling directory and renames it into place as the last
step, so ``DIR`` either does not exist or is complete; a crash leaves at most a ``.DIR.tmp<pid>``
directory, which :func:`load` never accepts (it needs all three entries and orbax's commit marker).
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import platform
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from spider_jax.config import SpiderConfig
from spider_jax.io import atomic_write_json, check_output_dir, staged_dir
from spider_jax.models.params import DTYPES, flatten, inference_dtypes, leaf_dtype, merge, nest, shape_table

FORMAT = "spider_jax-checkpoint"
FORMAT_VERSION = 1
STATE, CONFIG, METADATA = "state", "config.json", "metadata.json"
_COMMIT_MARKER = "_CHECKPOINT_METADATA"  # orbax writes it once the state is fully saved
# GB orbax may have in flight; its default (96) stages host copies of the whole tree at once
# (peak memory measured in docs/SCALING.md, "Measurements behind code choices").
_CONCURRENT_GB = 1


class CheckpointError(ValueError):
    """A directory that is not a complete spider_jax checkpoint, or one for another configuration."""


def versions() -> dict:
    """Versions of the packages that wrote a checkpoint (for its metadata)."""
    out = {"python": platform.python_version()}
    for pkg in ("spider_jax", "jax", "jaxlib", "flax", "orbax-checkpoint", "numpy", "ml_dtypes"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def _pure_state(model_or_pure, cfg: SpiderConfig, dtype: str) -> dict:
    """The model's pure dict as jax arrays in the storage dtype, checked against SPIDER(cfg)'s shapes."""
    pure = nnx.to_pure_dict(nnx.state(model_or_pure)) if isinstance(model_or_pure, nnx.Module) else model_or_pure
    flat, table = dict(flatten(pure)), shape_table(cfg)
    if set(flat) != set(table):
        extra, missing = sorted(map(str, set(flat) - set(table))), sorted(map(str, set(table) - set(flat)))
        raise CheckpointError(f"state does not match the configuration: missing {missing[:4]}, extra {extra[:4]}")
    for path, want in table.items():
        if tuple(flat[path].shape) != tuple(want.shape):
            raise CheckpointError(f"{'/'.join(map(str, path))}: shape {flat[path].shape}, config says {want.shape}")
        value, dt = flat[path], leaf_dtype(path, want.dtype, dtype)
        if not isinstance(value, jax.Array):  # orbax restores numpy leaves badly: keep the tree all-jax
            value = jax.device_put(np.asarray(value))
        flat[path] = value if value.dtype == dt else value.astype(dt)
    return nest(flat)


def _checkpointer() -> ocp.Checkpointer:
    """A synchronous orbax PyTree checkpointer with bounded memory in flight."""
    handler = ocp.PyTreeCheckpointHandler(
        save_concurrent_gb=_CONCURRENT_GB,
        save_device_host_concurrent_gb=_CONCURRENT_GB,
        restore_concurrent_gb=_CONCURRENT_GB,
    )
    return ocp.Checkpointer(handler)


def save(
    path: str | Path,
    model_or_pure_dict,
    cfg: SpiderConfig,
    *,
    dtype: str = "float32",
    metadata: dict | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a checkpoint directory atomically; returns its path.

    ``model_or_pure_dict`` is a SPIDER(cfg) or its ``nnx.to_pure_dict`` (numpy or jax leaves).
    Floating parameters are stored as ``dtype`` ('float32' or 'bfloat16'). ``metadata`` (JSON-able:
    source checkpoint, converter report, ...) is stored with the format version and package versions.
    An existing ``path`` raises ``FileExistsError`` unless ``overwrite`` and it is a checkpoint (:func:`check_out`).
    """
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    path = Path(path).absolute()
    check_out(path, overwrite)
    state = _pure_state(model_or_pure_dict, cfg, dtype)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the rule is checked again at the swap: ``path`` may have appeared meanwhile
    rule = {"overwrite": overwrite, "marker": METADATA, "fmt": FORMAT, "what": "spider_jax checkpoint"}
    with staged_dir(path, **rule) as tmp:
        tmp = Path(tmp)
        with _checkpointer() as ck:
            ck.save(tmp / STATE, args=ocp.args.PyTreeSave(state))
        (tmp / CONFIG).write_text(cfg.to_json() + "\n")
        created = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        info = {"format": FORMAT, "format_version": FORMAT_VERSION, "dtype": dtype, "created": created}
        atomic_write_json(tmp / METADATA, {**info, "versions": versions(), **(metadata or {})}, default=str)
    return path


def check_out(path: str | Path, overwrite: bool = False) -> None:
    """Refuse (``FileExistsError``: :class:`spider_jax.io.OutputExistsError`) an existing ``path`` unless
    ``overwrite`` and it is a spider_jax checkpoint (its ``metadata.json`` says so); a file or any other folder
    is never replaced, even with ``overwrite`` (:func:`spider_jax.io.check_output_dir`)."""
    check_output_dir(path, overwrite=overwrite, marker=METADATA, fmt=FORMAT, what="spider_jax checkpoint")


def read_metadata(path: str | Path) -> dict:
    """``metadata.json`` of a complete checkpoint; raises for a missing or partial directory."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no spider_jax checkpoint at {path} (not a directory)")
    absent = [n for n in (STATE, CONFIG, METADATA) if not (path / n).exists()]
    if not absent and not (path / STATE / _COMMIT_MARKER).exists():
        absent = [f"{STATE}/{_COMMIT_MARKER}"]
    if absent:
        raise CheckpointError(
            f"{path} is not a complete spider_jax checkpoint (missing {', '.join(absent)}); "
            "an interrupted save or copy? convert or copy it again"
        )
    info = json.loads((path / METADATA).read_text())
    if info.get("format") != FORMAT or info.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: unsupported checkpoint format {info.get('format')!r} version "
            f"{info.get('format_version')!r} (this spider_jax reads {FORMAT} up to version {FORMAT_VERSION})"
        )
    return info


def read_config(path: str | Path) -> SpiderConfig:
    """The SpiderConfig stored in a checkpoint directory."""
    return SpiderConfig.from_json((Path(path) / CONFIG).read_text())


def _config_diff(got: SpiderConfig, want: SpiderConfig) -> str:
    return ", ".join(
        f"{f.name}={getattr(got, f.name)!r} (expected {getattr(want, f.name)!r})"
        for f in dataclasses.fields(SpiderConfig)
        if getattr(got, f.name) != getattr(want, f.name)
    )


def load(
    path: str | Path,
    *,
    expect_config: SpiderConfig | None = None,
    dtype: str | None = None,
    precision: str | None = None,
):
    """Restore a checkpoint into a ready SPIDER model (BatchNorm modes as ``SPIDER(cfg)`` sets them).

    orbax restores into the shapes and dtypes of an abstract (``nnx.eval_shape``) SPIDER(cfg) and the
    restored arrays become the model's parameters as they are, so no parameter is allocated twice. ``dtype``
    ('float32' / 'bfloat16') casts floating parameters on restore; the default keeps the stored
    dtype. ``precision`` (a ``models.policy`` name; for inference only): the kernels that policy computes
    in bfloat16 are restored straight into bfloat16 (``params.inference_dtypes``, what
    ``policy.store_weights_in_compute_dtype`` would make of them), every other parameter as ``dtype``
    says. Raises ``FileNotFoundError`` for a missing directory and :class:`CheckpointError` for a
    partial one or for a config other than ``expect_config``.
    """
    if dtype is not None and dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    info = read_metadata(path)
    cfg = read_config(path)
    if expect_config is not None and cfg != expect_config:
        raise CheckpointError(f"{path} holds a different SPIDER configuration: {_config_diff(cfg, expect_config)}")
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    stored = dtype or info["dtype"]
    compact = inference_dtypes(cfg, precision) if precision is not None else {}
    target = nest({
        p: jax.ShapeDtypeStruct(s.shape, compact.get(p, leaf_dtype(p, s.dtype, stored)), sharding=sharding)
        for p, s in shape_table(cfg).items()
    })  # fmt: skip
    try:
        with _checkpointer() as ck:
            restore_args = ocp.checkpoint_utils.construct_restore_args(target)
            restored = ck.restore(Path(path).absolute() / STATE, args=ocp.args.PyTreeRestore(target, restore_args))
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise CheckpointError(f"{path}: the stored state does not fit its config.json ({e})") from e
    return merge(cfg, restored)
