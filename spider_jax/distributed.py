"""Multi-process start-up (``jax.distributed``), :func:`is_main_process` and :func:`barrier`.

One process per host (GPU: one per host driving all its GPUs; TPU: one per VM). Every process runs the
same program; after :func:`maybe_initialize` ``jax.devices()`` lists the devices of *all* processes, a
mesh over them is global, and each process feeds only its own slice of the batch
(:func:`spider_jax.train.sharding.global_batch`, grain's ``ShardByJaxProcess``).

Where the settings come from, first match wins:

1. arguments (``train.py --coordinator host:port --num_processes N --process_id i``);
2. ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``;
3. a SLURM job step with several tasks (``srun``) or an Open MPI launch (``mpirun``): JAX's own cluster
   detection fills in everything;
4. ``auto=True`` (e.g. ``--distributed auto``): call ``jax.distributed.initialize()`` and let JAX detect
   any cluster it knows (multi-host Cloud TPU slices, GKE, Kubernetes, SLURM, MPI) — detecting a TPU VM
   needs a metadata-server query, so it is not done unasked;
5. none of these: a single process, nothing to do (the same code runs on a laptop).

On CPU the cross-process collectives use gloo (tests: several processes on 127.0.0.1).
"""

from __future__ import annotations

import logging
import os

import jax
import numpy as np

log = logging.getLogger(__name__)


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    return int(value) if value not in (None, "") else None


def _cluster_launch() -> bool:
    """A multi-task SLURM step or an Open MPI launch that JAX's cluster detection understands."""
    slurm = "SLURM_JOB_ID" in os.environ and "SLURM_STEP_NODELIST" in os.environ
    if slurm and (_env_int("SLURM_STEP_NUM_TASKS") or _env_int("SLURM_NTASKS") or 1) > 1:
        return True
    return "OMPI_MCA_orte_hnp_uri" in os.environ and (_env_int("OMPI_COMM_WORLD_SIZE") or 1) > 1


def maybe_initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    local_device_ids: list[int] | None = None,
    auto: bool = False,
    timeout_s: int = 300,
) -> bool:
    """Start ``jax.distributed`` when a multi-process run is asked for; returns whether one is running.

    Must run before anything touches a JAX backend (no ``jax.devices()``, no arrays). Idempotent.
    ``coordinator`` is ``'host:port'`` of process 0, reachable from every process.
    """
    if jax.distributed.is_initialized():
        return True
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    num_processes = num_processes if num_processes is not None else _env_int("JAX_NUM_PROCESSES")
    process_id = process_id if process_id is not None else _env_int("JAX_PROCESS_ID")
    explicit = coordinator is not None or (num_processes or 1) > 1
    if not (explicit or auto or _cluster_launch()):
        return False
    # gloo is the CPU default today; say it so that a changed default cannot break CPU multi-process runs.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
        initialization_timeout=timeout_s,
    )
    log.info(
        "jax.distributed: process %d of %d, %d local / %d global devices",
        jax.process_index(),
        jax.process_count(),
        jax.local_device_count(),
        jax.device_count(),
    )
    return True


def add_arguments(parser) -> None:
    """The multi-host flags shared by ``train.py`` and ``eval.py`` (read by :func:`initialize_from_args`)."""
    parser.add_argument("--coordinator", help="multi-host: host:port of process 0 (or JAX_COORDINATOR_ADDRESS)")
    parser.add_argument("--num-processes", type=int, help="multi-host: number of processes (or JAX_NUM_PROCESSES)")
    parser.add_argument("--process-id", type=int, help="multi-host: this process's index (or JAX_PROCESS_ID)")
    parser.add_argument("--distributed", choices=("auto",), help="auto: let JAX detect the cluster (TPU slices)")


def initialize_from_args(args) -> bool:
    """:func:`maybe_initialize` from the flags of :func:`add_arguments`."""
    return maybe_initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed == "auto")


def is_main_process() -> bool:
    return jax.process_index() == 0


def barrier() -> None:
    """Block until every process gets here (e.g. after process 0 wrote a file the others will read).

    A tiny all-reduce over all devices, so it needs nothing beyond what training uses already.
    """
    if jax.process_count() == 1:
        return
    mesh = jax.make_mesh((jax.device_count(),), ("all",), axis_types=(jax.sharding.AxisType.Auto,))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("all"))
    ones = jax.make_array_from_process_local_data(sharding, np.ones(jax.local_device_count(), np.int32))
    total = jax.jit(lambda x: x.sum(), out_shardings=jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    total(ones).block_until_ready()
