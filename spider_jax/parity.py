"""Parity tool: compare spider_jax against the official PyTorch outputs stored in a fixture.

    python -m spider_jax.parity FIXTURE.npz [--mode eval|official|both] [--weights CKPT_DIR] [-v]
    python -m spider_jax.parity FIXTURE.npz --measure-noise      # (re)measure its tolerances, see below

Builds the model from the fixture's JSON (constructor string + the key → shape manifest, so unseen
depths, widths and image sizes work), fills the weights by the fixture rule (or loads a converted
checkpoint), runs every stage the fixture records and prints, per array, the max absolute error and
the error relative to the reference's largest magnitude. The last line counts compared and skipped
arrays, gives the worst relative error and the worst ratio error / tolerance (the headroom: below 1
passes); the exit status is 0 only when every compared array is within its tolerance.

**Tolerance, from measured noise.** Two float32 implementations of the same network differ by rounding,
and how much depends on the array: ~1e-6 after the encoder, up to ~1e-3 after the finest refiners,
where per-call BatchNorm statistics of a few channels amplify it. A fixed bound is either too loose
early or a coin toss late (a 1e-4 bound below scale 2 failed on some machines). So every float array
``a`` of a known fixture gets

    tol(a) = max(FLOOR, K * (e_ref(a) + e_ours(a))),    FLOOR = 1e-4, K = 3

where, relative to ``max|reference|``, ``e_ref = |reference - exact|`` is the reference's own float32
error and ``e_ours = |ours_float32 - exact|`` ours, "exact" being this port run in float64
(``--x64``). By the triangle inequality ``|ours - reference| <= e_ref + e_ours`` on the machine that
measured them, so the worst ratio there is at most ``1 / K``; another CPU (other kernels, threads)
changes our rounding but not its size, and has a 3x margin. Both errors are stored per array in
``parity_noise.json`` beside this module, keyed by the fixture file's SHA-256, so a check needs no
float64 run; ``--measure-noise`` recomputes them (a float32 and a float64 pass) and rewrites the
entry. Why not a multiple of ``e_ref`` alone: measured on the shared fixtures our own float32 error
reaches 5.5x the reference's on some arrays (``post/match*/certainty``), so ``e_ref`` alone
under-estimates the noise. A fixture without an entry falls back to the stage rule ``1e-4``, and
``1e-3`` for the two finest refiners and the dense match fields (with a note to measure it).
Integer arrays (reciprocal nearest-neighbour pixel indices) must match exactly. ``tests/test_model.py``
injects real mistakes (a BatchNorm epsilon off by 10x, a half-pixel shift in one refiner's flow,
swapped decoder blocks) and checks that parity fails.

The ``post/*`` arrays (:func:`post_arrays`) are recomputed from *our* symmetric outputs, so they test the
whole chain; their integer pixel indices (reciprocal nearest neighbours) must match exactly.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import tempfile
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from spider_jax.fixtures import fixture_config, fixture_model
from spider_jax.matching.dense import match_single
from spider_jax.matching.reciprocal import extract_correspondences, fast_reciprocal_nns
from spider_jax.models.spider import Symmetric

FLOOR = 1e-4  # the smallest tolerance (relative to max|reference|) of any float array
K = 3.0  # tolerance = K x the measured noise (module docstring)
RTOL_FINE = 1e-3  # fallback for fixtures without measured noise: the finest refiners and dense matches
_FINE = re.compile(r"(refiner[21]/|/s[21]/|^post/match)")
MODES = ("eval", "official")
NOISE_TABLE = Path(__file__).with_name("parity_noise.json")


def load_fixture(npz_path: str | Path):
    """``(arrays, meta)`` of a fixture; ``meta`` is the JSON next to the ``.npz``."""
    npz_path = Path(npz_path)
    json_path = npz_path.with_suffix(".json")
    for p in (npz_path, json_path):
        if not p.is_file():
            raise FileNotFoundError(f"fixture file {p} not found (a fixture is a .npz plus a .json beside it)")
    try:
        meta = json.loads(json_path.read_text())
        arrays = dict(np.load(npz_path))
    except (ValueError, OSError) as e:
        raise ValueError(f"cannot parse fixture {npz_path}: {e}") from e
    for key in ("config", "manifest", "kinds"):
        if key not in meta:
            raise ValueError(f"{json_path} has no {key!r} entry; is it a model fixture?")
    return arrays, meta


def fixture_digest(npz_path: str | Path) -> str:
    h = hashlib.sha256()
    with open(npz_path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_noise_table(path: Path = NOISE_TABLE) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def fixture_noise(npz_path: str | Path, table: dict | None = None) -> dict | None:
    """``{'mode/array': (e_ref, e_ours)}`` measured for this fixture file, or ``None`` when it has no entry."""
    table = read_noise_table() if table is None else table
    entry = table.get(fixture_digest(npz_path))
    return None if entry is None else {k: tuple(v) for k, v in entry["arrays"].items()}


def tolerance(name: str, noise: dict | None = None) -> float:
    """Tolerance of array ``name`` (``mode/...``): from its measured noise, else the stage rule."""
    if noise is not None and name in noise:
        return max(FLOOR, K * sum(noise[name]))
    return RTOL_FINE if _FINE.search(name) else FLOOR


def _model(meta: dict, weights: str | None = None, x64: bool = False):
    """The fixture's model: a converted checkpoint (``--weights``) or the fixture rule's weights."""
    if weights:
        from spider_jax import checkpoint

        model = checkpoint.load(weights, expect_config=fixture_config(meta))
        if x64:
            raise ValueError("--x64 works with the fixture weight rule only")
        return model
    return fixture_model(meta, x64=x64)


def _nchw(x):
    return np.transpose(np.asarray(x), (0, 3, 1, 2))


def _tokens(x):
    x = np.asarray(x)
    return x.reshape(x.shape[0], -1, x.shape[-1])


def _positions(grid):
    ys, xs = np.meshgrid(np.arange(grid[0]), np.arange(grid[1]), indexing="ij")
    return np.stack([ys.ravel(), xs.ravel()], -1)[None]


def _warp_arrays(prefix: str, corresps: dict, out: dict) -> None:
    for s, rec in corresps.items():
        out[f"{prefix}/s{s}/flow"] = _nchw(rec["flow"])
        out[f"{prefix}/s{s}/certainty"] = np.asarray(rec["certainty"])[:, None]
        if s == 16:
            out[f"{prefix}/s16/gm_cls"] = _nchw(rec["gm_cls"])
            out[f"{prefix}/s16/gm_certainty"] = np.asarray(rec["gm_certainty"])[:, None]


def _desc_arrays(prefix: str, res: dict, out: dict) -> None:
    out[f"{prefix}/desc"] = np.asarray(res["desc"])
    out[f"{prefix}/desc_conf"] = np.asarray(res["desc_conf"])


# The official names of the symmetric outputs (``two_symmetric_inference``'s), as the fixtures store them
# (``sym/<name>/...``): the one place they appear. The official images are 1 and 2 (ours 0 and 1);
# ``corresps12`` is the warp 1 -> 2 and ``resXY`` the descriptors of image ``X`` from pass ``Y`` (pass 1:
# the order (1, 2), pass 2: (2, 1)). Head 1 describes the first image of an order, head 2 the second.
SYMMETRIC_FIXTURE_NAMES = {
    "warp_0to1": "corresps12",
    "warp_1to0": "corresps21",
    "desc0_0to1": "res11",
    "desc1_0to1": "res21",
    "desc1_1to0": "res22",
    "desc0_1to0": "res12",
}
WARP_FIELDS = ("warp_0to1", "warp_1to0")
DESC_FIELDS = ("desc0_0to1", "desc1_0to1", "desc1_1to0", "desc0_1to0")


def ours_by_fixture_name(fwd: dict, sym: Symmetric) -> dict:
    """Our outputs under the fixture's array names (fixture layouts: NCHW maps, tokens [B, N, C]).

    ``fwd`` is the order (0, 1) (:func:`first_order`), ``sym`` the symmetric pass. The fixtures number
    images from 1: our image ``k`` is their ``img{k + 1}``."""
    o: dict = {}
    for k, e in enumerate(fwd["encodings"], start=1):
        o[f"patch_embed/img{k}/tokens"] = np.asarray(e["patch_tokens"])
        o[f"patch_embed/img{k}/pos"] = _positions(e["grid"])
        o[f"encoder/img{k}/out"] = np.asarray(e["enc"])
        for i, blk in enumerate(np.asarray(e["enc_blocks"])):
            o[f"encoder/img{k}/block{i:02d}"] = blk
        for s, fw, fd in zip((1, 2, 4, 8), e["vgg_warp"], e["vgg_desc"]):
            o[f"vgg_warp/img{k}/s{s}"], o[f"vgg_desc/img{k}/s{s}"] = _tokens(fw), _tokens(fd)
    dec = fwd["decoder"]
    for k in (0, 1):
        o[f"decoder/embed/img{k + 1}"] = np.asarray(dec["embed"][k])
        o[f"decoder/img{k + 1}/out"] = np.asarray(dec["out"][k])
        for i, blk in enumerate(np.asarray(dec["blocks"][k])):
            o[f"decoder/img{k + 1}/block{i:02d}"] = blk
        o[f"feat16/img{k + 1}"] = _tokens(fwd["feat16"][k])
        for s, p in fwd["warp_proj"][k].items():
            o[f"warp/proj{s}/img{k + 1}"] = _nchw(p)
    c = fwd["corresps"]
    for s, rec in c.items():
        o[f"warp/refiner{s}/input"] = _nchw(rec["refiner_input"])
        o[f"warp/refiner{s}/delta_flow"] = _nchw(rec["delta_flow"])
        o[f"warp/refiner{s}/delta_certainty"] = np.asarray(rec["delta_certainty"])[:, None]
    o["warp/gp16_posterior"] = _nchw(c[16]["gp_posterior"])
    o["warp/embedding_decoder/gm_cls"] = _nchw(c[16]["gm_cls"])
    o["warp/embedding_decoder/gm_certainty"] = np.asarray(c[16]["gm_certainty"])[:, None]
    _warp_arrays("warp/out", c, o)
    for h, res in (("desc_head1", fwd["desc_view0"]), ("desc_head2", fwd["desc_view1"])):
        for name, v in res.items():
            v = np.asarray(v)
            o[f"{h}/out/{name}" if name in ("desc", "desc_conf") else f"{h}/{name}"] = (
                v if name in ("desc", "desc_conf") else (_nchw(v) if v.ndim == 4 else v[:, None])
            )
    for field in WARP_FIELDS:
        _warp_arrays(f"sym/{SYMMETRIC_FIXTURE_NAMES[field]}", getattr(sym, field), o)
    for field in DESC_FIELDS:
        _desc_arrays(f"sym/{SYMMETRIC_FIXTURE_NAMES[field]}", getattr(sym, field), o)
    return o


def post_arrays(sym: Symmetric) -> dict:
    """The official post-processing of a symmetric pass, under the fixtures' ``post/*`` names (batch item 0).

    ``match12`` / ``match21_inverse``: ``match_single`` of ``warp_0to1`` / ``warp_1to0`` (scale-1 flow and
    certainty with the scale-16 certainty); ``extract_correspondences_sub{8,16}``: descriptor matches of
    both orders; ``fast_reciprocal_NNs_sub{8,4}``: one-way reciprocal NN of the order (0, 1). The fixtures'
    ``xy1`` / ``xy2`` are pixel indices of our image 0 / image 1, int64 as the reference's.
    """
    o: dict = {}
    for name, c, inverse in (("match12", sym.warp_0to1, False), ("match21_inverse", sym.warp_1to0, True)):
        warp, cert = match_single(c[1]["flow"], c[1]["certainty"], c[16]["certainty"], inverse=inverse)
        o[f"post/{name}/warp"], o[f"post/{name}/certainty"] = np.asarray(warp[0]), np.asarray(cert[0])
    orders = (sym.desc0_0to1, sym.desc1_0to1, sym.desc0_1to0, sym.desc1_1to0)
    desc = [np.asarray(r["desc"][0]) for r in orders]
    conf = [np.asarray(r["desc_conf"][0]) for r in orders]
    for s in (8, 16):
        xy0, xy1, q = extract_correspondences(*desc, *conf, subsample=s)
        p = f"post/extract_correspondences_sub{s}/"
        o[p + "xy1"], o[p + "xy2"], o[p + "conf"] = xy0, xy1, q
    for s in (8, 4):
        p = f"post/fast_reciprocal_NNs_sub{s}/"
        o[p + "xy1"], o[p + "xy2"] = fast_reciprocal_nns(desc[0], desc[1], subsample=s)
    return o


def compare(ref: np.ndarray, ours: np.ndarray):
    """``(max_abs, rel)`` with ``rel = max_abs / max|ref|``; integers must match exactly."""
    if ref.shape != ours.shape:
        return np.inf, np.inf
    if np.issubdtype(ref.dtype, np.integer):
        err = float(np.max(np.abs(ref.astype(np.int64) - ours.astype(np.int64)))) if ref.size else 0.0
        return err, (np.inf if err else 0.0)
    err = float(np.max(np.abs(ref.astype(np.float64) - ours))) if ref.size else 0.0
    return err, err / max(float(np.max(np.abs(ref))), 1e-30)


def run_mode(model, arrays: dict, mode: str, dtype=np.float32):
    model.set_bn_mode(mode)
    img0 = np.transpose(arrays["input/img1"], (0, 2, 3, 1)).astype(dtype)
    img1 = np.transpose(arrays["input/img2"], (0, 2, 3, 1)).astype(dtype)
    sym = jax.device_get(nnx.jit(lambda m, a, b: m.symmetric(a, b, collect=True))(model, img0, img1))
    return {**ours_by_fixture_name(first_order(sym), sym), **post_arrays(sym)}


def first_order(sym: Symmetric) -> dict:
    """The order (0, 1) as ``model(img0, img1)`` returns it, read off the symmetric pass (one compile
    instead of two; ``tests/test_model.py`` checks that both are equal). With same-size images both
    orders ran as one batch ``[order (0, 1); order (1, 0)]``, so order (0, 1) is the first half."""
    (o, *rest) = sym.orders
    if rest:
        return {**o, "encodings": sym.encodings}

    def half(tree, axis=0):
        return jax.tree.map(lambda v: np.split(np.asarray(v), 2, axis=axis)[0], tree)

    dec = o["decoder"]
    fwd = {k: half(o[k]) for k in ("corresps", "desc_view0", "desc_view1", "feat16", "warp_proj")}
    fwd["decoder"] = {"embed": half(dec["embed"]), "out": half(dec["out"]), "blocks": half(dec["blocks"], 1)}
    return {**fwd, "encodings": sym.encodings}


def _rel_errors(reference: dict, ours: dict) -> dict:
    """``compare``'s relative error per shared float array name."""
    out = {}
    for name, ref in reference.items():
        if name in ours and not np.issubdtype(np.asarray(ref).dtype, np.integer):
            out[name] = compare(np.asarray(ref), np.asarray(ours[name]))[1]
    return out


def measure_noise(fixture: str | Path, modes=MODES, table_path: Path = NOISE_TABLE) -> dict:
    """Measure ``(e_ref, e_ours)`` of every float array of ``fixture`` (a float32 pass, then a float64
    pass of the same weights) and store them in ``table_path`` under the fixture's SHA-256."""
    arrays, meta = load_fixture(fixture)
    f32 = {}
    model = fixture_model(meta)
    for mode in modes:
        f32.update({f"{mode}/{k}": v for k, v in run_mode(model, arrays, mode).items()})
    del model
    jax.config.update("jax_enable_x64", True)
    try:
        model = fixture_model(meta, x64=True)
        f64 = {}
        for mode in modes:
            f64.update({f"{mode}/{k}": v for k, v in run_mode(model, arrays, mode, np.float64).items()})
    finally:
        jax.config.update("jax_enable_x64", False)
    reference = {k: arrays[k] for k in f64 if k in arrays}
    e_ref = _rel_errors(reference, f64)
    # e_ours relative to max|reference|, as every parity error is
    e_ours = {k: compare(np.asarray(f64[k]), np.asarray(f32[k]))[0] / max(float(np.max(np.abs(reference[k]))), 1e-30)
              for k in e_ref}  # fmt: skip
    entry = {
        "fixture": Path(fixture).name,
        "modes": list(modes),
        "arrays": {k: [float(f"{e_ref[k]:.3e}"), float(f"{e_ours[k]:.3e}")] for k in sorted(e_ref)},
    }
    table = read_noise_table(table_path)
    table[fixture_digest(fixture)] = entry
    _write_json_atomic(table_path, table)
    return entry


def _write_json_atomic(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=0, sort_keys=True)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spider_jax.parity", description=__doc__.split("\n\n")[0])
    ap.add_argument("fixture", help="a model fixture .npz (its .json must sit beside it)")
    ap.add_argument("--mode", choices=(*MODES, "both"), default="both", help="BatchNorm mode(s) to check")
    ap.add_argument("--weights", help="a converted spider_jax checkpoint instead of the fixture weight rule")
    ap.add_argument("--x64", action="store_true", help="run the port in float64 (shows the reference's own noise)")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every array, not only failures")
    what = f"measure this fixture's float32 noise (a float32 and a float64 pass) into {NOISE_TABLE.name}"
    ap.add_argument("--measure-noise", action="store_true", help=what)
    args = ap.parse_args(argv)
    modes = MODES if args.mode == "both" else (args.mode,)
    if args.measure_noise:
        if args.weights or args.x64:
            print("error: --measure-noise uses the fixture weight rule and runs both precisions", file=sys.stderr)
            return 2
        try:
            entry = measure_noise(args.fixture, modes)
        except (FileNotFoundError, ValueError, KeyError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"{Path(args.fixture).name}: measured the noise of {len(entry['arrays'])} arrays into {NOISE_TABLE}")
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    try:
        arrays, meta = load_fixture(args.fixture)
        model = _model(meta, args.weights, args.x64)
        noise = fixture_noise(args.fixture)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    compared, skipped, worst, headroom, failed = 0, {}, (0.0, ""), (0.0, ""), []
    for mode in modes:
        ours = run_mode(model, arrays, mode, np.float64 if args.x64 else np.float32)
        for name in sorted(k for k in arrays if k.startswith(mode + "/")):
            short = name[len(mode) + 1 :]
            if short not in ours:
                skipped[name] = "no counterpart"
                continue
            err, rel = compare(arrays[name], ours[short])
            compared += 1
            tol = 0.0 if np.issubdtype(arrays[name].dtype, np.integer) else tolerance(name, noise)
            ok = rel <= tol
            if rel > worst[0]:
                worst = (rel, name)
            if tol and rel / tol > headroom[0]:
                headroom = (rel / tol, name)
            if not ok:
                failed.append(name)
            if args.verbose or not ok:
                print(f"{'ok  ' if ok else 'FAIL'} {name:60s} max_abs={err:.3e} rel={rel:.3e} tol={tol:.1e}")
    reasons: dict = {}
    for r in skipped.values():
        reasons[r] = reasons.get(r, 0) + 1
    why = ", ".join(f"{n} {r}" for r, n in reasons.items()) or "none"
    if noise is None:
        rule = f"stage rule {FLOOR:g} ({RTOL_FINE:g} scales 2, 1, dense matches; no measured noise: --measure-noise)"
    else:
        rule = f"measured noise, max({FLOOR:g}, {K:g} x (e_ref + e_ours))"
    print(
        f"{Path(args.fixture).name}: compared {compared} arrays, {len(failed)} failed, skipped {len(skipped)} "
        f"({why}); worst rel error {worst[0]:.2e} ({worst[1]}); worst error/tolerance {headroom[0]:.2f} "
        f"({headroom[1]}); tolerance: {rule}"
    )
    return 0 if not failed and compared else 1


if __name__ == "__main__":
    sys.exit(main())
