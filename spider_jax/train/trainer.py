"""The SPIDER trainer: ``train(cfg, workdir)`` (``train.py`` is its command line).

Sections, in the order a run goes through them: workdir record, input pipeline, model and
initialisation, update step, checkpoint load (automatic resume), train loop with periodic evaluation
and checkpoints. Everything a run needs is written to the workdir: ``config.json``, ``versions.json``,
``metrics.jsonl`` (one JSON object per logged step: ``step``, ``split`` = train/eval, ``loss``, ...) and
``checkpoints/<step>/`` (orbax: the train state without the frozen backbone, plus the data-iterator
state; ``train/checkpoints.py`` writes and reads them, ``train/resume.py`` picks the step). A resumed run
continues exactly where the last checkpoint left it, data included; the log rows written after that
checkpoint are dropped.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import subprocess
from typing import Any, NamedTuple

import jax
import numpy as np
from flax import nnx

from spider_jax import checkpoint
from spider_jax import mesh as meshes
from spider_jax.data.pipeline import describe, describe_before_hw, fixed_batches, make_dataset, put_batch
from spider_jax.models.spider import SPIDER
from spider_jax.train import sharding as sh
from spider_jax.train.checkpoints import checkpoint_manager, save_train_state
from spider_jax.train.config import TrainConfig, to_json
from spider_jax.train.metrics import MetricsLog, Progress, mean_metrics
from spider_jax.train.optim import make_optimizer
from spider_jax.train.resume import restore_latest_intact
from spider_jax.train.step import init_state, make_eval_step, make_train_step, step_fields

log = logging.getLogger(__name__)


class NonFiniteError(RuntimeError):
    """A step produced a non-finite loss, gradient or update; the run stopped before saving it."""


class TrainResult(NamedTuple):
    state: dict  # the final train state (device arrays)
    rows: list  # the metrics rows this invocation wrote


# ----------------------------------------------------------------------------------------------------------
# Workdir record
# ----------------------------------------------------------------------------------------------------------


def run_environment() -> dict:
    """Software and hardware a run used (``versions.json``)."""
    import importlib.metadata

    import flax
    import optax

    repo = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    def version(pkg: str) -> str | None:  # jax.lib is internal (not covered by jax's API policy); grain is optional
        try:
            return importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            return None

    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    return {
        "python": platform.python_version(),
        **{m.__name__: m.__version__ for m in (jax, flax, optax, np)},
        **{pkg: version(pkg) for pkg in ("grain", "jaxlib", "orbax-checkpoint")},
        "devices": [str(d) for d in jax.devices()],
        "process_count": jax.process_count(),
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": bool(git("status", "--porcelain")),
    }


def record_run(cfg: TrainConfig, workdir: str) -> None:
    os.makedirs(workdir, exist_ok=True)
    if jax.process_index() != 0:  # files that must exist once: process 0 writes them
        return
    path = os.path.join(workdir, "config.json")
    if os.path.exists(path) and open(path).read() != to_json(cfg):
        log.warning("%s differs from this run's config; it is overwritten (the old one is config.prev.json)", path)
        os.replace(path, os.path.join(workdir, "config.prev.json"))
    with open(path, "w") as f:
        f.write(to_json(cfg))
    with open(os.path.join(workdir, "versions.json"), "w") as f:
        json.dump(run_environment(), f, indent=1)


# ----------------------------------------------------------------------------------------------------------
# Model and initialisation
# ----------------------------------------------------------------------------------------------------------


def _copy_submodules(model: SPIDER, path: str, names: tuple[str, ...]) -> None:
    """Overwrite ``model.<name>`` for each name with the same submodule of a converted checkpoint."""
    source = checkpoint.load(path)
    for name in names:
        want, have = nnx.state(getattr(model, name)), nnx.state(getattr(source, name))
        shapes = [jax.tree.map(np.shape, s) for s in (want, have)]
        if jax.tree.structure(shapes[0]) != jax.tree.structure(shapes[1]) or shapes[0] != shapes[1]:
            raise ValueError(f"{path}: its {name!r} does not have the shapes of this config's {name!r}")
        nnx.update(getattr(model, name), have)


def build_model(cfg: TrainConfig) -> SPIDER:
    """SPIDER(cfg.model) from ``cfg.seed``, then the backbone from ``cfg.init`` and the VGG trunks from
    ``cfg.init_vgg`` when given (the heads keep their fresh initialisation)."""
    model = SPIDER(cfg.model, rngs=nnx.Rngs(cfg.seed))
    if cfg.init:
        _copy_submodules(model, cfg.init, ("backbone",))
    if cfg.init_vgg:
        _copy_submodules(model, cfg.init_vgg, ("cnn1", "cnn2"))
    return model


class Steps(NamedTuple):
    """The compiled steps of a run and how its batches reach them."""

    train_step: Any  # (state, batch) -> (state, metrics), state donated
    eval_step: Any  # (state, batch) -> metrics
    to_device: Any  # host batch -> device batch (put_batch, or the mesh's global batch)
    state: dict  # the train state, placed (committed to the first device, or sharded over the mesh)
    n_local_devices: int  # devices of this process that every batch is split over


def compile_steps(
    graphdef,
    eval_graphdef,
    cfg: TrainConfig,
    tx,
    state: dict,
    mesh=None,
    shard_backbone=False,
    min_shard_bytes: int = sh.MIN_SHARD_BYTES,
) -> Steps:
    """The train and eval steps of ``cfg`` under ``jax.jit`` (train step donated), on the first device
    (``mesh=None``) or with their shardings fixed at the boundary of ``mesh`` (a ``('data', 'fsdp')`` mesh,
    ``state`` sharded by :func:`~spider_jax.train.sharding.state_shardings`). ``tx`` is the optimizer of
    ``state``'s ``opt_state``. Compiled steps are shared by every run in this process with the same model, step
    settings and mesh (tests, sweeps, resumes compile once). ``min_shard_bytes``: leaves under it stay replicated
    (default :data:`~spider_jax.train.sharding.MIN_SHARD_BYTES`)."""
    if mesh is None:
        # Commit every leaf to the device, as a restored checkpoint is: fresh and resumed runs then share
        # one compiled step (jit keys on committedness).
        state, shardings, batch_sharding = jax.device_put(state, jax.devices()[0]), None, None
        to_device, n_local = put_batch, 1
    else:
        n_local = len(mesh.local_devices)
        per_device = cfg.data.batch_size / (cfg.grad_accum * n_local)
        if per_device != int(per_device):
            raise ValueError(
                f"data.batch_size={cfg.data.batch_size} per process in grad_accum={cfg.grad_accum} micro-batches "
                f"does not split over the {n_local} devices of this process: make it a multiple "
                f"of {cfg.grad_accum * n_local}"
            )
        shardings = sh.state_shardings(
            jax.eval_shape(lambda: state), mesh, shard_frozen=shard_backbone, min_bytes=min_shard_bytes
        )
        state = sh.shard_state(state, shardings)  # restore reads these shardings from the live state
        batch_sharding = meshes.batch_sharding(mesh)

        def to_device(batch):
            return sh.global_batch(batch, mesh)

    key = (graphdef, eval_graphdef, *step_fields(cfg), mesh, shard_backbone, min_shard_bytes)
    if key not in _STEPS:
        if len(_STEPS) >= 4:
            _STEPS.pop(next(iter(_STEPS)))
        train_fn, eval_fn = make_train_step(graphdef, tx, cfg), make_eval_step(eval_graphdef, cfg)
        if mesh is None:
            _STEPS[key] = jax.jit(train_fn, donate_argnums=0), jax.jit(eval_fn)
        else:
            eval_step = jax.jit(eval_fn, in_shardings=(shardings, batch_sharding))
            _STEPS[key] = sh.jit_step(train_fn, shardings, batch_sharding), eval_step
    return Steps(*_STEPS[key], to_device, state, n_local)


_STEPS: dict = {}


# ----------------------------------------------------------------------------------------------------------
# Metrics log on resume
# ----------------------------------------------------------------------------------------------------------


def _truncate_log(workdir: str, step: int) -> None:
    """Drop metric rows after ``step`` (written by a run that stopped before its next checkpoint), and
    any line that is not a complete JSON row (the last line of a run killed mid-write); every complete
    row up to ``step`` is kept. The file is replaced atomically, so a second kill leaves the old one."""
    from spider_jax.io import atomic_write_text  # local: keeps this function's change self-contained

    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(path) or jax.process_index() != 0:
        return
    with open(path, "rb") as f:
        lines = f.read().decode("utf-8", errors="replace").splitlines()
    rows, torn = [], 0
    for line in lines:
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            keep = isinstance(row, dict) and isinstance(row.get("step"), int)
        except ValueError:
            keep = False
        if not keep:
            torn += 1
        elif row["step"] <= step:
            rows.append(line + "\n")
    if torn:
        log.warning("%s: dropped %d incomplete line(s) (a run killed mid-write)", path, torn)
    atomic_write_text(path, "".join(rows))


# ----------------------------------------------------------------------------------------------------------
# Train loop
# ----------------------------------------------------------------------------------------------------------


def _check_finite(pending: list, last_saved: int | None) -> None:
    for step, m in pending:
        if not m["finite"]:
            raise NonFiniteError(
                f"non-finite loss or gradient at step {step} (loss={m['loss']}, grad_norm={m['grad_norm']}, "
                f"update_norm={m['update_norm']}): the update was not applied and not saved; the last "
                f"checkpoint is step {last_saved}. Lower optim.lr or check the data, then resume."
            )


def held_out_batches(cfg: TrainConfig, n_local_devices: int = 1) -> list:
    """The fixed held-out batches, sized to the mesh: every batch is split over this process's devices,
    so ``eval_batch`` is rounded up to a multiple of their number and ``eval_pairs`` up to a multiple of
    that (the extra pairs are further held-out records, never repeats: a mean over them is unbiased)."""
    batch = -(-cfg.eval_batch // n_local_devices) * n_local_devices
    pairs = -(-cfg.eval_pairs // batch) * batch
    if (batch, pairs) != (cfg.eval_batch, cfg.eval_pairs):
        log.info("held-out evaluation: %d pairs in batches of %d (%d devices per process; configured %d in %d)",
                 pairs, batch, n_local_devices, cfg.eval_pairs, cfg.eval_batch)  # fmt: skip
    return fixed_batches(cfg.eval_source, pairs, cfg.eval_size, batch, cfg.data.n_corres)


def held_out_metrics(eval_step, state, batches, to_device=put_batch) -> dict:
    """Mean of the eval metrics over the fixed held-out batches."""
    return mean_metrics([jax.device_get(eval_step(state, to_device(b))) for b in batches])


def train(
    cfg: TrainConfig,
    workdir: str,
    *,
    stop_at: int | None = None,
    mesh: str | None = None,
    shard_backbone: bool = False,
    min_shard_bytes: int = sh.MIN_SHARD_BYTES,
) -> TrainResult:
    """Train (or resume) ``cfg`` in ``workdir`` up to ``cfg.steps``.

    ``stop_at``: return after that step without a final checkpoint, as a killed or time-sliced job does.
    ``mesh``: a ``spider_jax.train.sharding.MeshSpec`` string (``"4x2"`` = data x fsdp, ``"auto"``) to
    shard the state and every global batch over all devices of all processes (``docs/SCALING.md``);
    ``None`` runs on the first device. ``shard_backbone`` shards the frozen backbone too; ``min_shard_bytes``:
    the smallest leaf that is FSDP-split (default 1 MiB, so a tiny model stays replicated).
    Raises :class:`NonFiniteError` when a step is not finite.
    """
    # ---- Workdir record
    record_run(cfg, workdir)
    metrics_log = MetricsLog(workdir)

    # ---- Input pipeline
    data_iter = iter(make_dataset(cfg.data))
    pipeline = describe(cfg.data)

    # ---- Model, initialisation, mesh and update step
    tx = make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone)
    graphdef, eval_graphdef, state = init_state(build_model(cfg), cfg, tx)
    device_mesh = None if mesh is None else meshes.make_mesh(mesh)
    steps = compile_steps(graphdef, eval_graphdef, cfg, tx, state, device_mesh, shard_backbone, min_shard_bytes)
    train_step, eval_step, to_device, state = steps.train_step, steps.eval_step, steps.to_device, steps.state
    eval_sets = held_out_batches(cfg, steps.n_local_devices) if cfg.eval_pairs else []

    # ---- Load checkpoint
    mgr = checkpoint_manager(workdir, cfg.keep_ckpts)
    state, iterator_state = restore_latest_intact(mgr, state, pipeline, same=(describe_before_hw(cfg.data),))
    start = int(state["step"])
    if iterator_state is not None:
        data_iter.set_state(iterator_state)
    _truncate_log(workdir, start)
    progress = Progress(os.path.basename(os.path.normpath(workdir)), cfg.steps, start)
    if eval_sets and start == 0:
        progress.line(0, metrics_log.write(0, "eval", held_out_metrics(eval_step, state, eval_sets, to_device)), "eval")

    # ---- Train loop
    pending, window, last_saved = [], [], mgr.latest_step()
    end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    for step in range(start + 1, end + 1):
        state, metrics = train_step(state, to_device(next(data_iter)))
        pending.append((step, metrics))
        do_eval = eval_sets and (step % cfg.eval_every == 0 or step == cfg.steps)
        do_save = step % cfg.ckpt_every == 0 or step == cfg.steps
        if step % cfg.log_every == 0 or step == 1 or step == end or do_eval or do_save:
            pending = jax.device_get(pending)
            _check_finite(pending, last_saved)
            window += [m for _, m in pending]
            pending = []
            if step % cfg.log_every == 0 or step == 1 or step == end:
                progress.line(step, metrics_log.write(step, "train", mean_metrics(window)))
                window = []
        if do_eval:
            row = metrics_log.write(step, "eval", held_out_metrics(eval_step, state, eval_sets, to_device))
            progress.line(step, row, "eval")
        if do_save:
            save_train_state(mgr, state, {"iterator": data_iter.get_state(), "pipeline": pipeline})
            last_saved = step
    mgr.wait_until_finished()
    mgr.close()
    return TrainResult(state, metrics_log.rows)
