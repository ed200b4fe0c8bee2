"""Model tests: parity with the official outputs, shapes, batching, BatchNorm modes, bad input."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from spider_jax import parity
from spider_jax.cli import parity as parity_cli
from spider_jax.config import SpiderConfig, config_from_shapes
from spider_jax.geometry.coords import normalized_grid
from spider_jax.models.warp_head import GP, cls_to_flow_refine
from spider_jax.ops.correlation import local_correlation

from .conftest import DATA, shared_fixture

FUNCS = np.load(DATA / "functions.npz")


def nhwc(x):
    return jnp.asarray(np.transpose(x, (0, 2, 3, 1)))


def test_parity_micro_both_modes(capsys):
    assert parity_cli.main([str(DATA / "micro.npz")]) == 0
    assert "0 failed" in capsys.readouterr().out


@pytest.mark.parametrize("name", ["tiny", "tiny_portrait", "tiny_mixed"])
def test_parity_tiny_fixtures(name, capsys):
    path = shared_fixture(f"{name}.npz")
    assert parity_cli.main([str(path)]) == 0, capsys.readouterr().out
    assert "tolerance: stored noise" in capsys.readouterr().out  # the fixture has a noise-table entry


def test_parity_noise_table_covers_the_bundled_fixture():
    """The bundled micro fixture's tolerances come from measured noise, and the rule has its floor."""
    noise = parity.fixture_noise(DATA / "micro.npz")
    assert noise is not None, "micro.npz has no entry in parity_noise.json: run --measure-noise"
    assert len(noise) >= 180 and all(len(v) == 2 and min(v) >= 0 for v in noise.values())
    fine = "eval/warp/refiner1/delta_flow"
    assert parity.tolerance(fine, noise) == max(parity.FLOOR, parity.K * sum(noise[fine]))
    assert parity.tolerance("eval/encoder/img1/out", noise) == parity.FLOOR  # exact-ish early stages: the floor
    assert parity.tolerance("eval/warp/refiner1/delta_flow", None) == parity.RTOL_FINE  # fallback stage rule


def _inject(monkeypatch, mutate):
    """Make the parity tool build the micro model and then apply ``mutate(model)`` to it."""
    build = parity.fixture_model

    def build_and_mutate(*args, **kwargs):
        model = build(*args, **kwargs)
        mutate(model)
        return model

    monkeypatch.setattr(parity, "fixture_model", build_and_mutate)


def _failed(out: str) -> set[str]:
    return {line.split()[1] for line in out.splitlines() if line.startswith("FAIL")}


def _bn_eps_10x(model):
    from spider_jax.models.layers import BatchNorm

    for _, m in nnx.iter_graph(model):
        if isinstance(m, BatchNorm):
            m.eps = 10 * m.eps


def _swap_decoder_blocks(model):
    stack = model.backbone.dec_blocks
    nnx.update(stack, jax.tree.map(lambda v: v[::-1], nnx.state(stack)))


def _half_pixel_shift_refiner2(model, monkeypatch):
    """Refiner 2's flow moves by half a full-resolution pixel in x (1 / W in normalized coordinates):
    its flow delta is scaled by ``s / (4 W)``, so the delta moves by ``4 / s = 2``."""
    from spider_jax.models.warp_head import ConvRefiner

    model.warp_head.refiners["s2"].injected_shift = 2.0  # a static attribute: survives nnx.jit's copies
    call = ConvRefiner.__call__

    def shifted(self, fa, fb, flow):
        delta, dcert, d = call(self, fa, fb, flow)
        return delta + jnp.array([getattr(self, "injected_shift", 0.0), 0.0]), dcert, d

    monkeypatch.setattr(ConvRefiner, "__call__", shifted)


@pytest.mark.xla_level0
@pytest.mark.parametrize(
    "bug, first_wrong, still_right",
    [
        # no BatchNorm in the ViT: the encoder and decoders stay within tolerance, the VGG levels do not
        ("bn_eps_10x", "official/vgg_warp/img1/s8", "official/decoder/img1/out"),
        ("swapped_decoder_blocks", "official/decoder/img1/out", "official/encoder/img1/out"),
        ("half_pixel_shift_refiner2", "official/warp/out/s2/flow", "official/warp/out/s4/flow"),
    ],
)
def test_parity_catches_injected_mistakes(bug, first_wrong, still_right, monkeypatch, capsys):
    """The measured-noise tolerances are tight enough to fail on real mistakes, and only downstream of them."""
    if bug == "half_pixel_shift_refiner2":
        _inject(monkeypatch, lambda m: _half_pixel_shift_refiner2(m, monkeypatch))
    else:
        _inject(monkeypatch, {"bn_eps_10x": _bn_eps_10x, "swapped_decoder_blocks": _swap_decoder_blocks}[bug])
    assert parity_cli.main([str(DATA / "micro.npz"), "--mode", "official"]) == 1
    failed = _failed(capsys.readouterr().out)
    assert first_wrong in failed and still_right not in failed, sorted(failed)


@pytest.mark.parametrize("case", ["r2_flow_samesize", "r3_flow_othersize", "r7_flow_outofrange", "r2_noflow"])
def test_local_correlation_matches_official(case):
    p = f"local_correlation/{case}/"
    f0, f1 = nhwc(FUNCS[p + "feature0"]), nhwc(FUNCS[p + "feature1"])
    flow = (
        nhwc(FUNCS[p + "flow"])
        if p + "flow" in FUNCS
        else jnp.broadcast_to(normalized_grid(*f0.shape[1:3])[None], (*f0.shape[:3], 2))
    )
    out = local_correlation(f0, f1, flow, int(FUNCS[p + "radius"]))
    np.testing.assert_allclose(np.transpose(out, (0, 3, 1, 2)), FUNCS[p + "out"], rtol=0, atol=1e-5)


@pytest.mark.parametrize("res", [8, 64])
def test_cls_to_flow_refine_matches_official(res):
    p = f"cls_to_flow_refine/res{res}/"
    np.testing.assert_allclose(cls_to_flow_refine(nhwc(FUNCS[p + "cls"])), FUNCS[p + "flow"], atol=1e-6)


def test_cls_to_flow_row_wrap_quirk():
    """Mode at column 0 of row 1 of an 8x8 anchor grid: its '-1' neighbour is the last anchor of row 0."""
    cls = jnp.full((1, 1, 1, 64), -1e9).at[0, 0, 0, 8].set(0.0).at[0, 0, 0, 7].set(0.0)
    flow = cls_to_flow_refine(cls)
    anchors_x = (2 * np.arange(8) + 1) / 8 - 1
    np.testing.assert_allclose(flow[0, 0, 0], [(anchors_x[0] + anchors_x[7]) / 2, (-0.625 - 0.875) / 2], atol=1e-6)


def test_gp_matches_official():
    gp = GP(16, rngs=nnx.Rngs(0))
    gp.pos_conv.kernel[...] = jnp.asarray(np.transpose(FUNCS["gp/pos_conv_weight"], (2, 3, 1, 0)))
    gp.pos_conv.bias[...] = jnp.asarray(FUNCS["gp/pos_conv_bias"])
    out = gp(nhwc(FUNCS["gp/x"]), nhwc(FUNCS["gp/y"]))
    np.testing.assert_allclose(np.transpose(out, (0, 3, 1, 2)), FUNCS["gp/out"], atol=2e-5)


def test_rope2d_matches_official():
    from spider_jax.models.layers import apply_rope, rope_tables

    tokens = FUNCS["rope2d/tokens"]  # (B, heads, N, D); positions are a 3x4 grid
    pos = FUNCS["rope2d/positions"][0]
    h, w = pos[:, 0].max() + 1, pos[:, 1].max() + 1
    out = apply_rope(jnp.asarray(np.transpose(tokens, (0, 2, 1, 3))), rope_tables(h, w, tokens.shape[-1], 100.0))
    np.testing.assert_allclose(np.transpose(out, (0, 2, 1, 3)), FUNCS["rope2d/out"], atol=1e-5)


def _images(b, h, w, seed):
    return jnp.asarray(np.random.default_rng(seed).uniform(-1, 1, (b, h, w, 3)), jnp.float32)


@pytest.fixture(scope="module")
def both_fn():
    return nnx.jit(lambda m, a, b: m.both_orders(a, b))


@pytest.mark.xla_level0
def test_both_orders_shapes_mixed_sizes(micro_model, both_fn):
    micro_model.set_bn_mode("eval")
    out = both_fn(micro_model, _images(2, 48, 64, 0), _images(2, 64, 32, 1))
    cfg = micro_model.cfg
    chex.assert_shape(out.warp_0to1[1]["flow"], (2, 48, 64, 2))
    chex.assert_shape(out.warp_1to0[1]["flow"], (2, 64, 32, 2))
    chex.assert_shape(out.warp_0to1[16]["gm_cls"], (2, 3, 4, cfg.cls_res**2))
    chex.assert_shape(out.warp_1to0[8]["certainty"], (2, 8, 4))
    chex.assert_shape([out.desc0_0to1["desc"], out.desc0_1to0["desc"]], [(2, 48, 64, 24)] * 2)
    chex.assert_shape([out.desc1_0to1["desc_conf"], out.desc1_1to0["desc_conf"]], [(2, 64, 32)] * 2)
    chex.assert_type(out.warp_0to1[1]["flow"], jnp.float32)
    chex.assert_tree_all_finite(out.warp_0to1)
    np.testing.assert_allclose(jnp.linalg.norm(out.desc0_0to1["desc"], axis=-1), 1.0, atol=1e-5)


def _assert_close_to_scale(got, want, tol: float):
    """Every leaf within ``tol x max|want|`` (the parity tool's measure: float32 rounding errors scale with
    an array's magnitude, not with each element's)."""
    for (path, g), w in zip(jax.tree_util.tree_flatten_with_path(got)[0], jax.tree.leaves(want), strict=True):
        err, scale = float(jnp.max(jnp.abs(g - w))), float(jnp.max(jnp.abs(w)))
        assert err <= tol * scale, f"{jax.tree_util.keystr(path)}: max error {err:.3g} > {tol} x {scale:.3g}"


@pytest.mark.xla_level0
@pytest.mark.parametrize("mode", ["eval", "official"])
def test_batched_pairs_equal_single_pairs(micro_model, both_fn, mode):
    """Every pair of a batch gets what it gets alone, in both BatchNorm modes (official: per-pair stats),
    up to float rounding: measured at most 1.7e-5 x max|x| per array (the refiners' deltas), 1e-4 allowed."""
    micro_model.set_bn_mode(mode)
    a, b = _images(3, 48, 64, 2), _images(3, 48, 64, 3)
    batched = both_fn(micro_model, a, b)
    single = both_fn(micro_model, a[1:2], b[1:2])
    pick = lambda t: jax.tree.map(lambda x: x[1:2], t)  # noqa: E731
    for key in ("warp_0to1", "warp_1to0", "desc1_1to0"):
        out, alone = getattr(batched, key), getattr(single, key)
        out, alone = (out, alone) if key.startswith("desc") else (out[1], alone[1])
        _assert_close_to_scale(pick(out), alone, 1e-4)


@pytest.mark.xla_level0
@pytest.mark.parametrize("group", [1, pytest.param(2, marks=pytest.mark.slow)])  # 2: extra compiles
def test_heads_image_by_image_equal_the_batched_heads(micro_model, both_fn, group):
    """Outside training the descriptor heads run ``head_group`` images at a time (``lax.map``, to hold
    few full-resolution maps; 2 = one image per device of a 2-device mesh): the same descriptors, in the
    same rows, as the batched heads the parity tool runs (``collect``). BatchNorm ``'official'``, whose
    statistics are per image: the mode in which the grouping could matter."""
    micro_model.set_bn_mode("official")
    micro_model.head_group = group
    try:
        a, b = _images(2, 48, 64, 8), _images(2, 48, 64, 9)
        mapped = both_fn(micro_model, a, b)
        batched = nnx.jit(lambda m, x, y: m.both_orders(x, y, collect=True))(micro_model, a, b)
    finally:
        micro_model.head_group = 1
    for key in ("desc0_0to1", "desc1_0to1", "desc1_1to0", "desc0_1to0"):
        one, all_maps = getattr(mapped, key), getattr(batched, key)
        assert set(one) == {"desc", "desc_conf"} and "fuse2_1/y" in all_maps
        for field in ("desc", "desc_conf"):
            chex.assert_trees_all_close(one[field], all_maps[field], atol=1e-5, rtol=1e-5)


@pytest.mark.xla_level0
def test_forward_equals_first_order_of_both_orders(micro_model, both_fn):
    micro_model.set_bn_mode("official")
    a, b = _images(1, 48, 64, 4), _images(1, 48, 64, 5)
    fwd = nnx.jit(lambda m, x, y: m(x, y))(micro_model, a, b)
    sym = both_fn(micro_model, a, b)
    chex.assert_trees_all_close(fwd["corresps"][1]["flow"], sym.warp_0to1[1]["flow"], atol=1e-5)
    chex.assert_trees_all_close(fwd["desc_view1"]["desc"], sym.desc1_0to1["desc"], atol=1e-5)


@pytest.mark.xla_level0
def test_highres_refinement_shapes(micro_model, both_fn):
    micro_model.set_bn_mode("eval")
    lo0, lo1 = _images(1, 48, 64, 6), _images(1, 48, 64, 7)
    low = both_fn(micro_model, lo0, lo1)
    hi0, hi1 = _images(1, 96, 128, 8), _images(1, 96, 128, 9)
    c01, c10 = nnx.jit(lambda m, a, b, l01, l10: m.refine_highres(a, b, l01, l10))(
        micro_model, hi0, hi1, low.warp_0to1[1], low.warp_1to0[1]
    )
    assert sorted(c01) == [1, 2, 4, 8]
    chex.assert_shape([c01[1]["flow"], c10[1]["flow"]], [(1, 96, 128, 2)] * 2)
    chex.assert_tree_all_finite((c01, c10))


@pytest.mark.parametrize(
    "img0, img1, msg",
    [
        (np.zeros((1, 40, 64, 3), np.float32), np.zeros((1, 48, 64, 3), np.float32), "multiples of 16"),
        (np.zeros((1, 48, 64, 3), np.uint8), np.zeros((1, 48, 64, 3), np.float32), "floating point"),
        (np.zeros((1, 48, 64, 4), np.float32), np.zeros((1, 48, 64, 3), np.float32), "3 channels"),
        (np.zeros((2, 48, 64, 3), np.float32), np.zeros((1, 48, 64, 3), np.float32), "batch sizes differ"),
        (np.zeros((48, 64, 3), np.float32), np.zeros((1, 48, 64, 3), np.float32), r"\[B, H, W, 3\]"),
    ],
)
def test_bad_input_is_a_clear_error(micro_model, img0, img1, msg):
    with pytest.raises(ValueError, match=msg):
        micro_model.both_orders(img0, img1)


def test_bad_bn_mode(micro_model):
    with pytest.raises(ValueError, match="unknown BatchNorm mode"):
        micro_model.set_bn_mode("inference")


def test_released_configuration_shapes_without_allocation():
    """The full model (663 M parameters) built with eval_shape: counts match the released checkpoint."""
    import json

    from spider_jax.models.params import abstract_model

    manifest = json.loads(shared_fixture("manifest_spider_two_full.json").read_text())
    shapes = {k: v[0] for k, v in manifest.items()}
    assert config_from_shapes(shapes) == SpiderConfig()
    _, abstract = abstract_model(SpiderConfig())
    n_ours = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(abstract.filter(nnx.Param)))
    n_torch = sum(
        int(np.prod(s)) for k, (s, dt) in manifest.items() if k != "mask_token" and "running" not in k and dt != "int64"
    )
    assert n_ours == n_torch


def test_parity_tool_reports_bad_fixture(tmp_path, capsys):
    assert parity_cli.main([str(tmp_path / "missing.npz")]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.mark.parametrize(
    "size_in, size_out", [((5, 7), (10, 14)), ((1, 4), (2, 8)), ((6, 8), (9, 20)), ((12, 16), (6, 8))]
)
def test_resize_bilinear_is_torchs_align_corners_false(size_in, size_out):
    """Against torch's formula written out in numpy (source ``max((o + 0.5) n / m - 0.5, 0)``, two taps),
    for the 2x upsampling (shifted copies) and the general path (gathers)."""
    from spider_jax.ops.sampling import resize_bilinear

    def axis_matrix(n, m):
        mat = np.zeros((m, n))
        for o in range(m):
            src = max((o + 0.5) * n / m - 0.5, 0.0)
            i0 = min(int(np.floor(src)), n - 1)
            i1 = min(i0 + 1, n - 1)
            mat[o, i0] += 1 - (src - i0)
            mat[o, i1] += src - i0
        return mat

    x = np.random.default_rng(0).normal(size=(2, *size_in, 3)).astype(np.float32)
    want = np.einsum("ah,bw,nhwc->nabc", axis_matrix(size_in[0], size_out[0]), axis_matrix(size_in[1], size_out[1]), x)
    got = jax.jit(resize_bilinear, static_argnums=1)(jnp.asarray(x), size_out)
    np.testing.assert_allclose(got, want, atol=1e-6)
