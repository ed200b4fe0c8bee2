"""ONNX export of SPIDER's both-orders pass with jax2onnx, checked in ONNX Runtime (CPU) against JAX.

The exported function is the artefact's (:func:`spider_jax.export.write.pass_function`: uint8 images in,
normalised in the graph, :data:`spider_jax.export.OUTPUTS` out) with the weights as constants (ONNX
initializers; external data above 2 GB) and the GP's Cholesky solve replaced by ``cg`` steps of conjugate
gradient (``warp_head.set_gp_solver``), the only operation of the pass ONNX has no operator for.
:func:`check` returns one report: ONNX Runtime against the JAX pass (Cholesky, what ``SpiderMatcher`` runs)
and against the JAX pass with the same CG solve (isolating the converter), the deviation as
:mod:`spider_jax.export.compare` measures it, and the same-run CPU seconds of both. :func:`time_graph` times
a written graph in ONNX Runtime alone. The command line is ``python -m spider_jax.cli.onnx``.

jax2onnx, onnx and onnxruntime (the ``[onnx]`` extra) are imported only where they are used, so this
module imports without them; they live in an environment of their own (``bash bench/onnx/setup.sh``,
docs/EXPORT.md).
"""

from __future__ import annotations

import dataclasses
import gc
import importlib
import json
import resource
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from spider_jax.export import OUTPUTS
from spider_jax.export.compare import deviation
from spider_jax.export.write import make_matcher, pass_function, split_weights
from spider_jax.models.warp_head import set_gp_solver

# ONNX Runtime's graph optimisation levels by the names the command line takes.
LEVELS = {"all": "ORT_ENABLE_ALL", "extended": "ORT_ENABLE_EXTENDED", "basic": "ORT_ENABLE_BASIC"}
LEVELS["none"] = "ORT_DISABLE_ALL"


def require(name: str):
    """Import ``name`` (``jax2onnx``, ``onnx``, ``onnxruntime``, or a submodule), or raise an ImportError that
    names the ``[onnx]`` extra and its environment."""
    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise ImportError(
            f"{name} is not installed: the ONNX export needs the [onnx] extra (jax2onnx, onnx, onnxruntime), "
            "in an environment of its own: bash bench/onnx/setup.sh, then .cache/venv_onnx/bin/python "
            "(docs/EXPORT.md, 'ONNX')"
        ) from e


class OnnxError(ValueError):
    """Options that cannot run, or an input file that is missing or not what it should be."""


@dataclasses.dataclass(frozen=True)
class CheckOptions:
    """What :func:`check` does; the fields are the command line's options (``spider_jax.cli.onnx check``)."""

    size: tuple[int, int]
    config: str | None = None
    fixture: str | None = None
    weights: str | None = None
    cg: int = 0
    sweep: tuple[int, ...] = ()
    gp_sweep: tuple[int, ...] = ()
    opset: int = 23
    repeats: int = 2
    export_only: bool = False
    unroll: bool = False
    against: str | None = None
    out: str = "/tmp/spider_onnx"


def jax_pass(model, solver: str = "cholesky", iterations: int = 0, *, jit: bool = False):
    """``f(img0, img1) -> tuple of OUTPUTS`` with the model's weights closed over, GP solve as given.

    ``jit``: compiled with the weights as *arguments* (a jit of the closure would make them constants of
    the XLA module, another copy of the 2.65 GB of the released model per compiled solver); for
    jax2onnx, leave it off: the closed-over weights become the graph's initializers."""
    set_gp_solver(model, solver, iterations)
    graphdef, treedef, weights = split_weights(model)
    set_gp_solver(model)
    fn = pass_function(graphdef, treedef, list(weights))
    if jit:
        fn = jax.jit(fn)

    def run(img0, img1):  # one pass for all outputs (one call per output would trace the pass len(OUTPUTS) times)
        out = fn(weights, img0, img1)
        return tuple(out[k] for k in OUTPUTS)

    return run


def peak_rss_gib() -> float:
    """This process's peak resident set so far (``ru_maxrss``, KiB on Linux), GiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def op_counts(graph) -> dict[str, int]:
    """Node count per ONNX op type in ``graph`` and every subgraph (``Loop`` bodies, ``If`` branches)."""
    onnx = require("onnx")

    counts: Counter = Counter()
    for node in graph.node:
        counts[node.op_type] += 1
        for attr in node.attribute:
            subs = [attr.g] if attr.type == onnx.AttributeProto.GRAPH else list(attr.graphs)
            for sub in subs:
                counts.update(op_counts(sub))
    return dict(sorted(counts.items()))


def patch_jax2onnx() -> None:
    """jax2onnx 0.17.1 checks, after lowering every equation, that each output value is produced by a node
    of the graph by scanning all inputs, initializers and nodes (``converter/output_binding.py:
    _value_is_graph_connected``, also run by ``assert_eqn_outputs_bound``): quadratic in the graph's size,
    more than 20 minutes on the micro model's pass. Skip the scan (a value is bound once lowered); ONNX
    Runtime loading and the comparison of :func:`check` check the graph instead."""
    output_binding = require("jax2onnx.converter.output_binding")
    output_binding._value_is_graph_connected = lambda ctx, value: value is not None
    # The same shape of scan, over every initializer, for each broadcast of a constant (an inlining shortcut).
    broadcast_in_dim = require("jax2onnx.plugins.jax.lax.broadcast_in_dim")
    broadcast_in_dim._materialize_constant_array = lambda ctx, value: None
    # And the graph optimizer's passes look up each value's producer through a set of every node's id
    # (``optimizer_graph_utils._producer_node``): skip them (ONNX Runtime optimises the graph when it loads).
    conversion_api = require("jax2onnx.converter.conversion_api")
    conversion_api.optimize_graph = lambda model: model


def patch_max_pool() -> None:
    """The VGG trunk's 2x2 max-pool is ``lax.reduce_window`` (``models/vgg.py: _max_pool2``, for its gradient);
    jax2onnx 0.17.1 lowers ``reduce_window_max`` on NHWC ``[B, H, W, C]`` to a MaxPool of the input unsqueezed
    to 6-D with kernel ``(1, 2, 2, 1)``: four pooled axes, which ONNX Runtime's CPU MaxPool refuses when it
    runs ("Unsupported pooling size"; it pools 1 to 3 axes). For the export, trace the same pool as the max
    over 2x2 blocks (Reshape + ReduceMax in ONNX): the same values, bit for bit (max is exact); only the
    gradient differs, and the export has none."""
    from spider_jax.models import vgg

    def block_max(x):
        b, h, w, c = x.shape
        x = x[:, : h // 2 * 2, : w // 2 * 2]
        return jnp.max(x.reshape(b, h // 2, 2, w // 2, 2, c), axis=(2, 4))

    vgg._max_pool2 = block_max


def patch_unroll_scans() -> None:
    """``unroll``: trace every ``scan_stack`` (ViT, decoders, warp-head blocks) as a Python loop over the
    blocks. jax2onnx 0.17.1 lowers ``lax.scan`` to an ONNX ``Loop`` whose stacked weights are loop-carried
    values (the Loop's ``v_initial`` inputs, passed through its body), not outer-scope reads; unrolled, each
    block's weights are sliced in numpy at trace time into initializers of their own (no Slice of a stack in
    the graph). At 384x512 ONNX Runtime runs this graph 2x faster, in 7.0 GiB instead of 9.2 (docs/EXPORT.md)."""
    from flax import nnx

    from spider_jax.models import backbone, layers, warp_head

    def _block(a, i):  # a concrete stack (the closed-over weights): its slice as a numpy constant
        return a[i] if isinstance(a, jax.core.Tracer) else np.asarray(a)[i]

    def unrolled(stack, step, carry, *, collect: bool = False, remat: bool = False):
        graphdef, state = nnx.split(stack)
        per_block = []
        for i in range(jax.tree.leaves(state)[0].shape[0]):
            carry = step(nnx.merge(graphdef, jax.tree.map(lambda a, i=i: _block(a, i), state)), carry)
            per_block.append(carry)
        return carry, (jax.tree.map(lambda *xs: jnp.stack(xs), *per_block) if collect else None)

    for module in (layers, backbone, warp_head):
        module.scan_stack = unrolled


def log(*args):
    print(f"[{time.strftime('%H:%M:%S')}]", *args, file=sys.stderr, flush=True)


def _timed(fn, *args, repeats: int):
    t = time.perf_counter()
    out = [np.asarray(v) for v in fn(*args)]
    first = time.perf_counter() - t
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        [np.asarray(v) for v in fn(*args)]
        runs.append(time.perf_counter() - t)
    return dict(zip(OUTPUTS, out)), {"first_call_s": first, "run_s": runs}


def gp_sweep(model, a, b, counts) -> dict:
    """The GP posterior of both orders with ``n`` CG steps against Cholesky, for each ``n`` of ``counts``:
    max |difference| relative to max |posterior| (the encoders run once; only the solve is repeated)."""
    from flax import nnx

    from spider_jax.geometry.coords import normalized_grid
    from spider_jax.models.warp_head import GP_NOISE, cos_kernel
    from spider_jax.ops.linalg import spd_solve
    from spider_jax.preprocess import normalize

    @nnx.jit
    def proj16(model, a, b):
        o = model.both_orders(normalize(a, jnp), normalize(b, jnp), heads=("warp",))
        p0, p1 = o["warp_proj"]
        return p0[16], p1[16]

    f0, f1 = proj16(model, a, b)
    gp = model.warp_head.gp
    bsz, h0, w0, c = f0.shape
    h1, w1 = f1.shape[1:3]
    basis = jnp.cos(8 * jnp.pi * gp.pos_conv(normalized_grid(h1, w1)[None])).reshape(1, h1 * w1, -1)
    x, y = f0.reshape(bsz, h0 * w0, c), f1.reshape(bsz, h1 * w1, c)
    k = cos_kernel(y, y) + GP_NOISE * jnp.eye(h1 * w1)
    rhs = jnp.broadcast_to(basis, (bsz, *basis.shape[1:]))
    kxy = cos_kernel(x, y)
    want = kxy @ spd_solve(k, rhs)
    eig = np.linalg.eigvalsh(np.asarray(k, np.float64))
    out = {"tokens": h1 * w1, "condition_number": float((eig[:, -1] / eig[:, 0]).max())}
    for n in counts:
        got = kxy @ jax.jit(lambda k, r, n=n: spd_solve(k, r, method="cg", iterations=n))(k, rhs)
        out[n] = float(jnp.max(jnp.abs(got - want)) / jnp.max(jnp.abs(want)))
        log("gp sweep", n, out[n])
    return out


def pair_images(fixture: str | None, size: tuple[int, int]):
    """The uint8 pair ``[1, H, W, 3]`` x 2: the fixture's own pair when ``fixture`` has that size, else a
    random pair (seed 0)."""
    fixture_size = None
    if fixture:
        fixture_size = np.load(Path(fixture).with_suffix(".npz"))["input/img1_uint8"].shape[:2]
    if fixture_size == size:
        d = np.load(Path(fixture).with_suffix(".npz"))
        return d["input/img1_uint8"][None], d["input/img2_uint8"][None]
    rng = np.random.default_rng(0)
    return tuple(rng.integers(0, 256, (1, *size, 3), dtype=np.uint8) for _ in range(2))


def cg_sweep(model, a, b, opts: CheckOptions, report: dict) -> dict:
    """JAX only: the deviation from Cholesky of the pass with each CG step count of ``opts.sweep``."""
    log("jax, cholesky")
    ref, report["jax_cholesky"] = _timed(jax_pass(model, jit=True), a, b, repeats=opts.repeats)
    report["sweep"] = {}
    for n in opts.sweep:
        got, _ = _timed(jax_pass(model, "cg", n, jit=True), a, b, repeats=0)
        report["sweep"][n] = deviation(got, ref, opts.size)
        print(json.dumps({n: report["sweep"][n]}), file=sys.stderr)
    return report


def against(model, opts: CheckOptions, report: dict) -> dict:
    """The JAX pass (Cholesky) on the inputs a :func:`time_graph` ``save`` file holds, against its outputs (in
    the graph's output order, which is ``OUTPUTS``'s); with ``opts.cg`` also the JAX pass with the graph's
    solve."""
    saved = np.load(opts.against)
    inputs = [saved[k] for k in saved.files if k.startswith("input/")]
    outs = [saved[k] for k in saved.files if not k.startswith("input/")]
    if len(inputs) != 2 or len(outs) != len(OUTPUTS):
        raise OnnxError(f"{opts.against}: want 2 inputs and {len(OUTPUTS)} outputs, got {len(inputs)}, {len(outs)}")
    size = tuple(inputs[0].shape[1:3])
    log("jax, cholesky")
    ref, report["jax_cholesky"] = _timed(jax_pass(model, jit=True), *inputs, repeats=opts.repeats)
    report["peak_rss_gib"] = {"jax": peak_rss_gib()}
    got = dict(zip(OUTPUTS, outs))
    report["ort_vs_jax_cholesky"] = deviation(got, ref, size)
    if opts.cg:  # and against the JAX pass with the graph's CG solve: the converter alone
        jax.clear_caches()
        log("jax, cg")
        cg, report["jax_cg"] = _timed(jax_pass(model, "cg", opts.cg, jit=True), *inputs, repeats=opts.repeats)
        report["peak_rss_gib"]["jax_cg"] = peak_rss_gib()
        report["ort_vs_jax_cg"] = deviation(got, cg, size)
        report["jax_cg_vs_cholesky"] = deviation(cg, ref, size)
    return report


def jax_references(model, a, b, opts: CheckOptions, report: dict) -> tuple[dict, dict]:
    """The JAX pass with Cholesky and with ``opts.cg`` CG steps (``({}, {})`` with ``export_only``); the
    compiled passes are dropped afterwards. Run before jax2onnx is imported: importing it patches
    ``jax.numpy`` (``jnp.clip`` becomes a primitive XLA cannot lower)."""
    ref = cg = {}
    report["peak_rss_gib"] = {"model": peak_rss_gib()}
    if not opts.export_only:
        log("jax, cholesky")
        ref, report["jax_cholesky"] = _timed(jax_pass(model, jit=True), a, b, repeats=opts.repeats)
        log("jax, cg")
        cg, report["jax_cg"] = _timed(jax_pass(model, "cg", opts.cg, jit=True), a, b, repeats=opts.repeats)
        report["jax_cg_vs_cholesky"] = deviation(cg, ref, opts.size)
    jax.clear_caches()  # the compiled passes and their buffers
    gc.collect()
    report["peak_rss_gib"]["jax"] = peak_rss_gib()
    return ref, cg


def export_graph(model, shape: tuple[int, ...], opts: CheckOptions, report: dict) -> Path:
    """Write ``opts.out/spider.onnx`` (its external data beside it): the pass with ``opts.cg`` CG steps for
    uint8 images of ``shape``, converted by jax2onnx with the patches above."""
    to_onnx = require("jax2onnx").to_onnx
    patch_jax2onnx()
    patch_max_pool()
    if opts.unroll:
        patch_unroll_scans()
    report["unrolled"] = opts.unroll
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "spider.onnx"
    spec = jax.ShapeDtypeStruct(shape, jnp.uint8)
    log("to_onnx")
    t = time.perf_counter()
    to_onnx(jax_pass(model, "cg", opts.cg), [spec, spec], return_mode="file", output_path=str(path), opset=opts.opset)
    report["onnx_export_s"] = time.perf_counter() - t
    report["peak_rss_gib"]["to_onnx"] = peak_rss_gib()
    report["onnx_bytes"] = {f.name: f.stat().st_size for f in out.iterdir() if f.name.startswith(path.name)}
    return path


def run_in_ort(path: Path, a, b, repeats: int, report: dict) -> dict:
    """The graph at ``path`` run in ONNX Runtime (CPU) on the pair: its outputs by name of ``OUTPUTS``."""
    ort = require("onnxruntime")
    log("onnxruntime")
    t = time.perf_counter()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    report["ort_session_s"] = time.perf_counter() - t
    report["peak_rss_gib"]["ort_session"] = peak_rss_gib()
    names = [i.name for i in sess.get_inputs()]
    got, report["ort"] = _timed(lambda x0, x1: sess.run(None, {names[0]: x0, names[1]: x1}), a, b, repeats=repeats)
    report["peak_rss_gib"]["ort_run"] = peak_rss_gib()
    return got


def check(opts: CheckOptions) -> dict:
    """The report of one run (module docstring): with ``opts.gp_sweep``, ``opts.sweep`` or ``opts.against``
    only that JAX study; else export with ``opts.cg`` (>= 1) CG steps, then, unless ``opts.export_only``,
    ONNX Runtime against both JAX references."""
    matcher, _ = make_matcher(weights=opts.weights, fixture=opts.fixture, config=opts.config, size=opts.size)
    model = matcher.model
    a, b = pair_images(opts.fixture, opts.size)
    report: dict = {"size": list(opts.size), "source": opts.weights or opts.fixture or opts.config}
    if opts.gp_sweep:
        report["gp_sweep"] = gp_sweep(model, a, b, opts.gp_sweep)
        return report
    if opts.sweep:
        return cg_sweep(model, a, b, opts, report)
    if opts.against:
        return against(model, opts, report)
    if opts.cg < 1:
        raise OnnxError("cg (--cg) must be >= 1: the ONNX graph needs the CG solve")
    ref, cg = jax_references(model, a, b, opts, report)
    path = export_graph(model, a.shape, opts, report)
    del matcher, model  # ONNX Runtime gets the memory the JAX weights held
    jax.clear_caches()
    gc.collect()
    onnx = require("onnx")
    report["onnx_op_counts"] = op_counts(onnx.load(str(path), load_external_data=False).graph)
    report["onnx_ops"] = sorted(report["onnx_op_counts"])
    if opts.export_only:
        return report
    got = run_in_ort(path, a, b, opts.repeats, report)
    report["ort_vs_jax_cholesky"] = deviation(got, ref, opts.size)
    report["ort_vs_jax_cg"] = deviation(got, cg, opts.size)
    return report


def ort_session(model: str, threads: int = 0, opt_level: str = "all", low_memory: bool = False):
    """An ONNX Runtime CPU session of the graph file ``model``: ``threads`` intra-op threads (0: ORT's
    default), ``opt_level`` a key of :data:`LEVELS`, ``low_memory``: no weight prepacking, no CPU arena."""
    ort = require("onnxruntime")
    opts = ort.SessionOptions()
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, LEVELS[opt_level])
    if low_memory:
        opts.add_session_config_entry("session.disable_prepacking", "1")
        opts.enable_cpu_mem_arena = False
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def time_graph(
    model: str,
    runs: int = 3,
    threads: int = 0,
    opt_level: str = "all",
    low_memory: bool = False,
    save: str | None = None,
) -> dict:
    """Time the graph file ``model`` (its ``.data`` file beside it) in ONNX Runtime (CPU) on a random uint8
    pair of its input shape (the graph normalises them itself): one record with the fields of
    ``bench/official/run_official.py`` and ``python -m spider_jax.bench`` (``median_s``, ``peak_rss_gb``), so
    that ``bench/onnx/side_by_side.sh`` can put the three side by side. ``save``: an ``.npz`` of the inputs
    and outputs, for :func:`check`'s ``against``."""
    if not Path(model).is_file():
        raise OnnxError(f"no ONNX file at {model} (write one with python -m spider_jax.cli.onnx check)")
    if runs < 1:
        raise OnnxError("runs must be >= 1")
    ort = require("onnxruntime")
    t = time.perf_counter()
    sess = ort_session(model, threads, opt_level, low_memory)
    init_s = time.perf_counter() - t
    session_rss = peak_rss_gib()
    print(f"session {init_s:.1f} s, peak RSS {session_rss:.2f} GiB", file=sys.stderr, flush=True)
    inputs = sess.get_inputs()
    rng = np.random.default_rng(0)
    feed = {i.name: rng.integers(0, 256, i.shape, dtype=np.uint8) for i in inputs}
    t = time.perf_counter()
    out = sess.run(None, feed)
    first = time.perf_counter() - t
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        sess.run(None, feed)
        times.append(time.perf_counter() - t)
    if save:
        names = [o.name for o in sess.get_outputs()]
        np.savez(save, **{f"input/{k}": v for k, v in feed.items()}, **dict(zip(names, out)))
    return {
        "impl": "onnxruntime",
        "size": list(inputs[0].shape[1:3]),
        "threads": threads,
        "opt_level": opt_level,
        "low_memory": low_memory,
        "onnxruntime": ort.__version__,
        "session_s": round(init_s, 2),
        "peak_rss_after_session_gb": round(session_rss, 2),
        "first_run_s": round(first, 3),
        "run_s": [round(v, 3) for v in times],
        "median_s": round(statistics.median(times), 3),
        "peak_rss_gb": round(peak_rss_gib(), 2),
        "outputs_finite": bool(all(np.isfinite(o).all() for o in out)),
    }
