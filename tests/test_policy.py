"""One forward path for training and inference, the precision policies and rematerialisation.

* The training forward (``train.step.forward``) is ``SPIDER.both_orders_stacked``, the pass ``SPIDER.both_orders``
  splits: same weights, inputs and BatchNorm mode give the same outputs.
* ``official`` / ``bfloat16`` precision move the micro fixture's outputs by a measured, bounded amount
  (finest flow in pixels, descriptor cosine, certainty), parameters and outputs stay float32, and
  ``float32`` is restored exactly.
* Rematerialisation changes neither the loss nor the gradients.
"""

from __future__ import annotations

import re
from collections import Counter

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from spider_jax.config import MICRO_MODEL
from spider_jax.data.pipeline import DataConfig, SourceConfig, fixed_batches, put_batch
from spider_jax.models import params as P
from spider_jax.models.layers import Conv2d, _einsum_attention
from spider_jax.models.policy import set_precision, set_remat, store_weights_in_compute_dtype, validate
from spider_jax.testing.workloads import remat_loss_and_grads
from spider_jax.train import step as S
from spider_jax.train.config import TrainConfig

from .conftest import DATA


def _fixture_pair():
    arrays = np.load(DATA / "micro.npz")
    return tuple(jnp.asarray(np.transpose(arrays[f"input/img{k}"], (0, 2, 3, 1))) for k in (1, 2))


_sym = nnx.jit(lambda m, a, b: m.both_orders(a, b))


@pytest.mark.xla_level0
@pytest.mark.parametrize("head", ["warp", "desc"])
def test_training_forward_is_the_both_orders_inference(micro_model, head):
    micro_model.set_bn_mode("official")
    set_precision(micro_model, "float32")
    img0, img1 = _fixture_pair()
    sym = _sym(micro_model, img0, img1)
    train = nnx.jit(lambda m, a, b: S.forward(m, {"img0": a, "img1": b}, head))(micro_model, img0, img1)

    def cat(x, y):
        return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), x, y)

    if head == "warp":
        assert set(train) >= {"corresps"} and "desc_view0" not in train  # only the trained head runs
        chex.assert_trees_all_close(train["corresps"], cat(sym.warp_0to1, sym.warp_1to0), atol=1e-6)
    else:
        assert "corresps" not in train
        chex.assert_trees_all_close(train["desc_view0"], cat(sym.desc0_0to1, sym.desc1_1to0), atol=1e-6)
        chex.assert_trees_all_close(train["desc_view1"], cat(sym.desc1_0to1, sym.desc0_1to0), atol=1e-6)


# Measured on the micro fixture pair (48x64, official BatchNorm mode, 2-core CPU): official precision moves
# the finest flow by a median 0.04-0.05 px (p90 0.08-0.10, max 0.32), bfloat16 by 0.08-0.09 px (p90 0.16-0.19,
# max 0.49); descriptor cosine >= 0.985 everywhere, mean >= 0.9997. Bounds: ~3x those, and a lower bound
# that proves the policy changed the computation.
BOUNDS = {"official": (0.15, 0.3, 0.9995), "bfloat16": (0.3, 0.6, 0.999)}


def _assert_within_bounds(out, ref, precision: str, h: int, w: int) -> None:
    """``out`` (a ``precision`` pass) deviates from the float32 ``ref`` by a measured, nonzero amount."""
    median_px, p90_px, min_cos = BOUNDS[precision]
    for c in ("warp_0to1", "warp_1to0"):
        got, want = getattr(out, c)[1], getattr(ref, c)[1]
        chex.assert_type([got["flow"], got["certainty"]], jnp.float32)
        err = np.linalg.norm((got["flow"] - want["flow"]) * np.array([w / 2, h / 2]), axis=-1)
        assert 1e-3 < np.median(err) < median_px and np.percentile(err, 90) < p90_px, (c, np.median(err))
        cert = np.abs(jax.nn.sigmoid(got["certainty"]) - jax.nn.sigmoid(want["certainty"]))
        assert cert.mean() < 0.03
    for r in ("desc0_0to1", "desc1_0to1", "desc1_1to0", "desc0_1to0"):
        chex.assert_type(getattr(out, r)["desc"], jnp.float32)
        assert np.mean(np.sum(getattr(out, r)["desc"] * getattr(ref, r)["desc"], -1)) > min_cos


@pytest.mark.parametrize("precision", ["official", "bfloat16"])
def test_precision_deviation_is_bounded(micro_model, precision):
    micro_model.set_bn_mode("official")
    img0, img1 = _fixture_pair()
    h, w = img0.shape[1:3]
    set_precision(micro_model, "float32")
    ref = jax.device_get(_sym(micro_model, img0, img1))
    set_precision(micro_model, precision)
    try:
        out = jax.device_get(_sym(micro_model, img0, img1))
        assert all(v.dtype == jnp.float32 for v in jax.tree.leaves(nnx.state(micro_model, nnx.Param)))
    finally:
        set_precision(micro_model, "float32")
    _assert_within_bounds(out, ref, precision, h, w)
    again = jax.device_get(_sym(micro_model, img0, img1))  # float32 again: bit for bit the reference
    chex.assert_trees_all_equal(again.warp_0to1[1], ref.warp_0to1[1])


_OP = re.compile(  # a dot or convolution and the element types of its two operands
    r"stablehlo\.(dot_general|convolution)\b.*?:\s*\(tensor<[^>]*?x?(bf16|f32)>, tensor<[^>]*?x?(bf16|f32)>"
)


def test_lowered_program_runs_each_part_in_its_policy_dtype(micro_model):
    """Which dots and convolutions of the lowered both-orders pass take bfloat16 operands under each policy
    (the deviation bounds above cannot tell ``official`` from ``bfloat16``). Measured on the micro model:
    float32 113 dots + 54 convolutions, all float32; official 76 + 30 in bfloat16 (the heads), the
    encoder/decoders' dots and the VGG trunks' 24 convolutions float32; bfloat16 every convolution and all
    dots but the GP's 9 in bfloat16."""
    micro_model.set_bn_mode("official")
    x = jnp.zeros((1, 48, 64, 3))
    counts = {}
    try:
        for precision in ("float32", "official", "bfloat16"):
            set_precision(micro_model, precision)
            text = _sym.lower(micro_model, x, x).as_text()
            ops = _OP.findall(text)
            assert len(ops) == text.count("stablehlo.dot_general") + text.count("stablehlo.convolution") > 0
            assert all(a == b for _, a, b in ops)  # both operands cast alike
            counts[precision] = Counter((op, a) for op, a, _ in ops)
    finally:
        set_precision(micro_model, "float32")
    f32, off, bf16 = counts["float32"], counts["official"], counts["bfloat16"]
    assert f32[("dot_general", "bf16")] == f32[("convolution", "bf16")] == 0
    n_conv = f32[("convolution", "f32")]
    assert 0 < off[("convolution", "bf16")] < n_conv and off[("convolution", "f32")] > 0  # heads / VGG trunks
    assert bf16[("convolution", "bf16")] == n_conv  # VGG trunks too
    assert 0 < off[("dot_general", "bf16")] < bf16[("dot_general", "bf16")]  # the encoder and decoders
    assert 0 < bf16[("dot_general", "f32")] < off[("dot_general", "f32")]  # the GP stays float32


def _leaves(model) -> dict:
    return dict(P.flatten(nnx.to_pure_dict(nnx.state(model))))


def _assert_same_leaves(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for k in want:
        assert got[k].dtype == want[k].dtype, k
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]), err_msg=str(k))


def test_bfloat16_weights_stay_within_the_policy_bounds(micro_meta, micro_model):
    """Inference under ``bfloat16`` with the kernels stored in bfloat16 (the matcher's default) deviates
    from float32 within the policy's measured bounds, and saves half of the kernels' bytes; a float32
    precision on the rounded weights is refused. The model built leaf by leaf in those dtypes
    (``params.inference_dtypes``, what the matcher builds) is the cast one, bit for bit. It is not bit for
    bit the float32-stored bfloat16 pass: measured on the micro pair, the encoder and VGG scales 1-2 are
    identical, from VGG scale 4 on they differ by one bfloat16 rounding, which the refiners amplify (the two
    programs round differently somewhere in XLA:CPU's bfloat16 convolutions, which it computes in float32;
    not traced further)."""
    from spider_jax.fixtures import fixture_model

    img0, img1 = _fixture_pair()
    micro_model.set_bn_mode("official")
    set_precision(micro_model, "float32")
    ref = jax.device_get(_sym(micro_model, img0, img1))
    model = fixture_model(micro_meta)
    model.set_bn_mode("official")
    set_precision(model, "bfloat16")
    bf16 = [m for _, m in nnx.iter_graph(model) if isinstance(m, Conv2d | nnx.Linear) and m.dtype == jnp.bfloat16]
    assert store_weights_in_compute_dtype(model) == sum(m.kernel[...].nbytes for m in bf16) > 0  # half of float32
    assert all(m.kernel[...].dtype == jnp.bfloat16 for m in bf16)
    cfg = micro_model.cfg
    direct = P.model_from_pure_dict(
        cfg, nnx.to_pure_dict(nnx.state(micro_model)), dtype=P.inference_dtypes(cfg, "bfloat16")
    )
    _assert_same_leaves(_leaves(direct), _leaves(model))
    direct.set_bn_mode("official")
    set_precision(direct, "bfloat16")
    _assert_within_bounds(jax.device_get(_sym(direct, img0, img1)), ref, "bfloat16", *img0.shape[1:3])
    with pytest.raises(ValueError, match="stored in bfloat16"):
        set_precision(model, "official")  # the encoder back to float32


def test_inference_weights_are_made_in_their_storage_dtype_leaf_by_leaf(monkeypatch):
    """``random_model(cfg, dtype=inference_dtypes(cfg, precision))`` (``SpiderMatcher.from_config``, the
    benchmark) draws each kernel the policy computes in bfloat16 straight into bfloat16: the same weights as
    the float32 model cast by ``store_weights_in_compute_dtype``, with every leaf put on the device once, in
    its storage dtype, and host memory never holding the float32 tree (what held the released model's build
    at 2x its weights). Biases, norms, the GP and ``official``'s encoder and decoders stay float32."""
    import gc
    import tracemalloc

    from spider_jax.api import SpiderMatcher

    cfg, dtypes = MICRO_MODEL, P.inference_dtypes(MICRO_MODEL, "bfloat16")
    official = P.inference_dtypes(cfg, "official")
    table = P.shape_table(cfg)
    assert set(official) < set(dtypes) < {p for p in table if p[-1] == "kernel"}
    assert ("warp_head", "gp", "pos_conv", "kernel") not in dtypes  # the GP computes in float32
    assert not any(p[0] == "backbone" for p in official) and any(p[0] == "warp_head" for p in official)
    assert not P.inference_dtypes(cfg, "float32")
    cast = P.random_model(cfg, seed=2)
    set_precision(cast, "bfloat16")
    store_weights_in_compute_dtype(cast)
    want, f32_bytes = _leaves(cast), sum(np.prod(s.shape) * 4 for s in table.values())

    puts = []
    real_put = jax.device_put
    monkeypatch.setattr(jax, "device_put", lambda x, *a, **k: puts.append((x.dtype, x.nbytes)) or real_put(x, *a, **k))
    gc.collect()  # earlier tests' garbage must not be freed during the build
    live0 = sum(a.nbytes for a in jax.live_arrays())
    tracemalloc.start()
    try:
        model = P.random_model(cfg, seed=2, dtype=dtypes)
        host_peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    monkeypatch.undo()
    got = _leaves(model)
    compact = sum(v.nbytes for v in got.values())
    assert sum(a.nbytes for a in jax.live_arrays()) - live0 == compact  # no float32 copy left behind
    assert compact < 0.6 * f32_bytes
    assert len(puts) == len(table) and sum(n for _, n in puts) == compact  # one put per leaf, already narrow
    _assert_same_leaves(got, want)  # (np.asarray of a bfloat16 array leaves a live copy: checked after)
    # Measured: 3.2 MB (one leaf in flight plus the host buffers jax keeps), against 6.6 MB when the whole
    # float32 tree was drawn first and cast afterwards; the float32 tree is 4.8 MB.
    assert host_peak < f32_bytes, (host_peak, f32_bytes)
    matcher = SpiderMatcher.from_config(cfg, seed=2, precision="bfloat16")
    _assert_same_leaves(_leaves(matcher.model), want)
    kept = SpiderMatcher.from_config(cfg, seed=2, precision="bfloat16", compact_weights=False)
    assert all(v.dtype == jnp.float32 for v in _leaves(kept.model).values())


def test_checkpoint_restores_inference_weights_in_their_storage_dtype(micro_model, tmp_path):
    """``checkpoint.load(path, precision=)`` (``SpiderMatcher.from_pretrained``) restores the kernels the
    policy computes in bfloat16 straight into bfloat16 (orbax casts on restore, into the target's dtype)
    and every other leaf in its stored float32: the float32 model cast by ``store_weights_in_compute_dtype``."""
    from spider_jax import checkpoint
    from spider_jax.api import SpiderMatcher

    cfg = micro_model.cfg
    checkpoint.save(tmp_path / "ckpt", micro_model, cfg)
    for precision in ("official", "bfloat16"):
        want = checkpoint.load(tmp_path / "ckpt")
        set_precision(want, precision)
        store_weights_in_compute_dtype(want)
        got = _leaves(checkpoint.load(tmp_path / "ckpt", precision=precision))
        _assert_same_leaves(got, _leaves(want))
        assert {k for k, v in got.items() if v.dtype == jnp.bfloat16} == set(P.inference_dtypes(cfg, precision))
    matcher = SpiderMatcher.from_pretrained(tmp_path / "ckpt", precision="bfloat16")
    _assert_same_leaves(_leaves(matcher.model), got)


def test_policy_names_are_checked(micro_model):
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        set_precision(micro_model, "fp16")
    with pytest.raises(ValueError, match="unknown remat policy"):
        validate(remat="everything")
    with pytest.raises(ValueError, match="unknown precision"):
        TrainConfig(head="warp", model=MICRO_MODEL, data=DataConfig(sources=()), eval_source=None, precision="x")


@pytest.mark.xla_level0
def test_inference_runs_under_a_training_remat_policy(micro_model):
    """A model configured for training (the released configs set ``remat='heads'``) runs inference, with
    the outputs of the same model without remat. Outside training the descriptor heads run image by image
    under ``lax.map``, where their remat units must not raise ``TraceContextError``."""
    micro_model.set_bn_mode("official")
    set_precision(micro_model, "float32")
    img0, img1 = _fixture_pair()
    ref = _sym(micro_model, img0, img1)
    set_remat(micro_model, "heads")  # 'full' adds the VGG trunks' units: another compile, the same path
    try:
        assert micro_model.head1.proj_blocks[0].remat
        out = _sym(micro_model, img0, img1)
    finally:
        set_remat(micro_model, "none")
    chex.assert_trees_all_close(out, ref, atol=1e-6)


def test_dot_product_attention_is_the_einsum_attention():
    """The GPU path (``jax.nn.dot_product_attention``) computes the same function as the CPU einsum."""
    q, k, v = (jax.random.normal(jax.random.key(i), (2, 12, 4, 16)) for i in range(3))
    np.testing.assert_allclose(jax.nn.dot_product_attention(q, k, v), _einsum_attention(q, k, v), atol=2e-6)


def _tiny_cfg(remat: str) -> tuple[TrainConfig, dict]:
    source = SourceConfig("synthetic", length=1, render_hw=(48, 64))
    data = DataConfig(sources=(source,), batch_size=1, resolutions=((48, 64),))
    cfg = TrainConfig(head="warp", model=MICRO_MODEL, data=data, eval_source=source, remat=remat)
    return cfg, put_batch(fixed_batches(source, 1, (48, 64), 1)[0])


@pytest.mark.xla_level0
def test_remat_keeps_gradients():
    """The loss and gradients of the trained parameters, as the train step takes them, with and without
    rematerialisation (``TrainConfig.remat`` reaches the model through ``init_state``); each remat unit is
    one optimization barrier in the lowered program. XLA:CPU does not lower its memory plan with them, a
    TPU compile does (measured by ``python -m spider_jax.aot``: the released VGG trunk's backward at 4 x
    384x512, 3.8 -> 1.5 GB of temporaries on v5e), so memory is not asserted here."""
    grads, barriers = {}, {}
    for remat in ("none", "heads", "full"):
        cfg, batch = _tiny_cfg(remat)
        model, barriers[remat], result = remat_loss_and_grads(cfg, batch, run=remat != "heads")
        assert model.warp_head.refiners["s1"].remat == (remat != "none")
        assert model.cnn1.remat == (remat == "full")
        if result is not None:
            grads[remat] = result
    assert barriers["none"] == 0 < barriers["heads"] < barriers["full"], barriers
    chex.assert_trees_all_close(grads["full"], grads["none"], rtol=1e-4, atol=1e-6)
