"""Lowering for a target without running anything: target devices (a deviceless TPU slice, this host's CPUs or
GPUs), the abstract state and batch, the sharded train step (:func:`lower_train`) and the inference passes
(:func:`lower_infer`, :mod:`spider_jax.inference`), and :func:`compile_program`, the report of the CLI."""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import time
from collections.abc import Sequence
from typing import Any

from spider_jax.aot.analysis import (
    AotError,
    argument_bytes,
    cost,
    count_collectives,
    fits,
    hbm_bytes,
    memory,
    out_of_memory,
)

PROGRAMS = ("train", "infer", "infer-high", "infer-crops")
INSTALL_TPU = 'pip install -e ".[tpu]"'
# Topology prefixes whose chips have two TensorCores run as one device (megacore), as TPU VMs do.
MEGACORE = ("v4", "v5p")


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


def check_policy(precision: str, remat: str) -> None:
    from spider_jax.models import policy

    try:
        policy.validate(precision, remat)
    except ValueError as err:
        raise AotError(f"--precision / --remat: {err}") from None


def train_config(config: str, precision: str | None, remat: str | None, overrides: Sequence[str] = ()):
    """``(cfg, precision, remat)``: ``--config`` with its initialisation paths cleared (nothing is loaded)
    and the policy applied."""
    from spider_jax import configs
    from spider_jax.train.config import apply_overrides

    cfg = apply_overrides(configs.load(config), list(overrides))
    cfg = dataclasses.replace(cfg, init="", init_vgg="")
    precision, remat = precision or cfg.precision, remat or cfg.remat
    check_policy(precision, remat)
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

    from spider_jax import mesh as meshes
    from spider_jax.train import sharding as sh
    from spider_jax.train.optim import make_optimizer
    from spider_jax.train.step import init_state, make_train_step
    from spider_jax.train.trainer import build_model

    mesh = meshes.make_mesh(mesh_spec, devices=devices)
    tx = make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone)
    graphdefs = {}

    def init():
        graphdefs["train"], _, state = init_state(build_model(cfg), cfg, tx)
        return state

    abstract = jax.eval_shape(init)
    shardings = sh.state_shardings(abstract, mesh, shard_frozen=shard_backbone, min_bytes=min_shard_bytes)
    state = sh.with_shardings(abstract, shardings)
    batch_sharding = meshes.batch_sharding(mesh)
    step = sh.jit_step(make_train_step(graphdefs["train"], tx, cfg), shardings, batch_sharding)
    args = (state, abstract_batch(cfg, batch, size, batch_sharding))
    return step.lower(*args), mesh, args


def lower_infer(cfg, devices, mesh_spec: str, batch: int, size, *, precision: str, remat: str, program: str = "infer"):
    """``(lowered, mesh, args)`` of one inference pass of the matcher (:mod:`spider_jax.inference`), weights
    replicated, pairs over ``'data'``: ``infer`` the 512 pass in both orders at ``size``; ``infer-high`` the
    warp refinement at ``size`` (e.g. 1200x1600) seeded by the 512 pass's outputs (its arguments);
    ``infer-crops`` the descriptor heads on ``batch`` crop pairs of ``size`` (one order)."""
    import jax
    import numpy as np
    from flax import nnx

    from spider_jax import inference
    from spider_jax.mesh import MeshSpec, batch_sharding, data_mesh, replicated
    from spider_jax.models.layers import set_bn_mode
    from spider_jax.models.spider import SPIDER
    from spider_jax.preprocess import resized_shape

    spec = MeshSpec.parse(mesh_spec)
    if spec.fsdp != 1:
        raise AotError(f"--mesh {mesh_spec}: inference is data parallel only (weights replicated): use Nx1 or auto")
    data, _ = spec.resolve(len(devices))
    mesh = data_mesh(devices[:data])
    check_policy(precision, remat)

    def build():
        from spider_jax.models.policy import apply_policy

        model = SPIDER(cfg.model, rngs=nnx.Rngs(0))
        set_bn_mode(model, "official")
        model.head_group = data  # as inference.place_model sets it
        return apply_policy(model, precision=precision, remat=remat)

    model = nnx.eval_shape(build)
    graphdef, state = nnx.split(model)
    weights, pairs = replicated(mesh), batch_sharding(mesh)
    state = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=weights), state)

    def images(hw):
        return jax.ShapeDtypeStruct((batch, *hw, 3), np.float32, sharding=pairs)

    def split(tree):
        return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=pairs), tree)

    def low(state, img0, img1):
        return inference.low_pass(nnx.merge(graphdef, state), img0, img1)

    if program == "infer":
        fn, args = low, (state, images(size), images(size))
    elif program == "infer-high":
        coarse = images(resized_shape(*size, 512))  # the matcher's coarse size of these images
        low_out = split(jax.eval_shape(low, state, coarse, coarse))

        def fn(state, img0, img1, low_out):
            return inference.high_pass(nnx.merge(graphdef, state), img0, img1, low_out)

        args = (state, images(size), images(size), low_out)
    else:

        def fn(state, img0, img1):
            return inference.crop_pass(nnx.merge(graphdef, state), img0, img1)

        args = (state, images(size), images(size))
    in_shardings = (weights,) + (pairs,) * (len(args) - 1)
    options = inference.compiler_options(model, devices[0].platform)  # as the matcher compiles it there
    jitted = jax.jit(fn, in_shardings=in_shardings, out_shardings=pairs, compiler_options=options)
    return jitted.lower(*args), mesh, args


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[x×](\d+)", text.strip().lower())
    if not m:
        raise AotError(f"--size {text!r}: expected HxW, e.g. 384x512")
    h, w = int(m.group(1)), int(m.group(2))
    if h % 16 or w % 16:
        raise AotError(f"--size {text}: height and width must be multiples of 16")
    return h, w


@dataclasses.dataclass(frozen=True)
class CompileOptions:
    """One compile of the CLI (``python -m spider_jax.aot --help``): ``program`` of ``config`` for ``target``
    at ``size`` (``HxW``) with ``batch`` global pairs on ``mesh``; ``precision`` / ``remat`` default to the
    config's; ``devices``: the first ``N`` devices of the target; ``shard_backbone`` / ``min_shard_bytes``:
    the train state's sharding (:func:`spider_jax.train.sharding.state_shardings`); ``overrides``: config
    overrides, ``key=value``."""

    program: str
    config: str
    target: str
    size: str = "384x512"
    batch: int = 1
    mesh: str = "auto"
    precision: str | None = None
    remat: str | None = None
    devices: int | None = None
    shard_backbone: bool = False
    min_shard_bytes: int | None = None
    overrides: Sequence[str] = ()


def _lower(opts: CompileOptions, cfg, devs, hw, precision: str, remat: str):
    """``(lowered, mesh, args)`` of ``opts.program`` after checking the batch against the devices."""
    from spider_jax.mesh import MeshSpec
    from spider_jax.train import sharding as sh

    program, batch = opts.program, opts.batch
    n = len(devs) if program == "train" else MeshSpec.parse(opts.mesh).resolve(len(devs))[0]
    if batch < 1 or batch % n:
        raise AotError(f"--batch {batch}: the global batch must be a positive multiple of the {n} devices")
    if program == "train" and batch % (n * cfg.grad_accum):
        raise AotError(f"--batch {batch} in grad_accum={cfg.grad_accum} micro-batches does not split over {n} devices")
    if program == "train":
        min_bytes = sh.MIN_SHARD_BYTES if opts.min_shard_bytes is None else opts.min_shard_bytes
        kw = {"shard_backbone": opts.shard_backbone, "min_shard_bytes": min_bytes}
        return lower_train(cfg, devs, opts.mesh, batch, hw, **kw)
    return lower_infer(cfg, devs, opts.mesh, batch, hw, precision=precision, remat=remat, program=program)


def _read_out(lowered, args) -> dict:
    """Compile ``lowered``: per-device memory, cost and collectives, or what is known of an out-of-memory
    refusal (arguments from their shardings, temporaries from the compiler's message)."""
    try:
        compiled = lowered.compile()
    except Exception as err:  # noqa: BLE001 - the TPU compiler refuses a program that does not fit its HBM
        error = out_of_memory(err)
        if error is None:
            raise
        per_device = {"argument": argument_bytes(args), "temp": error["temp"], "output": None, "alias": None}
        per_device["total"] = per_device["argument"] + per_device["temp"]
        return {"per_device": per_device, "flops": None, "bytes_accessed": None, "comm": None, "error": error}
    flops, bytes_accessed = cost(compiled)
    comm = count_collectives(compiled.as_text())
    return {
        "per_device": memory(compiled),
        "flops": flops,
        "bytes_accessed": bytes_accessed,
        "comm": comm,
        "error": None,
    }


def compile_program(opts: CompileOptions) -> dict[str, Any]:
    """Compile ``opts.program`` for ``opts.target`` and return the report (:mod:`spider_jax.aot`'s docstring;
    the CLI prints it)."""
    if opts.program not in PROGRAMS:
        raise AotError(f"--program {opts.program!r}: expected one of {PROGRAMS}")
    hw = parse_size(opts.size)
    devs = target_devices(opts.target, opts.devices)
    cfg, precision, remat = train_config(opts.config, opts.precision, opts.remat, opts.overrides)
    t0 = time.perf_counter()
    lowered, grid, args = _lower(opts, cfg, devs, hw, precision, remat)
    out = _read_out(lowered, args)
    compile_s = time.perf_counter() - t0
    kind = devs[0].device_kind
    hbm = hbm_bytes(kind)
    per_device, comm, error = out["per_device"], out["comm"], out["error"]
    report = {
        "program": opts.program,
        "config": opts.config,
        "target": opts.target,
        "mesh": "x".join(str(v) for v in grid.shape.values()),
        "devices": len(grid.devices.flat),
        "device_kind": kind,
        "batch": opts.batch,
        "size": f"{hw[0]}x{hw[1]}",
        "precision": precision,
        "remat": remat,
        "grad_accum": cfg.grad_accum if opts.program == "train" else None,
        "overrides": list(opts.overrides),
        "shard_backbone": opts.shard_backbone,
        "per_device_bytes": per_device,
        "hbm_bytes": hbm,
        "fits": False if error else fits(per_device["total"], hbm),
        "headroom": None if hbm is None else round(1 - per_device["total"] / hbm, 4),
        "flops": out["flops"],
        "bytes_accessed": out["bytes_accessed"],
        "collectives": None if comm is None else {k: v["count"] for k, v in comm.items()},
        "collective_bytes": None if comm is None else {k: v["bytes"] for k, v in comm.items()},
        "compile_s": round(compile_s, 2),
    }
    if error is not None:
        report["out_of_memory"] = error
    return report
