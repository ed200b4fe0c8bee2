"""Inference benchmark of the full released SPIDER configuration (random weights).

    spider-bench [--size 384x512] [--runs 3] [--precision float32|official|bfloat16] [--stages]
                 [--batch 1,max] [--model full|tiny] [--matmul-precision P] [--cache-dir DIR]
                 [--[no-]loop-hoisting] [--out FILE]

BothOrders inference (both orders, both heads) on ``--batch`` pairs per call: compile time, median wall time
of ``--runs`` runs, pairs/s, peak RSS (and what it was after the model's build, the compile and the first
run), peak device memory (``memory_stats()``, accelerators only), the
compiled program's memory analysis, and achieved TFLOP/s against the official pass's 4.24 TFLOP per pair
at 384x512 (``perf_flops_384x512.json``: FLOPs of matmuls and convolutions only), with the MFU against the
device's dense peak for the precision that ran (:func:`peak_tflops`; ``null`` where unknown, e.g. CPU).
``--batch`` takes a comma list; ``max`` is the largest batch that fits, estimated from the batch-1
program's memory analysis and the device's memory limit, halved on an out-of-memory error (``--max-batch``
caps it, and is the batch used where the device reports no memory limit). One model build per run.
``--stages`` also times each stage on its own (encoder, VGG trunks, decoders, warp head, descriptor heads)
to show where the time goes. Prints one JSON object per line (and appends it to ``--out``). The official
PyTorch code, timed the same way in the same session: ``bench/official/side_by_side.sh`` (only such
same-run ratios mean anything on a shared machine); on a GPU host: ``bench/gpu/run.sh``.
"""

from __future__ import annotations

import functools
import math
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from spider_jax import inference
from spider_jax.config import SpiderConfig, config_from_name
from spider_jax.models.params import inference_dtypes, random_model
from spider_jax.models.policy import apply_policy
from spider_jax.models.spider import BothOrders

OFFICIAL_FLOPS_384x512 = 4.244414548992e12

# Dense (no sparsity) peak TFLOP/s per device kind: bfloat16, TF32 and plain float32 (FMA) matmuls.
# H100 SXM5 and H200 share the compute (NVIDIA data sheets); the PCIe H100 is clocked lower.
PEAK_TFLOPS = {
    "H100 PCIe": {"bfloat16": 756.0, "tf32": 378.0, "float32": 51.0},
    "H100": {"bfloat16": 989.0, "tf32": 495.0, "float32": 67.0},
    "H200": {"bfloat16": 989.0, "tf32": 495.0, "float32": 67.0},
}


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def timed(fn, *args, runs: int, compiler_options: dict | None = None):
    """``(compile_s, first_run_s, [run_s...])`` of a jitted ``fn``; every run blocks on all outputs.

    The first run is timed on its own and not counted among ``runs``: on XLA:CPU it is much slower than
    the next ones (the decoders: 19.6 s, then 7.1 s), so a median over few runs that include it is wrong.
    """
    return timed_compiled(fn, *args, runs=runs, compiler_options=compiler_options)[:3]


def timed_compiled(fn, *args, runs: int, rss: dict | None = None, compiler_options: dict | None = None):
    """:func:`timed` plus the compiled executable (for its cost and memory analysis); ``rss`` (a dict) gets
    the process's peak RSS (GiB) after the compile and after the first run, to tell which sets the peak;
    ``compiler_options`` go to XLA (:data:`NO_LOOP_HOISTING`)."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile(compiler_options)
    compile_s = time.perf_counter() - t0
    if rss is not None:
        rss["peak_rss_after_compile_gb"] = round(peak_rss_gb(), 2)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    first_s, times = time.perf_counter() - t0, []
    if rss is not None:
        rss["peak_rss_after_first_run_gb"] = round(peak_rss_gb(), 2)
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, first_s, times, compiled


def device_memory() -> dict:
    """Peak and limit of the first local device's allocator (``memory_stats()``; ``{}`` where it has none, CPU)."""
    stats = jax.local_devices()[0].memory_stats() or {}
    keys = {"peak_bytes_in_use": "peak_device_bytes", "bytes_limit": "device_bytes_limit"}
    return {new: int(stats[old]) for old, new in keys.items() if old in stats}


def compiled_memory(compiled) -> dict:
    """Argument / output / temporary bytes of a compiled executable (XLA's memory analysis; ``{}`` if none)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend implements it
        return {}
    if m is None:
        return {}
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes")
    return {f"xla_{f.removesuffix('_size_in_bytes')}_bytes": int(getattr(m, f)) for f in fields if hasattr(m, f)}


def xla_flops(compiled) -> float | None:
    """FLOPs of a compiled executable by XLA's cost analysis (counts rematerialised work; ``None`` if absent)."""
    try:
        cost = compiled.cost_analysis()
    except Exception:
        return None
    if isinstance(cost, list | tuple):
        cost = cost[0] if cost else None
    flops = (cost or {}).get("flops")
    return float(flops) if flops and flops > 0 else None


def float32_matmul_mode() -> dict:
    """What a float32 matmul runs as under the current ``jax_default_matmul_precision``, measured: its relative
    error (max abs error over max abs entry) against float64 on a 256x256 product: float32 ~1e-7, TF32 (10
    mantissa bits) 3e-4, bfloat16 passes (7 bits) 2e-3 (both simulated by rounding the inputs). GPUs run
    float32 matmuls at the default precision as TF32."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((2, 256, 256))
    got = np.asarray(jax.jit(jnp.matmul)(jnp.float32(a), jnp.float32(b)), np.float64)
    err = float(np.abs(got - a @ b).max() / np.abs(a @ b).max())
    mode = "float32" if err < 1e-5 else "tf32" if err < 1e-3 else "bfloat16"
    return {"matmul_precision": jax.config.jax_default_matmul_precision, "float32_matmul": mode,
            "float32_matmul_rel_err": float(f"{err:.2e}")}  # fmt: skip


def peak_tflops(device_kind: str, precision: str, float32_matmul: str) -> tuple[float | None, str | None]:
    """``(dense peak TFLOP/s, basis)`` of ``device_kind`` for a run of ``precision``: ``bfloat16`` the bfloat16
    peak; ``float32`` and ``official`` (most FLOPs in the float32 encoder and decoders) the peak of what float32
    matmuls ran as (:func:`float32_matmul_mode`). ``(None, None)`` for devices not in :data:`PEAK_TFLOPS`."""
    table = next((v for k, v in PEAK_TFLOPS.items() if k.lower() in device_kind.lower()), None)
    if table is None:
        return None, None
    basis = "bfloat16" if precision == "bfloat16" else float32_matmul
    return table.get(basis), basis


def _outputs(both: BothOrders) -> dict:
    """What a user keeps: finest warps/certainties of both directions, coarse certainty, descriptors."""
    warps = {"warp_0to1": both.warp_0to1, "warp_1to0": both.warp_1to0}
    keep = {k: {f: c[1][f] for f in ("flow", "certainty")} for k, c in warps.items()}
    keep["cert16"] = (both.warp_0to1[16]["certainty"], both.warp_1to0[16]["certainty"])
    for r in ("desc0_0to1", "desc1_0to1", "desc1_1to0", "desc0_1to0"):
        keep[r] = (getattr(both, r)["desc"], getattr(both, r)["desc_conf"])
    return keep


def make_model(
    precision: str = "float32", config: SpiderConfig | None = None, compact_weights: bool = True
) -> tuple[nnx.GraphDef, nnx.State]:
    """``config`` (default: the released architecture; random weights, BatchNorm eval) under ``precision``;
    ``compact_weights`` draws the kernels it computes in bfloat16 straight into bfloat16 (no float32 copy),
    as the matcher does."""
    config = config or SpiderConfig()
    model = random_model(config, dtype=inference_dtypes(config, precision) if compact_weights else None)
    model.set_bn_mode("eval")
    apply_policy(model, precision=precision)
    return nnx.split(model)


def stage_fns(graphdef):
    """Jitted functions of each stage of the same-size both-orders pass, for the time breakdown."""

    def m(state):
        return nnx.merge(graphdef, state)

    def encoder(state, both):
        return m(state).backbone.encode(both)["out"]

    def vgg(state, both):
        mm = m(state)
        return mm.cnn1(both, 2), mm.cnn2(both, 2)

    def encode(state, both):
        e = m(state).encode(both, groups=2)
        return {k: e[k] for k in ("enc", "vgg_warp", "vgg_desc", "warp_proj")}

    def decoders(state, e):
        enc = e["enc"]
        g = int(np.sqrt(enc.shape[1] * 3 / 4))  # 384x512 -> 24x32 token grid
        grid = (g, enc.shape[1] // g)
        return m(state).backbone.decode(enc, _swap_batch(enc), grid, grid)["out"]

    def full(state, x0, x1):
        return _outputs(m(state).both_orders(x0, x1))

    return {
        "encoder (both images)": jax.jit(encoder),
        "vgg x2 (both images)": jax.jit(vgg),
        "encode (all per-image work)": jax.jit(encode),
        "decoders (both orders)": jax.jit(decoders),
        "total": jax.jit(full),
    }


def _swap_batch(x):
    return jnp.concatenate(jnp.split(x, 2)[::-1])


def _max_batch(mem1: dict, cap: int) -> int:
    """Largest batch whose program should fit: the device limit (90 %) less the weights, over the batch-1
    program's outputs + temporaries (+ its two input images), rounded down to a power of two, at most ``cap``."""
    limit = mem1.get("device_bytes_limit")
    per_pair = mem1.get("xla_temp_bytes", 0) + mem1.get("xla_output_bytes", 0)
    if not limit or not per_pair:
        return cap
    fit = (0.9 * limit - mem1.get("xla_argument_bytes", 0)) / per_pair
    return max(1, min(cap, 2 ** int(math.log2(fit)) if fit >= 1 else 1))


def _is_oom(err: BaseException) -> bool:
    text = str(err)
    return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def _bench_batch(fns, state, spec: str, args, mem1: dict, rng, emit, base: dict):
    """Time the whole pass at the batch ``spec`` (``'max'``: halve from the cap until it fits); returns
    ``(report, x0, x1)``, or ``(None, None, None)`` after emitting an error row."""
    h, w = base["size"]
    batch = int(spec) if spec != "max" else _max_batch(mem1, args.max_batch)
    rss: dict = {}
    while True:
        x0, x1 = (jnp.asarray(rng.uniform(-1, 1, (batch, h, w, 3)), jnp.float32) for _ in range(2))
        try:
            opts = base["compiler_options"]
            run = functools.partial(timed_compiled, runs=args.runs, rss=rss, compiler_options=opts)
            comp, first, times, compiled = run(fns["total"], state, x0, x1)
            break
        except Exception as err:  # XlaRuntimeError: out of memory at compile or run time
            if spec != "max" or batch == 1 or not _is_oom(err):
                error = f"{type(err).__name__}: {err}"[:800]
                emit({**base, "batch": batch, "requested_batch": spec, "error": error})
                return None, None, None
            batch //= 2
    med = statistics.median(times) if times else first
    mem = {**compiled_memory(compiled), **device_memory()}
    if batch == 1 and not mem1:
        mem1.update(mem)
    flops = OFFICIAL_FLOPS_384x512 * (h * w) / (384 * 512) if args.model == "full" else None
    total = flops * batch if flops else None
    xf = xla_flops(compiled)
    peak = base["peak_tflops"]
    report = {
        **base,
        "batch": batch,
        "requested_batch": spec,
        "compile_s": round(comp, 2),
        "first_run_s": round(first, 2),
        "run_s": [round(t, 3) for t in times],
        "median_s": round(med, 3),
        "pairs_per_s": round(batch / med, 3),
        "gflops_per_s": round(total / med / 1e9, 1) if total else None,
        "tflop_per_pair_official": round(flops / 1e12, 3) if flops else None,
        "xla_tflop_per_call": round(xf / 1e12, 3) if xf else None,
        "mfu": round(total / med / 1e12 / peak, 4) if total and peak else None,
        "peak_rss_gb": round(peak_rss_gb(), 2),
        **rss,
        **mem,
    }
    return report, x0, x1


def _bench_stages(fns, state, x0, x1, runs: int, emit, options: dict | None) -> None:
    """``--stages``: the per-image work and the decoders alone, one pair (compiled as the pass, ``options``)."""
    x0, x1 = x0[:1], x1[:1]
    both = jnp.concatenate([x0, x1])
    for name in ("encoder (both images)", "vgg x2 (both images)", "encode (all per-image work)"):
        c, f, t = timed(fns[name], state, both, runs=runs, compiler_options=options)
        row = {"stage": name, "compile_s": round(c, 2), "first_run_s": round(f, 2)}
        emit({**row, "median_s": round(statistics.median(t), 3)})
    enc = jax.jit(fns["encode (all per-image work)"])(state, both)
    c, f, t = timed(fns["decoders (both orders)"], state, enc, runs=runs, compiler_options=options)
    row = {"stage": "decoders (both orders)", "compile_s": round(c, 2), "first_run_s": round(f, 2)}
    emit({**row, "median_s": round(statistics.median(t), 3)})


def run(args, emit) -> int:
    """The benchmark of ``args`` (``spider-bench``'s options, :mod:`spider_jax.cli.bench`): every row goes to
    ``emit(row)``; returns the exit status."""
    h, w = (int(v) for v in args.size.lower().split("x"))
    batches = [b.strip() for b in args.batch.split(",") if b.strip()]
    if args.matmul_precision:
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)

    t0 = time.perf_counter()
    graphdef, state = make_model(args.precision, config_from_name(args.model), compact_weights=not args.float32_weights)
    init_s, build_rss = time.perf_counter() - t0, peak_rss_gb()
    rng = np.random.default_rng(0)
    fns = stage_fns(graphdef)
    if args.loop_hoisting is None:
        options = inference.compiler_options(nnx.merge(graphdef, state))
    else:
        options = None if args.loop_hoisting else inference.NO_LOOP_HOISTING
    kind = str(jax.devices()[0].device_kind)
    matmul = float32_matmul_mode()
    peak, basis = peak_tflops(kind, args.precision, matmul["float32_matmul"])
    base = {
        "bench": "both_orders_inference",
        "device": kind,
        "backend": jax.default_backend(),
        "jax": jax.__version__,
        "size": [h, w],
        "precision": args.precision,
        "model": args.model,
        **matmul,
        "init_s": round(init_s, 2),
        "peak_rss_after_build_gb": round(build_rss, 2),
        "weights_gb": round(sum(x.nbytes for x in jax.tree.leaves(state)) / 1e9, 2),
        "peak_tflops": peak,
        "peak_basis": basis,
        "compiler_options": options,
    }
    mem1: dict = {}
    x0 = x1 = None
    for spec in batches:
        report, bx0, bx1 = _bench_batch(fns, state, spec, args, mem1, rng, emit, base)
        if report is not None:
            x0, x1 = bx0, bx1
            emit(report)
    if args.stages and x0 is not None:
        _bench_stages(fns, state, x0, x1, args.runs, emit, options)
    return 0


if __name__ == "__main__":  # python -m spider_jax.bench: the command (spider-bench) lives in spider_jax.cli
    from spider_jax.cli.bench import main

    raise SystemExit(main())
