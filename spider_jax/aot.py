"""Compile a train step or the inference pass ahead of time, without running it, and report its memory.

    python -m spider_jax.aot --program train --config warp_head --size 384x512 --batch 32 --target tpu:v5e:2x4
    python -m spider_jax.aot --program infer --config warp_head --batch 4 --target tpu:v5e:2x2 --devices 1
    python -m spider_jax.aot --program train --config warp_head_tiny --size 64x64 --batch 8 --target cpu --cpu-devices 8

prints one JSON object: the per-device bytes XLA plans for (``argument``, ``temp``, ``output``, ``alias``
and ``total = argument + output - alias + temp``, from ``compiled.memory_analysis()``), the chip's HBM
(:data:`HBM_BYTES`), ``fits`` and ``headroom``, XLA's ``flops`` / ``bytes_accessed`` estimates
(``cost_analysis()``; on TPU they undercount convolutions, do not use them for MFU), the count of each
collective in the optimised HLO (:func:`count_collectives`; static counts: one inside the scanned
ViT/decoder blocks runs once per block), ``compile_s`` and the settings used.

Targets:

* ``tpu:<topology>`` (``tpu:v5e:2x4``, ``tpu:v4:2x2x1``, ``tpu:v5p:2x2x1``, ``tpu:v6e:2x2``): a *deviceless*
  compile for that TPU slice on this (CPU) host. Needs ``libtpu`` (``pip install -e ".[tpu]"``, pinned to
  the jax pin); no TPU is attached. Topology names must cover whole hosts (``v5e:2x2`` is the smallest
  v5e one); ``--devices N`` compiles for the first ``N`` chips of it (e.g. one chip). v4 and v5p are laid
  out as megacore chips (one device per chip), as TPU VMs run them.
* ``cpu`` (``--cpu-devices N`` fakes ``N`` host devices: the tests' 8-device meshes), ``gpu`` (the GPUs
  attached to this host).

``--program train``: :func:`spider_jax.train.step.make_train_step` of ``--config``, its state sharded by
:func:`spider_jax.train.sharding.state_shardings` over ``--mesh`` (``DATAxFSDP``, as ``train.py``) and
donated, ``--batch`` global pairs (symmetrised to ``2 x batch`` ordered pairs in the step) split over
every device. ``--program infer``: the matcher's symmetric 512 pass (``spider_jax.api._low_pass``: both
orders, dense warps, descriptors) on ``--batch`` pairs split over a 1-D ``'data'`` mesh, the weights
replicated; ``infer-high`` its ``res='high'`` warp refinement at ``--size`` (e.g. 1200x1600, seeded by
the 512 pass's outputs) and ``infer-crops`` the descriptor heads on ``--batch`` crop pairs of ``--size``
(384x512), the two other passes of ``res='high'``. Nothing is allocated: the model, state and batch
are abstract (``jax.eval_shape``).

``--precision`` / ``--remat``: the training policy (``TrainConfig.precision`` / ``.remat``; for
``infer`` ``spider_jax.models.policy.apply_policy``). Defaults: the config's own settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import re
import sys
import time
from collections.abc import Sequence
from typing import Any

PROGRAMS = ("train", "infer", "infer-high", "infer-crops")
INSTALL_TPU = 'pip install -e ".[tpu]"'

GiB = 1 << 30
# Per-chip HBM by ``device.device_kind`` (Cloud TPU system-architecture pages; NVIDIA's data sheets). A
# deviceless TPU topology does not report its memory, so this table is what ``fits`` is judged against.
HBM_BYTES: dict[str, int] = {
    "TPU v4": 32 * GiB,
    "TPU v5 lite": 16 * GiB,  # v5e
    "TPU v5": 95 * GiB,  # v5p
    "TPU v6 lite": 32 * GiB,  # v6e (Trillium)
    "NVIDIA H100 80GB HBM3": 80 * GiB,
    "NVIDIA H100": 80 * GiB,
    "NVIDIA H200": 141 * 10**9,
}
# Topology prefixes whose chips have two TensorCores run as one device (megacore), as TPU VMs do.
MEGACORE = ("v4", "v5p")

COLLECTIVES = ("all-gather", "reduce-scatter", "all-reduce", "collective-permute", "all-to-all")
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "bf16": 2, "f16": 2, "s16": 2, "u16": 2, "f32": 4, "s32": 4, "u32": 4}
_DTYPE_BYTES.update({"f64": 8, "s64": 8, "u64": 8})
_OP = re.compile(r"=\s*(\(?[^=]*?\)?)\s+(" + "|".join(COLLECTIVES) + r")(-start)?\(")
_SHAPE = re.compile(r"(\w+)\[([\d,]*)\]")


class AotError(RuntimeError):
    """A setting this tool cannot compile (bad target, topology, mesh, batch; libtpu missing)."""


# ----------------------------------------------------------------------------------------------------------
# HLO and memory read-outs
# ----------------------------------------------------------------------------------------------------------


def count_collectives(hlo_text: str) -> dict[str, dict[str, int]]:
    """``{op: {'count': n, 'bytes': result bytes}}`` of the collectives in an HLO module's text (an async
    ``*-start`` counts once, its ``*-done`` not)."""
    out = {op: {"count": 0, "bytes": 0} for op in COLLECTIVES}
    for line in hlo_text.splitlines():
        m = _OP.search(line)
        if not m:
            continue
        result, op = m.group(1), m.group(2)
        out[op]["count"] += 1
        for dtype, dims in _SHAPE.findall(result):
            n = 1
            for d in dims.split(","):
                if d:
                    n *= int(d)
            out[op]["bytes"] += n * _DTYPE_BYTES.get(dtype, 4)
    return out


def hbm_bytes(device_kind: str) -> int | None:
    """Per-chip HBM of a ``device_kind`` from :data:`HBM_BYTES` (``None`` when unknown, e.g. a CPU)."""
    if device_kind in HBM_BYTES:
        return HBM_BYTES[device_kind]
    for kind, n in HBM_BYTES.items():  # GPU names carry suffixes ("NVIDIA H100 80GB HBM3", "... PCIe")
        if kind.startswith("NVIDIA") and device_kind.startswith(kind):
            return n
    return None


def fits(total: int, hbm: int | None) -> bool | None:
    """Whether ``total`` per-device bytes fit ``hbm`` (``None`` when the memory is unknown)."""
    return None if hbm is None else total <= hbm


def memory(compiled) -> dict[str, int]:
    """Per-device bytes of a compiled executable (``memory_analysis()``); ``total`` is the peak XLA plans
    for: arguments + outputs − outputs aliased to donated arguments + temporaries."""
    mem = compiled.memory_analysis()
    if mem is None:
        raise AotError("this backend gives no memory analysis for the compiled program")
    out = {
        "argument": int(mem.argument_size_in_bytes),
        "temp": int(mem.temp_size_in_bytes),
        "output": int(mem.output_size_in_bytes),
        "alias": int(mem.alias_size_in_bytes),
    }
    out["total"] = out["argument"] + out["output"] - out["alias"] + out["temp"]
    out["code"] = int(getattr(mem, "generated_code_size_in_bytes", 0) or 0)
    return out


_OOM = re.compile(r"HLO temporaries \(([\d.]+)([KMGT]?)\) exceeds available HBM \(([\d.]+)([KMGT]?)\)")
_UNIT = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}


def out_of_memory(err: BaseException) -> dict | None:
    """``{'temp', 'available', 'message'}`` when ``err`` is the TPU compiler's refusal of a program whose
    temporaries exceed the chip's HBM (``RESOURCE_EXHAUSTED: Ran out of memory on HBM ...``), else ``None``."""
    text = str(err)
    if "RESOURCE_EXHAUSTED" not in text and "Ran out of memory" not in text:
        return None
    m = _OOM.search(text)
    first = text.strip().splitlines()[0][:400]
    if m is None:
        return {"temp": None, "available": None, "message": first}
    temp, available = (round(float(m.group(i)) * _UNIT[m.group(i + 1)]) for i in (1, 3))
    return {"temp": temp, "available": available, "message": first}


def argument_bytes(args) -> int:
    """Bytes one device holds of abstract arguments (``ShapeDtypeStruct``\\ s with shardings): the max over
    devices of the sum of each leaf's shard."""
    import jax
    import numpy as np

    per_device: dict = {}
    for leaf in jax.tree.leaves(args):
        itemsize = 8 if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key) else np.dtype(leaf.dtype).itemsize
        for device, index in leaf.sharding.devices_indices_map(leaf.shape).items():
            n = 1
            for sl, dim in zip(index, leaf.shape):
                start, stop, _ = sl.indices(dim)
                n *= stop - start
            per_device[device] = per_device.get(device, 0) + n * itemsize
    return max(per_device.values(), default=0)


def cost(compiled) -> tuple[float | None, float | None]:
    """``(flops, bytes_accessed)`` of XLA's cost analysis (``None`` where the backend gives none)."""
    try:
        c = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - an estimate; some backends do not implement it
        return None, None
    if isinstance(c, list | tuple):
        c = c[0] if c else {}
    c = c or {}
    return c.get("flops"), c.get("bytes accessed")


# ----------------------------------------------------------------------------------------------------------
# Targets
# ----------------------------------------------------------------------------------------------------------


def has_libtpu() -> bool:
    return importlib.util.find_spec("libtpu") is not None


def tpu_devices(topology: str) -> list:
    """The devices of a TPU slice ``topology`` (``'v5e:2x4'``), compiled for without a TPU attached."""
    if not has_libtpu():
        raise AotError(f"compiling for a TPU needs libtpu, which is not installed: {INSTALL_TPU}")
    os.environ.setdefault("TPU_ACCELERATOR_TYPE", "v5litepod-8")  # quiets libtpu; the topology decides
    os.environ.setdefault("TPU_WORKER_HOSTNAMES", "localhost")
    os.environ.setdefault("ALLOW_MULTIPLE_LIBTPU_LOAD", "1")  # compile-only processes may run side by side
    from jax.experimental import topologies

    kwargs = {"chip_config_name": "megacore"} if topology.split(":")[0] in MEGACORE else {}
    try:
        return list(topologies.get_topology_desc(topology_name=topology, platform="tpu", **kwargs).devices)
    except Exception as err:  # noqa: BLE001 - libtpu raises several kinds
        raise AotError(
            f"unknown or unsupported TPU topology {topology!r} ({str(err).strip().splitlines()[0]}); topology "
            "names cover whole hosts, e.g. v5e:2x2, v5e:2x4, v5e:4x4, v4:2x2x1, v5p:2x2x1, v6e:2x2"
        ) from None


def target_devices(target: str, n: int | None = None) -> list:
    """Devices of ``target`` (``'cpu'``, ``'gpu'``, ``'tpu:<topology>'``), the first ``n`` if given."""
    import jax

    if target.startswith("tpu:"):
        devices = tpu_devices(target[4:])
    elif target in ("cpu", "gpu"):
        try:
            devices = jax.devices(target)
        except RuntimeError as err:
            raise AotError(f"target {target!r}: no {target.upper()} backend on this host ({err})") from None
    else:
        raise AotError(f"target {target!r}: expected 'cpu', 'gpu' or 'tpu:<topology>' (e.g. tpu:v5e:2x4)")
    if n is not None:
        if not 1 <= n <= len(devices):
            raise AotError(f"--devices {n}: target {target!r} has {len(devices)} devices")
        devices = devices[:n]
    return devices


# ----------------------------------------------------------------------------------------------------------
# Programs
# ----------------------------------------------------------------------------------------------------------


def _check_policy(precision: str, remat: str) -> None:
    from spider_jax.models import policy

    try:
        policy.validate(precision, remat)
    except ValueError as err:
        raise AotError(f"--precision / --remat: {err}") from None


def train_config(config: str, precision: str | None, remat: str | None, overrides: Sequence[str] = ()):
    """``(cfg, precision, remat)``: ``--config`` with its initialisation paths cleared (nothing is loaded)
    and the policy applied."""
    from spider_jax.train.config import apply_overrides, load_config

    cfg = apply_overrides(load_config(config), list(overrides))
    cfg = dataclasses.replace(cfg, init="", init_vgg="")
    precision, remat = precision or cfg.precision, remat or cfg.remat
    _check_policy(precision, remat)
    return dataclasses.replace(cfg, precision=precision, remat=remat), precision, remat


def abstract_batch(cfg, batch: int, size: tuple[int, int], sharding) -> dict:
    """``ShapeDtypeStruct``\\ s of one global training batch (:mod:`spider_jax.data.schema`)."""
    import jax
    import numpy as np

    from spider_jax.data.schema import EXAMPLE_SPEC

    h, w = size
    sizes = {"H": h, "W": w, "N": cfg.data.n_corres}
    out = {}
    for key, (shape, dtype) in EXAMPLE_SPEC.items():
        dims = (batch, *(sizes[s] if isinstance(s, str) else s for s in shape))
        out[key] = jax.ShapeDtypeStruct(dims, np.dtype(dtype), sharding=sharding)
    return out


def lower_train(cfg, devices, mesh_spec: str, batch: int, size, *, shard_backbone: bool, min_shard_bytes: int):
    """``(lowered, mesh_shape)`` of the sharded, donated train step on abstract state and batch."""
    import jax

    from spider_jax.train import sharding as sh
    from spider_jax.train.optim import make_optimizer
    from spider_jax.train.step import init_state, make_train_step
    from spider_jax.train.trainer import build_model

    mesh = sh.make_mesh(mesh_spec, devices=devices)
    tx = make_optimizer(cfg.optim, cfg.steps)
    graphdefs = {}

    def init():
        graphdefs["train"], _, state = init_state(build_model(cfg), cfg, tx)
        return state

    abstract = jax.eval_shape(init)
    shardings = sh.state_shardings(abstract, mesh, shard_frozen=shard_backbone, min_bytes=min_shard_bytes)
    state = sh.with_shardings(abstract, shardings)
    batch_sharding = sh.batch_sharding(mesh)
    step = sh.jit_step(make_train_step(graphdefs["train"], tx, cfg), shardings, batch_sharding)
    args = (state, abstract_batch(cfg, batch, size, batch_sharding))
    return step.lower(*args), mesh, args


def low_size(size: tuple[int, int], long_side: int = 512, patch: int = 16) -> tuple[int, int]:
    """The matcher's coarse size of an image of ``size`` (long side to 512, each side floored to 16)."""
    scale = long_side / max(size)
    return tuple(max(patch, int(round(s * scale)) // patch * patch) for s in size)


def lower_infer(cfg, devices, mesh_spec: str, batch: int, size, *, precision: str, remat: str, program: str = "infer"):
    """``(lowered, mesh, args)`` of one inference pass of the matcher (``spider_jax.api``), weights
    replicated, pairs over ``'data'``: ``infer`` the symmetric 512 pass at ``size``; ``infer-high`` the
    warp refinement at ``size`` (e.g. 1200x1600) seeded by the 512 pass's outputs (its arguments);
    ``infer-crops`` the descriptor heads on ``batch`` crop pairs of ``size`` (one order)."""
    import jax
    import numpy as np
    from flax import nnx
    from jax.sharding import NamedSharding, PartitionSpec

    from spider_jax.api import DATA_AXIS, _crop_pass, _high_pass, _low_pass, data_mesh
    from spider_jax.models.layers import set_bn_mode
    from spider_jax.models.spider import SPIDER
    from spider_jax.train.sharding import MeshSpec

    spec = MeshSpec.parse(mesh_spec)
    if spec.fsdp != 1:
        raise AotError(f"--mesh {mesh_spec}: inference is data parallel only (weights replicated): use Nx1 or auto")
    data, _ = spec.resolve(len(devices))
    mesh = data_mesh(devices[:data])
    _check_policy(precision, remat)

    def build():
        from spider_jax.models.policy import apply_policy

        model = SPIDER(cfg.model, rngs=nnx.Rngs(0))
        set_bn_mode(model, "official")
        model.head_group = data  # as SpiderMatcher(mesh=...) sets it
        return apply_policy(model, precision=precision, remat=remat)

    model = nnx.eval_shape(build)
    graphdef, state = nnx.split(model)
    weights = NamedSharding(mesh, PartitionSpec())
    pairs = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    state = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=weights), state)

    def images(hw):
        return jax.ShapeDtypeStruct((batch, *hw, 3), np.float32, sharding=pairs)

    def split(tree):
        return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=pairs), tree)

    def low(state, img0, img1):
        return _low_pass(nnx.merge(graphdef, state), img0, img1)

    if program == "infer":
        fn, args = low, (state, images(size), images(size))
    elif program == "infer-high":
        coarse = images(low_size(size))
        low_out = split(jax.eval_shape(low, state, coarse, coarse))

        def fn(state, img0, img1, low_out):
            return _high_pass(nnx.merge(graphdef, state), img0, img1, low_out)

        args = (state, images(size), images(size), low_out)
    else:

        def fn(state, img0, img1):
            return _crop_pass(nnx.merge(graphdef, state), img0, img1)

        args = (state, images(size), images(size))
    in_shardings = (weights,) + (pairs,) * (len(args) - 1)
    jitted = jax.jit(fn, in_shardings=in_shardings, out_shardings=pairs)
    return jitted.lower(*args), mesh, args


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[x×](\d+)", text.strip().lower())
    if not m:
        raise AotError(f"--size {text!r}: expected HxW, e.g. 384x512")
    h, w = int(m.group(1)), int(m.group(2))
    if h % 16 or w % 16:
        raise AotError(f"--size {text}: height and width must be multiples of 16")
    return h, w


def compile_program(
    program: str,
    config: str,
    target: str,
    *,
    size: str = "384x512",
    batch: int = 1,
    mesh: str = "auto",
    precision: str | None = None,
    remat: str | None = None,
    devices: int | None = None,
    shard_backbone: bool = False,
    min_shard_bytes: int | None = None,
    overrides: Sequence[str] = (),
) -> dict[str, Any]:
    """Compile ``program`` for ``target`` and return the report (module docstring; the CLI prints it)."""
    from spider_jax.train import sharding as sh

    if program not in PROGRAMS:
        raise AotError(f"--program {program!r}: expected one of {PROGRAMS}")
    hw = parse_size(size)
    devs = target_devices(target, devices)
    cfg, precision, remat = train_config(config, precision, remat, overrides)
    n = len(devs) if program == "train" else sh.MeshSpec.parse(mesh).resolve(len(devs))[0]
    if batch < 1 or batch % n:
        raise AotError(f"--batch {batch}: the global batch must be a positive multiple of the {n} devices")
    if program == "train" and batch % (n * cfg.grad_accum):
        raise AotError(f"--batch {batch} in grad_accum={cfg.grad_accum} micro-batches does not split over {n} devices")
    t0 = time.perf_counter()
    if program == "train":
        min_bytes = sh.MIN_SHARD_BYTES if min_shard_bytes is None else min_shard_bytes
        lowered, grid, args = lower_train(
            cfg, devs, mesh, batch, hw, shard_backbone=shard_backbone, min_shard_bytes=min_bytes
        )
    else:
        lowered, grid, args = lower_infer(cfg, devs, mesh, batch, hw, precision=precision, remat=remat, program=program)
    error = None
    try:
        compiled = lowered.compile()
    except Exception as err:  # noqa: BLE001 - the TPU compiler refuses a program that does not fit its HBM
        error = out_of_memory(err)
        if error is None:
            raise
    compile_s = time.perf_counter() - t0
    kind = devs[0].device_kind
    hbm = hbm_bytes(kind)
    if error is None:
        per_device = memory(compiled)
        flops, bytes_accessed = cost(compiled)
        comm = count_collectives(compiled.as_text())
    else:  # arguments from their shardings, temporaries from the compiler's message; nothing else is known
        per_device = {"argument": argument_bytes(args), "temp": error["temp"], "output": None, "alias": None}
        per_device["total"] = per_device["argument"] + per_device["temp"]
        flops = bytes_accessed = comm = None
    report = {
        "program": program,
        "config": config,
        "target": target,
        "mesh": "x".join(str(v) for v in grid.shape.values()),
        "devices": len(grid.devices.flat),
        "device_kind": kind,
        "batch": batch,
        "size": f"{hw[0]}x{hw[1]}",
        "precision": precision,
        "remat": remat,
        "grad_accum": cfg.grad_accum if program == "train" else None,
        "overrides": list(overrides),
        "shard_backbone": shard_backbone,
        "per_device_bytes": per_device,
        "hbm_bytes": hbm,
        "fits": False if error else fits(per_device["total"], hbm),
        "headroom": None if hbm is None else round(1 - per_device["total"] / hbm, 4),
        "flops": flops,
        "bytes_accessed": bytes_accessed,
        "collectives": None if comm is None else {k: v["count"] for k, v in comm.items()},
        "collective_bytes": None if comm is None else {k: v["bytes"] for k, v in comm.items()},
        "compile_s": round(compile_s, 2),
    }
    if error is not None:
        report["out_of_memory"] = error
    return report


# ----------------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------------


def parser() -> argparse.ArgumentParser:
    from spider_jax.models.policy import PRECISIONS, REMATS

    p = argparse.ArgumentParser(
        prog="python -m spider_jax.aot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--program", choices=PROGRAMS, default="train")
    p.add_argument("--config", required=True, help="config name in spider_jax/configs/ or a path to a .py file")
    p.add_argument("--target", required=True, help="cpu, gpu, or tpu:<topology> (e.g. tpu:v5e:2x4)")
    p.add_argument("--size", default="384x512", help="image size HxW (multiples of 16)")
    p.add_argument("--batch", type=int, default=1, help="global batch in pairs (a multiple of the devices)")
    p.add_argument("--mesh", default="auto", help="data x fsdp, as train.py (infer: data only)")
    p.add_argument("--precision", choices=PRECISIONS, help="default: the config's")
    p.add_argument("--remat", choices=REMATS, help="default: the config's")
    p.add_argument("--devices", type=int, help="use the first N devices of the target")
    p.add_argument("--cpu-devices", type=int, help="fake this many host devices (target cpu)")
    p.add_argument("--shard-backbone", action="store_true", help="FSDP-shard the frozen backbone too")
    p.add_argument("--min-shard-bytes", type=int, help="leaves below this stay replicated (default 1 MiB)")
    p.add_argument("--out", help="also append the JSON object as one line to this file")
    p.add_argument("overrides", nargs="*", help="config overrides, key=value (as train.py)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    if args.cpu_devices:
        if args.target != "cpu":
            print("error: --cpu-devices is for --target cpu", file=sys.stderr)
            return 2
        os.environ["XLA_FLAGS"] = (
            f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={args.cpu_devices}"
        )
    if args.target.startswith("tpu:"):
        os.environ.setdefault("JAX_PLATFORMS", "cpu")  # compile only: never look for an attached TPU
    try:
        report = compile_program(
            args.program,
            args.config,
            args.target,
            size=args.size,
            batch=args.batch,
            mesh=args.mesh,
            precision=args.precision,
            remat=args.remat,
            devices=args.devices,
            shard_backbone=args.shard_backbone,
            min_shard_bytes=args.min_shard_bytes,
            overrides=args.overrides,
        )
    except AotError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    line = json.dumps(report)
    print(line)
    if args.out:
        with open(args.out, "a") as f:
            f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
