"""A training run's model as a ``--weights`` directory (what ``eval.py``, ``calibrate.py``, the API and the
export read): ``spider-train-weights WORKDIR --out DIR [--step N]`` (also ``python -m spider_jax.train.weights``
and ``spider-convert WORKDIR --out DIR``; :mod:`spider_jax.cli.train_weights`).

A workdir's checkpoints hold the train state without the frozen part of the model (``train/step.py``: the
backbone unless ``train_backbone`` trains it, and the fine encoder unless it trains). That part is rebuilt as
the run built it (:func:`~spider_jax.train.trainer.build_model`: ``cfg.seed``, then ``cfg.init`` / ``cfg.init_vgg``, the
converted checkpoints the run started from, which must still be readable: ``init=PATH`` points at a moved
one), the checkpoint's trained parameters and BatchNorm statistics replace the rest, and the whole model is
written with :func:`spider_jax.checkpoint.save`, its provenance (workdir, step, train config) in the metadata.
The workdir is only read.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import orbax.checkpoint as ocp
from flax import nnx

from spider_jax import checkpoint
from spider_jax.train.checkpoints import restore_state
from spider_jax.train.config import TrainConfig, apply_overrides, from_json
from spider_jax.train.optim import make_optimizer
from spider_jax.train.step import init_state
from spider_jax.train.trainer import build_model

log = logging.getLogger(__name__)


class WorkdirError(ValueError):
    """A directory that is not a readable training run, or a step it does not hold."""


def is_workdir(path: str | Path) -> bool:
    """Whether ``path`` looks like a ``train.py`` workdir (``config.json`` and ``checkpoints/``)."""
    path = Path(path)
    return (path / "config.json").is_file() and (path / "checkpoints").is_dir()


def read_train_config(workdir: str | Path, overrides: tuple[str, ...] = ()) -> TrainConfig:
    """The run's ``config.json`` (with ``key=value`` overrides, e.g. ``init=`` for a moved backbone)."""
    if not is_workdir(workdir):
        raise WorkdirError(f"{workdir} is not a train.py workdir (it needs config.json and checkpoints/)")
    cfg = apply_overrides(from_json((Path(workdir) / "config.json").read_text()), list(overrides))
    for key in ("init", "init_vgg"):
        source = getattr(cfg, key)
        if source and not Path(source).is_dir():
            raise WorkdirError(
                f"the run's frozen weights came from {key}={source}, which is not a directory any more; "
                f"pass {key}=PATH with the same converted checkpoint"
            )
    return cfg


def _restore(mgr: ocp.CheckpointManager, state: dict, step: int | None) -> tuple[dict, int]:
    """The state of ``step``, or of the newest step that restores (a torn newer one is skipped, not moved)."""
    steps = sorted(mgr.all_steps(), reverse=True)
    if not steps:
        raise WorkdirError(f"{mgr.directory} holds no finished checkpoint")
    if step is not None:
        if step not in steps:
            raise WorkdirError(f"{mgr.directory} has no checkpoint {step} (it has {sorted(steps)})")
        return restore_state(mgr, state, step), step
    for s in steps:
        try:
            return restore_state(mgr, state, s), s
        except Exception as e:  # orbax's read errors have many types
            log.warning("checkpoint %d cannot be restored (%s: %s); trying an older one", s, type(e).__name__, e)
    raise WorkdirError(f"no checkpoint under {mgr.directory} restores (steps {steps})")


def export_weights(
    workdir: str | Path,
    out: str | Path,
    *,
    step: int | None = None,
    dtype: str = "float32",
    overrides: tuple[str, ...] = (),
    overwrite: bool = False,
) -> tuple[Path, int]:
    """Write the model of ``workdir``'s checkpoint ``step`` (default: the newest readable) to ``out``;
    returns ``(out, step)``."""
    cfg = read_train_config(workdir, overrides)
    checkpoint.check_out(out, overwrite)  # before the model is built: that takes a while
    graphdef, _, state = init_state(build_model(cfg), cfg, make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone))
    options = ocp.CheckpointManagerOptions(read_only=True, create=False, enable_async_checkpointing=False)
    directory = os.path.join(os.path.abspath(workdir), "checkpoints")
    with ocp.CheckpointManager(directory, options=options, item_names=("state", "data")) as mgr:
        state, step = _restore(mgr, state, step)
    model = nnx.merge(graphdef, state["params"], state["batch_stats"], state["frozen"])
    source = {"kind": "train_workdir", "workdir": str(Path(workdir).absolute()), "step": step, "head": cfg.head}
    meta = {"source": source, "train_config": {"init": cfg.init, "init_vgg": cfg.init_vgg, "seed": cfg.seed}}
    return checkpoint.save(out, model, cfg.model, dtype=dtype, metadata=meta, overwrite=overwrite), step


if __name__ == "__main__":  # python -m spider_jax.train.weights: the command lives in spider_jax.cli
    from spider_jax.cli.train_weights import main

    raise SystemExit(main())
