"""Sharding rules of the train state and the sharded ``jit`` of a train step (one GPU → a pod slice, same code).

Mesh: :func:`spider_jax.mesh.make_mesh`, two axes ``('data', 'fsdp')``. The batch is split over both of
them (every device sees a different slice of examples). Parameters and optimizer state are split over
``'fsdp'`` only and replicated over ``'data'`` (:mod:`spider_jax.mesh` for the mesh shapes).

**Automatic axis types, on purpose.** ``jax.make_mesh`` defaults to ``AxisType.Explicit`` in JAX 0.10:
shardings become part of the array types and every contraction whose operands are sharded along the
contracted dimension (any FSDP-sharded conv kernel or einsum weight) must state its ``out_sharding``
or raises ``ShardingTypeError``. SPIDER is a few hundred convs, einsums, gathers and scans written
without sharding annotations, and they are not ours to annotate. With ``AxisType.Auto`` we only fix
the shardings at the boundary — ``jax.jit(in_shardings=…, out_shardings=…)`` — and the partitioner
(Shardy) propagates them through the model and inserts the all-gathers / reduce-scatters / all-reduces.
The model code stays sharding-agnostic, and BatchNorm statistics, losses and gradient norms taken over
the batch axis are *global* reductions (the partitioner turns them into all-reduces), which is what
makes an N-device step equal a one-device step on the global batch. The cost of Auto is that a bad
propagation is silent (at worst an ``Involuntary full rematerialization`` warning); the scaling
benchmark counts the collectives in the compiled HLO to keep an eye on that.

Rules live in :data:`LOGICAL_AXIS_RULES` (logical name → mesh axes) and :func:`leaf_spec` (which
dimension of a parameter leaf is the ``'fsdp'`` one). Typical use, with the trainer's pure
``train_step(state, batch) -> (state, metrics)``::

    mesh = make_mesh(MeshSpec.parse(args.mesh))           # spider_jax.mesh
    shardings = state_shardings(jax.eval_shape(init_state), mesh, shard_frozen=shard_backbone)  # train.py flag
    state = shard_state(init_state(), shardings)          # or orbax restore into with_shardings(...)
    step = jit_step(train_step, shardings, batch_sharding(mesh))
    for local_batch in loader:                            # each process loads its own slice
        state, metrics = step(state, global_batch(local_batch, mesh))
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from spider_jax.mesh import batch_sharding, replicated

# Logical axis name -> mesh axis (or axes, or None = replicated). The only place that maps roles to axes.
LOGICAL_AXIS_RULES: Mapping[str, str | tuple[str, ...] | None] = {
    "batch": ("data", "fsdp"),  # examples: split over every device
    "fsdp": "fsdp",  # the one dimension of a parameter / optimizer leaf that is split
    "replicated": None,
}

# Leaves smaller than this stay replicated: gathering them costs more latency than their memory is worth
# (biases, norms, BatchNorm statistics, optax counters, rng keys). At 1 MiB the large ViT, deep VGG and
# refiner kernels are sharded; everything per-channel and the first VGG layers stay replicated.
MIN_SHARD_BYTES = 1 << 20

# A state leaf whose key path contains one of these names belongs to the frozen (no-gradient) subtree.
FROZEN_KEYS = ("frozen",)


def logical_to_spec(names: Sequence[str | None]) -> P:
    """``PartitionSpec`` for an array whose dimensions have the given logical names (``None`` = replicated)."""
    return P(*(None if n is None else LOGICAL_AXIS_RULES[n] for n in names))


# -- parameter / optimizer-state rule ------------------------------------------------------------------
def leaf_spec(shape: Sequence[int], itemsize: int, fsdp_size: int, *, min_bytes: int = MIN_SHARD_BYTES) -> P:
    """FSDP rule for one array: split its largest dimension divisible by ``fsdp_size`` along ``'fsdp'``.

    Replicated when ``fsdp_size == 1``, for scalars, for arrays under ``min_bytes``, and when no dimension
    divides (ties go to the earliest dimension). Sharding never changes values, only placement, so a leaf
    that cannot be split evenly is simply kept whole.
    """
    shape = tuple(shape)
    if fsdp_size <= 1 or not shape or math.prod(shape) * itemsize < min_bytes:
        return P()
    for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):
        if shape[dim] % fsdp_size == 0:
            names: list[str | None] = [None] * len(shape)
            names[dim] = "fsdp"
            return logical_to_spec(names)
    return P()


def _key_names(path) -> list[str]:
    out = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                out.append(str(getattr(k, attr)))
                break
    return out


def _itemsize(dtype) -> int:
    if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return 8  # a threefry key is two uint32 words
    return np.dtype(dtype).itemsize


def state_shardings(
    abstract_state: Any,
    mesh: Mesh,
    *,
    shard_frozen: bool = False,
    min_bytes: int = MIN_SHARD_BYTES,
    frozen_keys: Iterable[str] = FROZEN_KEYS,
) -> Any:
    """``NamedSharding`` for every leaf of a state pytree (same structure; leaves may be abstract).

    Trainable parameters (a trained backbone's too: ``TrainConfig.train_backbone`` puts it in ``params``),
    optimizer moments and any other large leaf follow :func:`leaf_spec` on the ``'fsdp'`` axis; scalars
    (step, optax ``count``), rng keys and small leaves are replicated — a replicated ``count`` also avoids
    the "incompatible devices" error of an optax counter left on one device. Leaves under a key in
    ``frozen_keys`` (the frozen backbone) are replicated unless ``shard_frozen``: replicated, the backbone
    is gathered never; sharded, it costs 1/fsdp of its memory and one all-gather per use.
    """
    fsdp = mesh.shape["fsdp"]
    frozen_keys = set(frozen_keys)

    def rule(path, leaf):
        shape = getattr(leaf, "shape", ())
        dtype = getattr(leaf, "dtype", None)
        if dtype is None or (not shard_frozen and frozen_keys & set(_key_names(path))):
            return replicated(mesh)
        return NamedSharding(mesh, leaf_spec(shape, _itemsize(dtype), fsdp, min_bytes=min_bytes))

    return jax.tree_util.tree_map_with_path(rule, abstract_state)


def with_shardings(abstract_state: Any, shardings: Any) -> Any:
    """``ShapeDtypeStruct`` tree carrying ``shardings`` — the orbax restore target for a (new) mesh."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract_state, shardings)


def shard_state(state: Any, shardings: Any) -> Any:
    """Place ``state`` (host or device arrays, the same values on every process) on the mesh.

    Never aliases the input: a ``device_put`` onto a sharding replicated over several devices reuses the
    input's device-0 buffer — in JAX 0.10.2 even with ``may_alias=False`` — and the first donated step
    would then delete the caller's array. Device arrays are therefore copied first. With several
    processes each one fills only its own devices' shards from its (identical) copy.
    """
    if jax.process_count() == 1:
        fresh = jax.tree.map(lambda x: x.copy() if isinstance(x, jax.Array) else x, state)
        return jax.device_put(fresh, shardings, may_alias=False)
    return jax.tree.map(_put_global, state, shardings)


def _put_global(x: Any, sharding: NamedSharding) -> jax.Array:
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = _put_global(jax.random.key_data(x), sharding)
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    host = np.asarray(jax.device_get(x))
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


# -- batches -------------------------------------------------------------------------------------------
def global_batch(local_batch: Mapping[str, Any], mesh: Mesh) -> dict[str, jax.Array]:
    """Assemble per-process numpy batches into global arrays sharded along :func:`batch_sharding`.

    Each process passes its own ``[B_local, ...]`` slice; the global batch is ``B_local * process_count``
    examples, process ``p`` owning rows ``[p * B_local, (p + 1) * B_local)``. ``B_local`` must be a
    multiple of the number of devices of this process. Allowed under ``jax.transfer_guard("disallow")``.
    """
    n_local = len(mesh.local_devices)
    for key, value in local_batch.items():
        if np.ndim(value) == 0 or np.shape(value)[0] % n_local:
            raise ValueError(
                f"batch[{key!r}] has shape {np.shape(value)}: its leading axis must be a multiple of the "
                f"{n_local} devices of this process"
            )
    sharding = batch_sharding(mesh)
    # The one intended host->device copy of a step; allowed explicitly so that a training loop can run
    # under jax.transfer_guard("disallow") (with several processes JAX counts this copy as implicit).
    with jax.transfer_guard_host_to_device("allow"):
        return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local_batch.items()}


# -- jit -----------------------------------------------------------------------------------------------
def jit_step(
    step_fn: Callable[[Any, Any], tuple[Any, Any]],
    state_shardings: Any,
    batch_sharding: NamedSharding,
    donate: bool = True,
) -> Callable[[Any, Any], tuple[Any, Any]]:
    """``jax.jit`` of ``step_fn(state, batch) -> (state, metrics)`` with its shardings fixed at the boundary.

    The state comes back in exactly ``state_shardings`` (so the next call needs no resharding and no
    transfer), metrics are replicated (readable on every process), and the input state is donated so
    the update happens in place.
    """
    mesh = batch_sharding.mesh
    return jax.jit(
        step_fn,
        in_shardings=(state_shardings, batch_sharding),
        out_shardings=(state_shardings, replicated(mesh)),
        donate_argnums=(0,) if donate else (),
    )


def per_device_bytes(tree: Any) -> int:
    """Bytes one device holds of a (sharded) pytree of arrays — the max over this process's devices."""
    per_dev: dict[Any, int] = {}
    for x in jax.tree.leaves(tree):
        for shard in x.addressable_shards:
            per_dev[shard.device] = per_dev.get(shard.device, 0) + shard.data.nbytes
    return max(per_dev.values(), default=0)
