"""Scaling shape of one sharded train step versus device count: pairs/s, per-device memory, collectives.

    PYTHONPATH=. python bench/scaling_bench.py                     # 8 fake CPU devices, meshes Nx1 and 1xN
    PYTHONPATH=. python bench/scaling_bench.py --fake-cpu-devices 0 --devices 1,2,4,8   # the real GPUs/TPUs

On fake CPU devices every "device" shares the same cores, so pairs/s shows the *overhead* of sharding
(collectives, smaller per-device ops), not a speed-up; memory per device and the collective counts are
what carry over to accelerators. Weak scaling: ``--pairs-per-device`` pairs per device, so the global
batch grows with the mesh.

Per configuration the compiled step is inspected: ``memory_analysis()`` (arguments + outputs + temporaries
− donated aliases = the per-device peak XLA plans for), the bytes of the train state one device holds,
and the collectives in the optimised HLO (``all-gather``, ``reduce-scatter``, ``all-reduce``,
``collective-permute``, ``all-to-all``) with the bytes they produce. Counts are static: a collective inside
a ``while`` (the scanned ViT blocks) is counted once but runs once per block.

The step is the real warp-head ``train_step`` (``spider_jax.train.step``, tiny config, synthetic pairs;
``--model auto`` or ``real``) or the stand-in of :mod:`spider_jax.testing.workloads` (``--model standin``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from spider_jax.aot.analysis import COLLECTIVES, count_collectives  # stdlib-only import: jax is not initialised yet

ROOT = Path(__file__).resolve().parents[1]


def _setup(fake_devices: int) -> None:
    if fake_devices:
        os.environ["XLA_FLAGS"] = (
            f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={fake_devices}"
        )
        os.environ["JAX_PLATFORMS"] = "cpu"
    sys.path.insert(0, str(ROOT))


def _workload(model: str, pairs: int, size: int):
    """``(name, train_step, state, numpy batch of `pairs` pairs)``."""
    from spider_jax.testing import workloads as w

    if model in ("auto", "real"):
        train_step, state, batches = w.build_real(batch_size=pairs, size_hw=(size, size), steps=1)
        return "warp_head (tiny config)", train_step, state, batches[0]
    graphdef, tx, state = w.build_standin()
    return "stand-in", w.standin_train_step(graphdef, tx), state, w.standin_batch(0, n=pairs, hw=size)


def measure(train_step, state, batch, mesh_spec: str, devices, *, steps: int, shard_frozen: bool, min_bytes: int):
    import jax

    from spider_jax import mesh as meshes
    from spider_jax.train import sharding as sh

    mesh = meshes.make_mesh(mesh_spec, devices)
    shardings = sh.state_shardings(jax.eval_shape(lambda: state), mesh, shard_frozen=shard_frozen, min_bytes=min_bytes)
    placed = sh.shard_state(state, shardings)
    gb = sh.global_batch(batch, mesh)
    step = sh.jit_step(train_step, shardings, meshes.batch_sharding(mesh))
    t0 = time.perf_counter()
    compiled = step.lower(placed, gb).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    peak = None
    if mem is not None:
        peak = mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes - mem.alias_size_in_bytes
    comm = count_collectives(compiled.as_text())
    state_bytes = sh.per_device_bytes(placed)
    placed, metrics = compiled(placed, gb)  # warm-up
    jax.block_until_ready(metrics)
    t0 = time.perf_counter()
    for _ in range(steps):
        placed, metrics = compiled(placed, gb)
    jax.block_until_ready((placed, metrics))
    dt = (time.perf_counter() - t0) / steps
    n_pairs = next(iter(batch.values())).shape[0]
    return {
        "mesh": f"{mesh.shape['data']}x{mesh.shape['fsdp']}",
        "devices": len(devices),
        "global_pairs": n_pairs,
        "step_s": dt,
        "pairs_per_s": n_pairs / dt,
        "compile_s": compile_s,
        "state_bytes_per_device": state_bytes,
        "peak_bytes_per_device": peak,
        "temp_bytes_per_device": None if mem is None else mem.temp_size_in_bytes,
        "collectives": comm,
        "loss": float(jax.device_get(metrics["loss"])),
    }


def _row(r) -> str:
    c = r["collectives"]
    comm = " ".join(f"{c[k]['count']:3d}" for k in COLLECTIVES)
    mb = 1 / (1 << 20)
    peak = "-" if r["peak_bytes_per_device"] is None else f"{r['peak_bytes_per_device'] * mb:8.1f}"
    return (
        f"{r['mesh']:>5s} {r['devices']:3d} {r['global_pairs']:5d} {r['pairs_per_s']:8.2f} {r['step_s']:7.3f} "
        f"{r['state_bytes_per_device'] * mb:8.2f} {peak:>8s}   {comm}"
    )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fake-cpu-devices", type=int, default=8, help="0 = use the real devices of this platform")
    ap.add_argument("--devices", default="1,2,4,8", help="device counts to try")
    ap.add_argument("--layouts", default="data,fsdp", help="'data' = Nx1 mesh, 'fsdp' = 1xN, 'hybrid' = N/2x2")
    ap.add_argument("--model", choices=("auto", "real", "standin"), default="auto")
    ap.add_argument("--pairs-per-device", type=int, default=1)
    ap.add_argument("--size", type=int, default=64, help="square image size (multiple of 16)")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--shard-frozen", action="store_true", help="FSDP-shard the frozen backbone too")
    ap.add_argument("--min-bytes", type=int, default=4096, help="leaves below this stay replicated")
    ap.add_argument("--json", default="", help="write the results here")
    args = ap.parse_args(argv)
    _setup(args.fake_cpu_devices)
    import jax

    counts = [int(n) for n in args.devices.split(",") if int(n) <= jax.device_count()]
    name, train_step, state, batch = _workload(args.model, args.pairs_per_device * max(counts), args.size)
    print(f"{name}, {jax.devices()[0].platform} x {jax.device_count()}, {args.pairs_per_device} pair(s)/device, "
          f"{args.size}x{args.size}, shard_frozen={args.shard_frozen}")  # fmt: skip
    print(f"{'mesh':>5s} dev pairs  pairs/s  step_s  stateMB   peakMB   AG  RS  AR  CP  AA")
    results = []
    for n in counts:
        layouts = {"data": f"{n}x1", "fsdp": f"1x{n}", "hybrid": f"{max(n // 2, 1)}x{min(n, 2)}"}
        done = set()
        for layout in args.layouts.split(","):
            spec = layouts[layout]
            if spec in done:
                continue
            done.add(spec)
            sub = {k: v[: args.pairs_per_device * n] for k, v in batch.items()}
            r = measure(train_step, state, sub, spec, jax.devices()[:n], steps=args.steps,
                        shard_frozen=args.shard_frozen, min_bytes=args.min_bytes)  # fmt: skip
            r["layout"] = layout
            results.append(r)
            print(_row(r), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"workload": name, "args": vars(args), "results": results}, indent=1))


if __name__ == "__main__":
    main()
