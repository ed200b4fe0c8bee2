"""The one device mesh of training and inference: :class:`MeshSpec`, :func:`make_mesh`, :func:`data_mesh` and
the batch shardings (floor 1: jax only).

Training uses two axes, ``('data', 'fsdp')`` (:func:`make_mesh`): the batch is split over both, parameters
and optimizer state over ``'fsdp'`` only (:mod:`spider_jax.train.sharding`). Plain data parallelism is
``'Nx1'``, full FSDP (ZeRO-3) ``'1xN'``, hybrid sharding (FSDP inside a host, data parallel across hosts)
``'HOSTSxGPUS'``: devices are laid out row-major and ordered by process, so the minor ``'fsdp'`` axis stays on
one host's fast links. Inference uses the 1-D ``'data'`` mesh of :func:`data_mesh` (weights replicated).

Every mesh has ``AxisType.Auto`` axes (``docs/SCALING.md``): shardings are fixed at the ``jit`` boundary and
the partitioner propagates them through the model, which stays sharding-agnostic.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

DATA_AXIS, FSDP_AXIS = "data", "fsdp"
AXES = (DATA_AXIS, FSDP_AXIS)


@dataclasses.dataclass(frozen=True)
class MeshSpec:
    """``data x fsdp`` mesh shape; ``data = -1`` means "all remaining devices".

    Parsed from the command line: ``'4x2'`` (4-way data, 2-way fsdp), ``'8'`` (data only),
    ``'auto'`` (every device on ``'data'``), ``'autox4'`` or ``'-1x4'`` (4-way fsdp, the rest on data).
    """

    data: int = -1
    fsdp: int = 1

    @classmethod
    def parse(cls, text: str | MeshSpec) -> MeshSpec:
        if isinstance(text, MeshSpec):
            return text
        s = str(text).strip().lower().replace("auto", "-1").replace("×", "x").replace("*", "x")
        if not re.fullmatch(r"-?\d+(x-?\d+)?", s):
            raise ValueError(f"mesh spec {text!r}: expected 'DATA', 'DATAxFSDP' or 'auto' (e.g. '8', '4x2', 'autox2')")
        parts = [int(p) for p in s.split("x")]
        spec = cls(*parts)
        if spec.fsdp < 1 or spec.data == 0 or spec.data < -1:
            raise ValueError(f"mesh spec {text!r}: sizes must be positive ('auto'/-1 allowed for data only)")
        return spec

    def resolve(self, num_devices: int) -> tuple[int, int]:
        """Concrete ``(data, fsdp)`` for ``num_devices`` devices; raises if they do not multiply out."""
        data = num_devices // self.fsdp if self.data == -1 else self.data
        if data * self.fsdp != num_devices:
            raise ValueError(f"mesh {self} needs {data * self.fsdp} devices, but {num_devices} are given")
        return data, self.fsdp

    def __str__(self) -> str:
        return f"{'auto' if self.data == -1 else self.data}x{self.fsdp}"


def make_mesh(spec: MeshSpec | str = "auto", devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A ``('data', 'fsdp')`` mesh with automatic axis types over ``devices`` (default: all, every process).

    Without explicit ``devices``, a single process whose mesh needs fewer devices than it has (``1x1``
    on an 8-GPU host) uses the first ones it needs; several processes must fill the mesh exactly."""
    spec = MeshSpec.parse(spec)
    explicit = devices is not None
    devices = list(jax.devices() if devices is None else devices)
    if not explicit and spec.data != -1 and spec.data * spec.fsdp < len(devices) and jax.process_count() == 1:
        devices = devices[: spec.data * spec.fsdp]
    shape = spec.resolve(len(devices))
    return jax.make_mesh(shape, AXES, axis_types=(AxisType.Auto,) * len(AXES), devices=devices)


def data_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D ``'data'`` mesh over ``devices`` (default: this process's devices) for batched inference.

    Inference is data parallel only: SPIDER's weights (1.3 GB in float32) fit every accelerator, so they
    are replicated and no collective runs inside a forward pass. Across hosts every process takes its own
    share of the pairs (``spider_jax.eval.common.evaluate``) with a mesh over its local devices.
    """
    devices = list(devices if devices is not None else jax.local_devices())
    return Mesh(np.array(devices), (DATA_AXIS,), axis_types=(AxisType.Auto,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (weights at inference, scalars and small leaves in training)."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (example) axis over every device of ``mesh`` (``('data', 'fsdp')`` of a training mesh,
    ``'data'`` of :func:`data_mesh`), other axes whole. A prefix for any batch pytree."""
    names = mesh.axis_names
    return NamedSharding(mesh, PartitionSpec(names if len(names) > 1 else names[0]))
