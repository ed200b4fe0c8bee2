"""ONNX export of SPIDER's both-orders pass with jax2onnx, checked in ONNX Runtime (CPU) against JAX (#22 part 3).

    bash bench/onnx/setup.sh
    .cache/venv_onnx/bin/python bench/onnx/check.py --fixture tests/data/micro.json --size 48x64 --cg 12
    .cache/venv_onnx/bin/python bench/onnx/check.py --config tiny --size 384x512 --sweep 8,16,32,64,128

The exported function is the artefact's (``spider_jax.export.write.pass_function``: uint8 images in,
normalised in the graph, ``spider_jax.export.OUTPUTS`` out) with the weights as constants (ONNX
initializers; external data above 2 GB) and the GP's Cholesky solve replaced by ``--cg`` steps of conjugate
gradient (``warp_head.set_gp_solver``), the only operation of the pass ONNX has no operator for. Prints one
JSON object: ONNX Runtime against the JAX pass (Cholesky, what ``SpiderMatcher`` runs) and against the JAX
pass with the same CG solve (isolating the converter), the deviation as ``spider_jax.export.compare``
measures it, and the same-run CPU seconds of both. ``--sweep``: JAX only, the finest-flow deviation of CG
with each iteration count from Cholesky (how many steps the GP needs at that size).
"""

from __future__ import annotations

import argparse
import gc
import json
import resource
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
    import onnx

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
    Runtime loading and the comparison below check the graph instead."""
    from jax2onnx.converter import output_binding

    output_binding._value_is_graph_connected = lambda ctx, value: value is not None
    # The same shape of scan, over every initializer, for each broadcast of a constant (an inlining shortcut).
    from jax2onnx.plugins.jax.lax import broadcast_in_dim

    broadcast_in_dim._materialize_constant_array = lambda ctx, value: None
    # And the graph optimizer's passes look up each value's producer through a set of every node's id
    # (``optimizer_graph_utils._producer_node``): skip them (ONNX Runtime optimises the graph when it loads).
    from jax2onnx.converter import conversion_api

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
    """``--unroll``: trace every ``scan_stack`` (ViT, decoders, warp-head blocks) as a Python loop over the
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
    from spider_jax.geometry.coords import normalized_grid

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


def images(args, size):
    fixture_size = None
    if args.fixture:
        fixture_size = np.load(Path(args.fixture).with_suffix(".npz"))["input/img1_uint8"].shape[:2]
    if fixture_size == size:  # the fixture's own pair
        d = np.load(Path(args.fixture).with_suffix(".npz"))
        return d["input/img1_uint8"][None], d["input/img2_uint8"][None]
    rng = np.random.default_rng(0)
    return tuple(rng.integers(0, 256, (1, *size, 3), dtype=np.uint8) for _ in range(2))


def against(args, model, report: dict) -> int:
    """The JAX pass (Cholesky) on the inputs a ``run_ort.py --save`` file holds, against its outputs (in the
    graph's output order, which is ``OUTPUTS``'s); with ``--cg N`` also the JAX pass with the graph's solve."""
    saved = np.load(args.against)
    inputs = [saved[k] for k in saved.files if k.startswith("input/")]
    outs = [saved[k] for k in saved.files if not k.startswith("input/")]
    if len(inputs) != 2 or len(outs) != len(OUTPUTS):
        raise SystemExit(f"{args.against}: want 2 inputs and {len(OUTPUTS)} outputs, got {len(inputs)}, {len(outs)}")
    size = tuple(inputs[0].shape[1:3])
    log("jax, cholesky")
    ref, report["jax_cholesky"] = _timed(jax_pass(model, jit=True), *inputs, repeats=args.repeats)
    report["peak_rss_gib"] = {"jax": peak_rss_gib()}
    got = dict(zip(OUTPUTS, outs))
    report["ort_vs_jax_cholesky"] = deviation(got, ref, size)
    if args.cg:  # and against the JAX pass with the graph's CG solve: the converter alone
        jax.clear_caches()
        log("jax, cg")
        cg, report["jax_cg"] = _timed(jax_pass(model, "cg", args.cg, jit=True), *inputs, repeats=args.repeats)
        report["peak_rss_gib"]["jax_cg"] = peak_rss_gib()
        report["ort_vs_jax_cg"] = deviation(got, cg, size)
        report["jax_cg_vs_cholesky"] = deviation(cg, ref, size)
    print(json.dumps(report, indent=1, default=float))
    return 0


# size: the CLI, its stages in order (arguments, JAX references, export, ONNX Runtime, report)
def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", choices=("tiny", "released"))
    p.add_argument("--fixture")
    p.add_argument("--weights", help="a converted checkpoint (orbax: the main venv, e.g. for --gp-sweep)")
    p.add_argument("--size", required=True)
    p.add_argument("--cg", type=int, default=0, help="CG steps of the GP solve in the ONNX graph")
    p.add_argument("--sweep", help="comma-separated CG step counts: JAX only, deviation from Cholesky")
    p.add_argument("--gp-sweep", help="comma-separated CG step counts: the GP posterior alone against Cholesky")
    p.add_argument("--opset", type=int, default=23)
    p.add_argument("--repeats", type=int, default=2, help="timed runs after the first call, each of JAX and ORT")
    p.add_argument("--export-only", action="store_true", help="no JAX references, no ORT (then run_ort.py)")
    p.add_argument("--unroll", action="store_true", help="export the scanned block stacks unrolled, not as Loops")
    p.add_argument("--against", help="an .npz of bench/onnx/run_ort.py --save: compare it with the JAX pass, no export")
    p.add_argument("--out", default="/tmp/spider_onnx")
    args = p.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    matcher, _ = make_matcher(weights=args.weights, fixture=args.fixture, config=args.config, size=size)
    model = matcher.model
    a, b = images(args, size)
    report: dict = {"size": list(size), "source": args.weights or args.fixture or args.config}
    if args.gp_sweep:
        report["gp_sweep"] = gp_sweep(model, a, b, [int(v) for v in args.gp_sweep.split(",")])
        print(json.dumps(report, indent=1))
        return 0
    if args.sweep:
        log("jax, cholesky")
        ref, report["jax_cholesky"] = _timed(jax_pass(model, jit=True), a, b, repeats=args.repeats)
        report["sweep"] = {}
        for n in (int(v) for v in args.sweep.split(",")):
            got, _ = _timed(jax_pass(model, "cg", n, jit=True), a, b, repeats=0)
            report["sweep"][n] = deviation(got, ref, size)
            print(json.dumps({n: report["sweep"][n]}), file=sys.stderr)
        print(json.dumps(report, indent=1))
        return 0
    if args.against:
        return against(args, model, report)
    if args.cg < 1:
        raise SystemExit("--cg N (N >= 1): the ONNX graph needs the CG solve")

    # JAX first: importing jax2onnx patches jax.numpy (jnp.clip becomes a primitive XLA cannot lower).
    report["peak_rss_gib"] = {"model": peak_rss_gib()}
    if not args.export_only:
        log("jax, cholesky")
        ref, report["jax_cholesky"] = _timed(jax_pass(model, jit=True), a, b, repeats=args.repeats)
        log("jax, cg")
        cg, report["jax_cg"] = _timed(jax_pass(model, "cg", args.cg, jit=True), a, b, repeats=args.repeats)
        report["jax_cg_vs_cholesky"] = deviation(cg, ref, size)
    jax.clear_caches()  # the compiled passes and their buffers
    gc.collect()
    report["peak_rss_gib"]["jax"] = peak_rss_gib()

    from jax2onnx import to_onnx

    patch_jax2onnx()
    patch_max_pool()
    if args.unroll:
        patch_unroll_scans()
    report["unrolled"] = args.unroll

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "spider.onnx"
    spec = jax.ShapeDtypeStruct(a.shape, jnp.uint8)
    log("to_onnx")
    t = time.perf_counter()
    to_onnx(jax_pass(model, "cg", args.cg), [spec, spec], return_mode="file", output_path=str(path), opset=args.opset)
    report["onnx_export_s"] = time.perf_counter() - t
    report["peak_rss_gib"]["to_onnx"] = peak_rss_gib()
    report["onnx_bytes"] = {f.name: f.stat().st_size for f in out.iterdir() if f.name.startswith(path.name)}
    del matcher, model  # ONNX Runtime gets the memory the JAX weights held
    jax.clear_caches()
    gc.collect()

    import onnx
    import onnxruntime as ort

    report["onnx_op_counts"] = op_counts(onnx.load(str(path), load_external_data=False).graph)
    report["onnx_ops"] = sorted(report["onnx_op_counts"])
    if args.export_only:
        print(json.dumps(report, indent=1, default=float))
        return 0
    log("onnxruntime")
    t = time.perf_counter()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    report["ort_session_s"] = time.perf_counter() - t
    report["peak_rss_gib"]["ort_session"] = peak_rss_gib()
    names = [i.name for i in sess.get_inputs()]
    ort_fn = lambda x0, x1: sess.run(None, {names[0]: x0, names[1]: x1})  # noqa: E731
    got, report["ort"] = _timed(ort_fn, a, b, repeats=args.repeats)
    report["peak_rss_gib"]["ort_run"] = peak_rss_gib()
    report["ort_vs_jax_cholesky"] = deviation(got, ref, size)
    report["ort_vs_jax_cg"] = deviation(got, cg, size)
    print(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
