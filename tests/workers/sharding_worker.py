"""The subprocess side of ``tests/test_sharding.py``, on the stand-in of :mod:`spider_jax.testing.workloads`.

The fake CPU devices (``--xla_force_host_platform_device_count``) must be configured before JAX starts,
so every multi-device check runs this file in a fresh interpreter::

    python tests/workers/sharding_worker.py equivalence OUT_DIR     # 1 device vs meshes 8x1, 4x2, 1x8
    python tests/workers/sharding_worker.py checkpoint OUT_DIR      # save on 4x2, restore on 2x4 and 1 device
    python tests/workers/sharding_worker.py multiprocess OUT_DIR PID PORT   # one of 2 gloo processes (4 devices each)
    python tests/workers/sharding_worker.py reference OUT_DIR       # 1 process, 1 device, the global batch
    python tests/workers/sharding_worker.py restore_multiprocess OUT_DIR    # the 2-process checkpoint on 2x4 / 1 device

Results go to ``OUT_DIR/<mode>*.npz`` and the test compares them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from spider_jax.testing.workloads import build_standin, standin_batch, standin_train_step

STEPS = 3


def _setup(num_devices: int, extra_flags: str = "") -> None:
    """Fake ``num_devices`` CPU devices; must run before the first ``import jax``."""
    assert "jax" not in sys.modules, "XLA_FLAGS must be set before JAX is imported"
    flags = f"{os.environ.get('XLA_FLAGS', '')} {extra_flags} --xla_force_host_platform_device_count={num_devices}"
    os.environ["XLA_FLAGS"] = flags
    os.environ["JAX_PLATFORMS"] = "cpu"


def local_slice(batch: dict, pid: int, nproc: int) -> dict:
    n = next(iter(batch.values())).shape[0] // nproc
    return {k: v[pid * n : (pid + 1) * n] for k, v in batch.items()}


# -- runs ---------------------------------------------------------------------------------------------
def run(mesh_spec: str, devices, steps: int = STEPS, state=None, first: int = 0, shard_frozen: bool = False):
    """``steps`` sharded steps on ``mesh_spec`` over ``devices``, inside ``jax_transfer_guard('disallow')``.

    Returns ``(losses, host_state, device_state, shardings)``.
    """
    import jax

    from spider_jax import mesh as meshes
    from spider_jax.train import sharding as sh

    graphdef, tx, init = build_standin()
    mesh = meshes.make_mesh(mesh_spec, devices)
    # min_bytes=1 KiB so that the stand-in's kernels are actually FSDP-sharded
    shardings = sh.state_shardings(jax.eval_shape(lambda: init), mesh, shard_frozen=shard_frozen, min_bytes=1024)
    state = sh.shard_state(init if state is None else state, shardings)  # as the trainer places its state
    step = sh.jit_step(standin_train_step(graphdef, tx), shardings, meshes.batch_sharding(mesh))
    pid, nproc = jax.process_index(), jax.process_count()
    losses = []
    with jax.transfer_guard("disallow"):  # any implicit host<->device copy inside the loop raises
        for i in range(first, first + steps):
            batch = sh.global_batch(local_slice(standin_batch(i), pid, nproc), mesh)
            state, metrics = step(state, batch)
            losses.append(jax.device_get(metrics["loss"]))
    return np.array(losses), host_copy(state, mesh), state, shardings


def host_copy(tree, mesh):
    """Numpy copy of a sharded pytree, the same on every process (collective); rng keys as ``uint32`` data."""
    import jax
    from jax.sharding import NamedSharding, PartitionSpec

    def raw(x):
        return jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x

    gathered = jax.jit(lambda t: t, out_shardings=NamedSharding(mesh, PartitionSpec()))(jax.tree.map(raw, tree))
    return jax.tree.map(lambda x: np.asarray(x.addressable_data(0)), gathered)


def n_fsdp_sharded(shardings) -> int:
    """How many leaves of a sharding tree are split along ``'fsdp'``."""
    import jax

    return sum("fsdp" in str(s.spec) for s in jax.tree.leaves(shardings))


def flat(tree) -> dict[str, np.ndarray]:
    import jax

    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def save(out: Path, name: str, losses, host_state, **extra) -> None:
    arrays = {f"state{k}": v for k, v in flat(host_state).items()}
    np.savez(out / f"{name}.npz", losses=losses, **arrays, **extra)


def equivalence(out: Path) -> None:
    _setup(8)
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from spider_jax import mesh as meshes
    from spider_jax.train import sharding as sh

    devices = jax.devices()
    for spec, devs in (("1x1", devices[:1]), ("8x1", devices), ("4x2", devices), ("1x8", devices)):
        losses, host, dev_state, shardings = run(spec, devs, shard_frozen=spec == "1x8")
        n_sharded = n_fsdp_sharded(shardings)
        save(out, f"equivalence_{spec}", losses, host, n_sharded=n_sharded, bytes=sh.per_device_bytes(dev_state))
    # shard_state + a donated step must leave the caller's arrays alive (replicated device_put aliases).
    graphdef, tx, init = build_standin()
    mesh = meshes.make_mesh("8x1", devices)
    shardings = sh.state_shardings(jax.eval_shape(lambda: init), mesh)
    step = sh.jit_step(standin_train_step(graphdef, tx), shardings, meshes.batch_sharding(mesh))
    step(sh.shard_state(init, shardings), sh.global_batch(standin_batch(0), mesh))
    alive = not any(x.is_deleted() for x in jax.tree.leaves(init))
    np.save(out / "equivalence_caller_state_alive.npy", np.array(alive))
    # What per-shard BatchNorm statistics would look like: the stats of the first 2 of 16 examples.
    model = nnx.merge(graphdef, init["frozen"], init["params"], init["batch_stats"])
    b = standin_batch(0)
    f0, f1 = (model.backbone(jnp.asarray(b[k][:2])) for k in ("image0", "image1"))
    model.head.bn(model.head.conv1(jnp.concatenate([f0, f1], -1)))
    np.save(out / "equivalence_local_bn_mean.npy", np.asarray(model.head.bn.mean[...]))


def save_checkpoint(path: Path, state) -> None:
    import orbax.checkpoint as ocp

    ckpt = ocp.StandardCheckpointer()
    ckpt.save(path.absolute(), state)  # collective: every process writes its own shards
    ckpt.wait_until_finished()


def restore_checkpoint(path: Path, mesh_spec: str, devices):
    """Restore a checkpoint into the stand-in's state sharded for ``mesh_spec`` (any writer topology)."""
    import jax
    import orbax.checkpoint as ocp

    from spider_jax import mesh as meshes
    from spider_jax.train import sharding as sh

    _, _, init = build_standin()
    abstract = jax.eval_shape(lambda: init)
    shardings = sh.state_shardings(abstract, meshes.make_mesh(mesh_spec, devices), min_bytes=1024)
    restored = ocp.StandardCheckpointer().restore(path.absolute(), sh.with_shardings(abstract, shardings))
    placed = all(x.sharding == s for x, s in zip(jax.tree.leaves(restored), jax.tree.leaves(shardings), strict=True))
    return restored, placed


def checkpoint(out: Path) -> None:
    _setup(8)
    import jax

    devices = jax.devices()
    losses_ref, host_ref, _, _ = run("4x2", devices, steps=4)
    save(out, "checkpoint_ref", losses_ref, host_ref)
    losses_a, _, state_a, _ = run("4x2", devices, steps=2)
    save_checkpoint(out / "ckpt", state_a)
    for spec, devs in (("2x4", devices), ("1x1", devices[:1])):
        restored, placed = restore_checkpoint(out / "ckpt", spec, devs)
        losses_b, host_b, _, _ = run(spec, devs, steps=2, state=restored, first=2)
        save(out, f"checkpoint_{spec}", np.concatenate([losses_a, losses_b]), host_b, placed=placed)


def multiprocess(out: Path, pid: int, port: int) -> None:
    """One of two processes (4 CPU devices each) training on a 4x2 mesh across both, then checkpointing."""
    _setup(4)
    from spider_jax import distributed

    distributed.maybe_initialize(f"127.0.0.1:{port}", 2, pid, timeout_s=60)
    import jax

    assert jax.process_count() == 2 and jax.device_count() == 8, (jax.process_count(), jax.device_count())
    losses, host, state, _ = run("4x2", jax.devices())
    save_checkpoint(out / "mp_ckpt", state)
    if distributed.is_main_process():
        save(out, "multiprocess", losses, host)
    distributed.barrier()
    jax.distributed.shutdown()


def reference(out: Path) -> None:
    """1 process, 1 device, the global batch: STEPS steps, then one more (for the restored 2-process run)."""
    _setup(1)
    import jax

    losses, host, state, _ = run("1x1", jax.devices())
    save(out, "reference", losses, host)
    losses, host, _, _ = run("1x1", jax.devices(), steps=1, state=state, first=STEPS)
    save(out, "reference_next", losses, host)


def restore_multiprocess(out: Path) -> None:
    """The 2-process checkpoint restored in one process on 2x4 and on 1 device, then one more step."""
    _setup(8)
    import jax

    for spec, devs in (("2x4", jax.devices()), ("1x1", jax.devices()[:1])):
        restored, placed = restore_checkpoint(out / "mp_ckpt", spec, devs)
        losses, host, _, _ = run(spec, devs, steps=1, state=restored, first=STEPS)
        save(out, f"restored_{spec}", losses, host, placed=placed)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    mode, out_dir, *rest = sys.argv[1:]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if mode == "multiprocess":
        multiprocess(out_dir, int(rest[0]), int(rest[1]))
    else:
        modes = {f.__name__: f for f in (equivalence, checkpoint, reference, restore_multiprocess)}
        modes[mode](out_dir)
