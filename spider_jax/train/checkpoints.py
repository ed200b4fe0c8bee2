"""A training run's checkpoints: ``workdir/checkpoints/<step>/`` (orbax), each the train state without the
frozen part of the model (``step.CHECKPOINTED``) and the input pipeline's record (its description and the
data-iterator state). The trainer saves and resumes with these, ``train/weights.py`` and the benchmarks read
them; resuming from the newest readable step is :mod:`spider_jax.train.resume`."""

from __future__ import annotations

import os

import jax
import numpy as np
import orbax.checkpoint as ocp

from spider_jax.train.step import CHECKPOINTED


def checkpoint_manager(workdir: str, keep: int) -> ocp.CheckpointManager:
    """Atomic, keep-``keep`` checkpoints under ``workdir/checkpoints`` (synchronous: the next step donates
    the state's buffers)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(
        os.path.join(os.path.abspath(workdir), "checkpoints"), options=options, item_names=("state", "data")
    )


def save_train_state(mgr: ocp.CheckpointManager, state: dict, data_state: dict) -> None:
    tree = {k: state[k] for k in CHECKPOINTED}
    args = ocp.args.Composite(state=ocp.args.StandardSave(tree), data=ocp.args.JsonSave(data_state))
    mgr.save(int(state["step"]), args=args, force=True)


def restore_state(mgr: ocp.CheckpointManager, state: dict, step: int, *, with_data: bool = False):
    """The train state of checkpoint ``step`` in the live ``state``'s exact pytree types (``nnx.State``,
    optax tuples: the jitted step then hits its cache), ``frozen`` taken from ``state``. With ``with_data``:
    ``(state, data)``, the saved input-pipeline record too."""
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, {k: state[k] for k in CHECKPOINTED})
    items = {"state": ocp.args.StandardRestore(abstract)}
    if with_data:
        items["data"] = ocp.args.JsonRestore()
    restored = mgr.restore(step, args=ocp.args.Composite(**items))
    leaves = jax.tree.leaves(restored.state)
    if [np.shape(x) for x in leaves] != [x.shape for x in jax.tree.leaves(abstract)]:
        raise ValueError(f"checkpoint {step} does not match this config's train state")
    out = {**jax.tree.unflatten(jax.tree.structure(abstract), leaves), "frozen": state["frozen"]}
    return (out, restored.data) if with_data else out
