"""Parity tool: compare spider_jax against the official PyTorch outputs stored in a fixture.

    spider-parity FIXTURE.npz [--mode eval|official|both] [--weights CKPT_DIR] [-v]
    python -m spider_jax.parity FIXTURE.npz ...     # the same command (spider_jax.cli.parity)

Builds the model from the fixture's JSON (constructor string + the key → shape manifest, so unseen
depths, widths and image sizes work), fills the weights by the fixture rule (or loads a converted
checkpoint), runs every stage the fixture records and prints, per array, the max absolute error and
the error relative to the reference's largest magnitude. The last line counts compared and skipped
arrays, gives the worst relative error and the worst ratio error / tolerance (the headroom: below 1
passes); the exit status is 0 only when every compared array is within its tolerance.

**Tolerance, from measured noise.** Two float32 implementations of the same network differ by rounding,
and by how much depends on the array (~1e-6 after the encoder, up to ~1e-3 after the finest refiners,
where per-call BatchNorm statistics of a few channels amplify it), so one fixed bound is either too loose
early or too tight late. Each float array ``a`` therefore gets a tolerance (relative to its largest
magnitude) built from float32 noise, where "exact" is this port run in float64 (``--x64``):

*Shared fixtures* (``SHARED_FIXTURES``) have an entry in ``parity_noise.json`` (keyed by the file's
SHA-256) with ``e_ref = |reference - exact|`` and ``e_ours = |ours_float32 - exact|`` per array:

    tol(a) = max(FLOOR, K * (e_ref(a) + e_ours(a))),    FLOOR = 1e-4, K = 3

so, by the triangle inequality, the worst ratio on the measuring machine is at most ``1 / K``.

*Any other fixture* is judged without its reference outputs (they are the answer being checked: an
``e_ref`` taken from them would let a port with a real mistake pass itself). A float64 pass of the port
on its inputs gives ``e_ours(a)``; the reference's error is bounded per array class (:func:`noise_class`)
by what the shared fixtures taught: ``rho(c)``, the largest ``e_ref / e_ours``, and ``e_max(c)``, the
largest ``e_ref`` (:func:`learnt_bounds`):

    tol(a) = max(FLOOR, K * (e_ours(a) + max(rho(c) * e_ours(a), e_max(c))))

``rho * e_ours`` follows the fixture's size (noise grows with the image and the depth), ``e_max`` keeps the
bound from dropping below the reference's noise on the shared fixtures; ``e_ours`` enters both rules
because our float32 error exceeds the reference's on some arrays. With ``--weights`` or ``--x64`` there is
no float64 pass, and such a fixture falls back to the stage rule ``FLOOR``, ``RTOL_FINE`` for the two
finest refiners and the dense match fields (``_FINE``). Integer arrays (reciprocal nearest-neighbour pixel
indices) must match exactly. The figures behind these choices (headroom on unseen official dumps,
planted errors, where our extra noise comes from): docs/PARITY.md, "Measurements behind the tolerance".

``--measure-noise`` (maintainers only; it refuses files other than the shared fixtures' names) measures
and stores a shared fixture's ``(e_ref, e_ours)``. The ``post/*`` arrays (:func:`post_arrays`) are
recomputed from *our* both-orders outputs, so they test the whole chain. So are a ``--res high`` fixture's
``high/*`` arrays (:func:`high_arrays`): our fine-size warps seeded by our 512 pass, and our crop pairs
seeded by our coarse matches; crop windows, pairs and matches are integers and must agree exactly.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
from pathlib import Path

import jax
import numpy as np
from flax import nnx

from spider_jax import inference
from spider_jax.config import config_from_meta
from spider_jax.fixtures import fixture_model
from spider_jax.matching import crops
from spider_jax.matching.dense import match_single
from spider_jax.matching.reciprocal import extract_correspondences, fast_reciprocal_nns
from spider_jax.models.spider import BothOrders

FLOOR = 1e-4  # the smallest tolerance (relative to max|reference|) of any float array
K = 3.0  # tolerance = K x the measured noise (module docstring)
RTOL_FINE = 1e-3  # fallback for fixtures without measured noise: the finest refiners and dense matches
# Searched in full names, which start with the BatchNorm mode (``official/post/match12/certainty``).
_FINE = re.compile(r"(refiner[21]/|/s[21]/|(^|/)post/match)")
MODES = ("eval", "official")
NOISE_TABLE = Path(__file__).with_name("parity_noise.json")
# The fixtures whose stored noise teaches the rule for unseen fixtures (../shared/fixtures, made by the
# project's reference dump of the official code). Other entries of the table, if any, are ignored there.
SHARED_FIXTURES = ("micro.npz", "tiny.npz", "tiny_portrait.npz", "tiny_mixed.npz")
# Name classes: the mode prefix goes, image / block / pass indices become ``*`` (scales stay: noise grows
# ~100x from scale 16 to scale 1).
_CLASS_SUBS = tuple(
    (re.compile(a), b)
    for a, b in (
        (r"img\d+", "img*"),
        (r"block\d+", "block*"),
        (r"corresps\d+", "corresps*"),
        (r"/res\d+/", "/res*/"),
        (r"desc_head\d", "desc_head*"),
    )
)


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


def noise_class(name: str) -> str:
    """The class of array ``name`` whose stored noise bounds an unseen fixture's: ``official/sym/res12/desc``
    -> ``sym/res*/desc``, ``eval/decoder/img2/block01`` -> ``decoder/img*/block*``."""
    name = name.split("/", 1)[1] if name.split("/", 1)[0] in MODES else name
    for pattern, repl in _CLASS_SUBS:
        name = pattern.sub(repl, name)
    return name


def learnt_bounds(table: dict | None = None) -> dict:
    """``{class: (rho, e_max)}`` from the shared fixtures' stored noise (both modes, every image and block):
    ``rho`` = the largest ratio ``e_ref / e_ours`` (the reference's float32 error per unit of ours), ``e_max``
    = the largest ``e_ref``; key ``None``: the largest ``rho`` of any class (for names no shared fixture has)."""
    table = read_noise_table() if table is None else table
    out: dict = {}
    for entry in table.values():
        if entry.get("fixture") not in SHARED_FIXTURES:
            continue
        for name, (e_ref, e_ours) in entry["arrays"].items():
            c = noise_class(name)
            rho, e_max = out.get(c, (0.0, 0.0))
            out[c] = (max(rho, e_ref / e_ours if e_ours > 0 else 0.0), max(e_max, e_ref))
    out[None] = (max((v[0] for v in out.values()), default=1.0), 0.0)
    return out


def unseen_tolerance(name: str, e_ours: float, bounds: dict) -> float:
    """Tolerance of array ``name`` of a fixture without stored noise, from our own float32 error ``e_ours``
    on its inputs (no reference output): ``max(FLOOR, K * (e_ours + max(rho * e_ours, e_max)))``."""
    rho, e_max = bounds.get(noise_class(name), bounds[None])
    return max(FLOOR, K * (e_ours + max(rho * e_ours, e_max)))


def tolerance(name: str, noise: dict | None = None, e_ours: dict | None = None, bounds: dict | None = None) -> float:
    """Tolerance of array ``name`` (``mode/...``): its stored noise (a shared fixture), else the unseen-fixture
    rule from ``e_ours`` (``{name: our float32 error}``) and the learnt ``bounds``, else the stage rule."""
    if noise is not None and name in noise:
        return max(FLOOR, K * sum(noise[name]))
    if e_ours is not None and name in e_ours and np.isfinite(e_ours[name]):
        return unseen_tolerance(name, e_ours[name], learnt_bounds() if bounds is None else bounds)
    return RTOL_FINE if _FINE.search(name) else FLOOR


def our_noise(f32: dict, f64: dict) -> dict:
    """``e_ours`` per float array: ``max|ours_float32 - ours_float64| / max|ours_float64|`` (no reference
    involved); ``inf`` where the two passes disagree in shape (e.g. a different number of matches)."""
    out = {}
    for k, exact in f64.items():
        exact = np.asarray(exact)
        if k not in f32 or np.issubdtype(exact.dtype, np.integer):
            continue
        approx = np.asarray(f32[k])
        if approx.shape != exact.shape:
            out[k] = np.inf
            continue
        err = float(np.max(np.abs(approx.astype(np.float64) - exact))) if exact.size else 0.0
        out[k] = err / max(float(np.max(np.abs(exact))) if exact.size else 0.0, 1e-30)
    return out


def run_x64(meta: dict, arrays: dict, modes) -> dict:
    """Our float64 outputs (``{'mode/name': array}``) of the fixture's inputs, fixture-rule weights."""
    jax.config.update("jax_enable_x64", True)
    try:
        model = fixture_model(meta, x64=True)
        out = {}
        for mode in modes:
            out.update({f"{mode}/{k}": v for k, v in run_mode(model, arrays, mode, np.float64).items()})
        return out
    finally:
        jax.config.update("jax_enable_x64", False)


def build_model(meta: dict, weights: str | None = None, x64: bool = False):
    """The fixture's model: a converted checkpoint (``--weights``) or the fixture rule's weights."""
    if weights:
        from spider_jax import checkpoint

        model = checkpoint.load(weights, expect_config=config_from_meta(meta))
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


# The official names of the both-orders outputs (``two_symmetric_inference``'s), as the fixtures store them
# (``sym/<name>/...``): the one place they appear. The official images are 1 and 2 (ours 0 and 1);
# ``corresps12`` is the warp 1 -> 2 and ``resXY`` the descriptors of image ``X`` from pass ``Y`` (pass 1:
# the order (1, 2), pass 2: (2, 1)). Head 1 describes the first image of an order, head 2 the second.
BOTH_ORDERS_FIXTURE_NAMES = {
    "warp_0to1": "corresps12",
    "warp_1to0": "corresps21",
    "desc0_0to1": "res11",
    "desc1_0to1": "res21",
    "desc1_1to0": "res22",
    "desc0_1to0": "res12",
}
WARP_FIELDS = ("warp_0to1", "warp_1to0")
DESC_FIELDS = ("desc0_0to1", "desc1_0to1", "desc1_1to0", "desc0_1to0")


def ours_by_fixture_name(fwd: dict, both: BothOrders) -> dict:
    """Our outputs under the fixture's array names (fixture layouts: NCHW maps, tokens [B, N, C]).

    ``fwd`` is the order (0, 1) (:func:`first_order`), ``both`` the both-orders pass. The fixtures number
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
        _warp_arrays(f"sym/{BOTH_ORDERS_FIXTURE_NAMES[field]}", getattr(both, field), o)
    for field in DESC_FIELDS:
        _desc_arrays(f"sym/{BOTH_ORDERS_FIXTURE_NAMES[field]}", getattr(both, field), o)
    return o


def post_arrays(both: BothOrders) -> dict:
    """The official post-processing of a both-orders pass, under the fixtures' ``post/*`` names (batch item 0).

    ``match12`` / ``match21_inverse``: ``match_single`` of ``warp_0to1`` / ``warp_1to0`` (scale-1 flow and
    certainty with the scale-16 certainty); ``extract_correspondences_sub{8,16}``: descriptor matches of
    both orders; ``fast_reciprocal_NNs_sub{8,4}``: one-way reciprocal NN of the order (0, 1). The fixtures'
    ``xy1`` / ``xy2`` are pixel indices of our image 0 / image 1, int64 as the reference's.
    """
    o: dict = {}
    for name, c, inverse in (("match12", both.warp_0to1, False), ("match21_inverse", both.warp_1to0, True)):
        warp, cert = match_single(c[1]["flow"], c[1]["certainty"], c[16]["certainty"], inverse=inverse)
        o[f"post/{name}/warp"], o[f"post/{name}/certainty"] = np.asarray(warp[0]), np.asarray(cert[0])
    orders = (both.desc0_0to1, both.desc1_0to1, both.desc0_1to0, both.desc1_1to0)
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


def _fine_inputs(arrays: dict, dtype) -> tuple:
    """The fine images (NHWC, ``dtype``), their ``(H, W)`` and the crop windows' long side of a ``--res high``
    fixture (``input/fine/*``)."""
    imgs = [np.transpose(arrays[f"input/fine/img{i}"], (0, 2, 3, 1)).astype(dtype) for i in (1, 2)]
    return imgs, [im.shape[1:3] for im in imgs], int(arrays["input/fine/crop_maxdim"])


def _fine_cnn1(model, img0, img1) -> list:
    """``cnn1`` on the fine images as :meth:`SPIDER.refine_highres` runs it (same-size images as one batch,
    official-mode statistics pooled over the pair, as the official ``_encode_image_pairs_upsample``)."""
    if img0.shape == img1.shape:
        feats = nnx.jit(lambda m, x: m.cnn1(x, 2))(model, np.concatenate([img0, img1]))
        return [[np.asarray(f)[k : k + 1] for f in feats] for k in (0, 1)]
    return [[np.asarray(f) for f in nnx.jit(lambda m, x: m.cnn1(x))(model, img)] for img in (img0, img1)]


def high_arrays(model, arrays: dict, both: BothOrders, dtype=np.float32) -> dict:
    """Our high-resolution path (``res='high'``) under a ``--res high`` fixture's ``high/*`` names, seeded by
    ``both`` (our low-resolution pass of the fixture's coarse images): ``cnn1`` on the fine images, the
    upsample-mode warps of both directions (:meth:`SPIDER.refine_highres`), ``match_single`` with the
    low-resolution scale-16 certainty, and the crop pairs (:func:`crop_arrays`) seeded by our stride-8 coarse
    descriptor matches scaled to the fine images."""
    (img0, img1), shapes, maxdim = _fine_inputs(arrays, dtype)
    o: dict = {}
    for k, feats in enumerate(_fine_cnn1(model, img0, img1), start=1):
        for s, f in zip((1, 2, 4, 8), feats):
            o[f"high/vgg_warp/img{k}/s{s}"] = _tokens(f)
    seeds = [{k: c[1][k] for k in ("flow", "certainty")} for c in (both.warp_0to1, both.warp_1to0)]
    refine = nnx.jit(lambda m, a, b, s0, s1: m.refine_highres(a, b, s0, s1))
    c01, c10 = jax.device_get(refine(model, img0, img1, *seeds))
    for name, c, low, inverse in (("12", c01, both.warp_0to1, False), ("21", c10, both.warp_1to0, True)):
        _warp_arrays(f"high/corresps{name}", c, o)
        warp, cert = match_single(c[1]["flow"], c[1]["certainty"], low[16]["certainty"], inverse=inverse)
        m = "match12" if name == "12" else "match21_inverse"
        o[f"high/{m}/warp"], o[f"high/{m}/certainty"] = np.asarray(warp[0]), np.asarray(cert[0])
    orders = (both.desc0_0to1, both.desc1_0to1, both.desc0_1to0, both.desc1_1to0)
    xy0, xy1, _ = extract_correspondences(
        *(np.asarray(r[k][0]) for k in ("desc", "desc_conf") for r in orders), subsample=8
    )
    coarse = [np.asarray(r["desc"]).shape[1:3] for r in orders[:2]]
    for k, (xy, (hc, wc), (hf, wf)) in enumerate(zip((xy0, xy1), coarse, shapes), start=1):
        o[f"high/coarse/kpts{k}"] = np.stack([np.float32(wf / wc) * xy[:, 0], np.float32(hf / hc) * xy[:, 1]], -1)
    o.update(crop_arrays(model, (img0[0], img1[0]), (o["high/coarse/kpts1"], o["high/coarse/kpts2"]), maxdim))
    return o


def crop_arrays(model, bigs: tuple, kpts: tuple, maxdim: int) -> dict:
    """The crop pairs of ``res='high'`` under the fixture's ``high/crops/*`` and ``high/fine/*`` names: the
    window grids of both fine images ``bigs`` (``[H, W, 3]``), the window pairs that coarse matches ``kpts``
    select (:func:`~spider_jax.matching.crops.select_crop_pairs`, in greedy order), the descriptor heads on each
    pair (one order), each pair's reciprocal matches (window pixels, seeds in image 1's window) and the merged
    matches of :func:`spider_jax.inference.crop_pair_matches` (the path ``SpiderMatcher`` runs)."""
    shapes, p, o = [b.shape[:2] for b in bigs], model.cfg.patch_size, {}
    for k, shape in enumerate(shapes, start=1):
        size = crops.crop_resolution(*shape, maxdim, p)
        o[f"high/crops/grid{k}"] = crops.fit_windows(crops.window_grid(*shape, maxdim, 0.5), *shape, size)
    cells = crops.select_crop_pairs(*shapes, *kpts, maxdim, patch=p)
    o["high/crops/cells1"], o["high/crops/cells2"] = cells
    if not len(cells[0]):
        o["high/fine/xy1"], o["high/fine/xy2"] = kpts
        return o
    cut = [np.stack([crops.cut(b, c) for c in cs]) for b, cs in zip(bigs, cells)]
    d0, q0, d1, q1 = inference.crop_descriptors(model, *cut)
    for k, (d, q) in enumerate(((d0, q0), (d1, q1)), start=1):
        o[f"high/crops/desc{k}"], o[f"high/crops/desc_conf{k}"] = d, q
    pairs = [fast_reciprocal_nns(d1[k], d0[k], subsample=8) for k in range(len(d0))]
    o["high/crops/xy1"] = np.concatenate([x0 for _, x0 in pairs])
    o["high/crops/xy2"] = np.concatenate([x1 for x1, _ in pairs])
    o["high/crops/counts"] = np.array([len(x0) for _, x0 in pairs], np.int64)
    (m0, m1, conf), _ = inference.crop_pair_matches(model, *bigs, *kpts, maxdim)
    o["high/fine/xy1"], o["high/fine/xy2"], o["high/fine/conf"] = m0, m1, conf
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
    both = jax.device_get(nnx.jit(lambda m, a, b: m.both_orders(a, b, collect=True))(model, img0, img1))
    high = high_arrays(model, arrays, both, dtype) if "input/fine/img1" in arrays else {}
    return {**ours_by_fixture_name(first_order(both), both), **post_arrays(both), **high}


def first_order(both: BothOrders) -> dict:
    """The order (0, 1) as ``model(img0, img1)`` returns it, read off the both-orders pass (one compile
    instead of two; ``tests/test_model.py`` checks that both are equal). With same-size images both
    orders ran as one batch ``[order (0, 1); order (1, 0)]``, so order (0, 1) is the first half."""
    (o, *rest) = both.orders
    if rest:
        return {**o, "encodings": both.encodings}

    def half(tree, axis=0):
        return jax.tree.map(lambda v: np.split(np.asarray(v), 2, axis=axis)[0], tree)

    dec = o["decoder"]
    fwd = {k: half(o[k]) for k in ("corresps", "desc_view0", "desc_view1", "feat16", "warp_proj")}
    fwd["decoder"] = {"embed": half(dec["embed"]), "out": half(dec["out"]), "blocks": half(dec["blocks"], 1)}
    return {**fwd, "encodings": both.encodings}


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
    f64 = run_x64(meta, arrays, modes)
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


if __name__ == "__main__":  # python -m spider_jax.parity: the command (spider-parity) lives in spider_jax.cli
    from spider_jax.cli.parity import main

    raise SystemExit(main())
