"""Parity tool: compare spider_jax against the official PyTorch outputs stored in a fixture.

    python -m spider_jax.parity FIXTURE.npz [--mode eval|official|both] [--weights CKPT_DIR] [-v]

Builds the model from the fixture's JSON (constructor string + the key → shape manifest, so unseen
depths, widths and image sizes work), fills the weights by the fixture rule (or loads a converted
checkpoint), runs every stage the fixture records and prints, per array, the max absolute error and
the error relative to the reference's largest magnitude. The last line counts compared and skipped
arrays and gives the worst relative error; the exit status is 0 only when every compared array is
within tolerance.

Tolerance: ``error / max|reference| <= 1e-4`` for every array, except the outputs of the two finest
refiners (scales 2 and 1, and the warps/certainties they produce), where it is ``1e-3``. There the
float32 reference itself is that far from exact arithmetic: ``--x64`` runs our port in float64, and on
``tiny`` (official BatchNorm mode, where 24-channel batch statistics of one image amplify rounding)
the exact port differs from the reference by up to 3.5e-4 at ``refiner1`` while every coarser array
agrees to < 1e-4. The fixtures' README expects "1e-4–1e-3 after the refiners". The dense match fields
(``post/match*``) are functions of the scale-1 outputs and get the same ``1e-3``.

The ``post/*`` arrays (:func:`post_arrays`) are recomputed from *our* symmetric outputs, so they test the
whole chain; their integer pixel indices (reciprocal nearest neighbours) must match exactly.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from spider_jax.config import config_from_shapes
from spider_jax.convert.load import model_from_pure_dict, torch_to_pure_dict
from spider_jax.convert.rule import rule_state_dict
from spider_jax.matching.dense import match_single
from spider_jax.matching.reciprocal import extract_correspondences, fast_reciprocal_nns

RTOL = 1e-4  # float32 port: error / max|reference| per array
RTOL_FINE = 1e-3  # outputs of the scale-2 and scale-1 refiners (see the module docstring)
_FINE = re.compile(r"(refiner[21]/|/s[21]/|^post/match)")
MODES = ("eval", "official")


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


def tolerance(name: str) -> float:
    return RTOL_FINE if _FINE.search(name) else RTOL


def build_model(meta: dict, weights: str | None = None, x64: bool = False):
    cfg = config_from_shapes({k: v[0] for k, v in meta["manifest"].items()}, meta["config"])
    if weights:
        from spider_jax import checkpoint

        model = checkpoint.load(weights, expect_config=cfg)
        if x64:
            raise ValueError("--x64 works with the fixture weight rule only")
        return model
    pure, _ = torch_to_pure_dict(cfg, rule_state_dict(meta["manifest"], meta["kinds"]))
    if x64:
        pure = jax.tree.map(lambda a: a.astype(np.float64) if a.dtype == np.float32 else a, pure)
    return model_from_pure_dict(cfg, pure)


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


def ours_by_fixture_name(fwd: dict, sym: dict) -> dict:
    """Our outputs under the fixture's array names (fixture layouts: NCHW maps, tokens [B, N, C])."""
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
    for h, res in (("desc_head1", fwd["res_a"]), ("desc_head2", fwd["res_b"])):
        for name, v in res.items():
            v = np.asarray(v)
            o[f"{h}/out/{name}" if name in ("desc", "desc_conf") else f"{h}/{name}"] = (
                v if name in ("desc", "desc_conf") else (_nchw(v) if v.ndim == 4 else v[:, None])
            )
    _warp_arrays("sym/corresps12", sym["corresps12"], o)
    _warp_arrays("sym/corresps21", sym["corresps21"], o)
    for r in ("res11", "res21", "res22", "res12"):
        _desc_arrays(f"sym/{r}", sym[r], o)
    return o


def post_arrays(sym: dict) -> dict:
    """The official post-processing of a symmetric pass, under the fixtures' ``post/*`` names (batch item 0).

    ``match12`` / ``match21_inverse``: ``match_single`` of each direction's scale-1 flow and certainty with
    its scale-16 certainty; ``extract_correspondences_sub{8,16}``: descriptor matches of both orders
    (pairs (res11, res21) and (res12, res22)); ``fast_reciprocal_NNs_sub{8,4}``: one-way reciprocal NN of
    (res11, res21). Integer pixel indices are int64, as the reference's.
    """
    o: dict = {}
    for name, c, inverse in (("match12", sym["corresps12"], False), ("match21_inverse", sym["corresps21"], True)):
        warp, cert = match_single(c[1]["flow"], c[1]["certainty"], c[16]["certainty"], inverse=inverse)
        o[f"post/{name}/warp"], o[f"post/{name}/certainty"] = np.asarray(warp[0]), np.asarray(cert[0])
    desc = {r: np.asarray(sym[r]["desc"][0]) for r in ("res11", "res21", "res12", "res22")}
    conf = {r: np.asarray(sym[r]["desc_conf"][0]) for r in ("res11", "res21", "res12", "res22")}
    for s in (8, 16):
        xy1, xy2, q = extract_correspondences(*desc.values(), *conf.values(), subsample=s)
        p = f"post/extract_correspondences_sub{s}/"
        o[p + "xy1"], o[p + "xy2"], o[p + "conf"] = xy1, xy2, q
    for s in (8, 4):
        p = f"post/fast_reciprocal_NNs_sub{s}/"
        o[p + "xy1"], o[p + "xy2"] = fast_reciprocal_nns(desc["res11"], desc["res21"], subsample=s)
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
    img1 = np.transpose(arrays["input/img1"], (0, 2, 3, 1)).astype(dtype)
    img2 = np.transpose(arrays["input/img2"], (0, 2, 3, 1)).astype(dtype)
    sym = jax.device_get(nnx.jit(lambda m, a, b: m.symmetric(a, b, collect=True))(model, img1, img2))
    return {**ours_by_fixture_name(first_order(sym), sym), **post_arrays(sym)}


def first_order(sym: dict) -> dict:
    """The order (1, 2) as ``model(img1, img2)`` returns it, read off the symmetric pass (one compile
    instead of two; ``tests/test_model.py`` checks that both are equal). With same-size images both
    orders ran as one batch ``[order 12; order 21]``, so order 12 is the first half."""
    (o, *rest) = sym["orders"]
    if rest:
        return {**o, "encodings": sym["encodings"]}

    def half(tree, axis=0):
        return jax.tree.map(lambda v: np.split(np.asarray(v), 2, axis=axis)[0], tree)

    dec = o["decoder"]
    fwd = {k: half(o[k]) for k in ("corresps", "res_a", "res_b", "feat16", "warp_proj")}
    fwd["decoder"] = {"embed": half(dec["embed"]), "out": half(dec["out"]), "blocks": half(dec["blocks"], 1)}
    return {**fwd, "encodings": sym["encodings"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m spider_jax.parity", description=__doc__.split("\n\n")[0])
    ap.add_argument("fixture", help="a model fixture .npz (its .json must sit beside it)")
    ap.add_argument("--mode", choices=(*MODES, "both"), default="both", help="BatchNorm mode(s) to check")
    ap.add_argument("--weights", help="a converted spider_jax checkpoint instead of the fixture weight rule")
    ap.add_argument("--x64", action="store_true", help="run the port in float64 (shows the reference's own noise)")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every array, not only failures")
    args = ap.parse_args(argv)
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    try:
        arrays, meta = load_fixture(args.fixture)
        model = build_model(meta, args.weights, args.x64)
    except (FileNotFoundError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    modes = MODES if args.mode == "both" else (args.mode,)
    compared, skipped, worst, failed = 0, {}, (0.0, ""), []
    for mode in modes:
        ours = run_mode(model, arrays, mode, np.float64 if args.x64 else np.float32)
        for name in sorted(k for k in arrays if k.startswith(mode + "/")):
            short = name[len(mode) + 1 :]
            if short not in ours:
                skipped[name] = "no counterpart"
                continue
            err, rel = compare(arrays[name], ours[short])
            compared += 1
            ok = rel <= tolerance(short)
            if rel > worst[0]:
                worst = (rel, name)
            if not ok:
                failed.append(name)
            if args.verbose or not ok:
                print(f"{'ok  ' if ok else 'FAIL'} {name:60s} max_abs={err:.3e} rel={rel:.3e}")
    reasons: dict = {}
    for r in skipped.values():
        reasons[r] = reasons.get(r, 0) + 1
    why = ", ".join(f"{n} {r}" for r, n in reasons.items()) or "none"
    print(
        f"{Path(args.fixture).name}: compared {compared} arrays, {len(failed)} failed, skipped {len(skipped)} "
        f"({why}); worst rel error {worst[0]:.2e} ({worst[1]}); tolerance {RTOL:g} ({RTOL_FINE:g} scales 2, 1, "
        "dense matches)"
    )
    return 0 if not failed and compared else 1


if __name__ == "__main__":
    sys.exit(main())
