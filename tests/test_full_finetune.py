"""The whole-model fine-tune (``TrainConfig.train_backbone``, ``full_finetune_tiny``): per-part learning rates
and weight decay, the backbone's encoder and decoders trained (they move, the loss falls), a killed run
resumes identically, the exported weights directory holds the trained backbone; ``remat='all'`` keeps the
backbone's gradients. One tiny run (compiled once, shared through ``compile_steps``) serves most tests. The
fine-tune on a 4x2 fake-device mesh against one device is tests/test_train_mesh.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from spider_jax import checkpoint, configs
from spider_jax.models.backbone import BACKBONE_PARTS
from spider_jax.models.policy import set_remat
from spider_jax.train import optim, trainer, weights
from spider_jax.train.config import OptimConfig, apply_overrides

pytestmark = pytest.mark.xla_level0  # every comparison here is of two runs of one program

STEPS, CKPT, KILL = 16, 8, 11
OVERRIDES = [
    *(f"steps={STEPS}", "log_every=1", f"ckpt_every={CKPT}", "eval_pairs=0"),
    *("data.sources.0.length=2", "data.jitter=(0, 0, 0, 0)", "optim.lr=3e-3", "optim.warmup_steps=3"),
]  # as tests/test_train.py: two scenes, no jitter, so the loss falls within a few steps


def _cfg(extra=()):
    return apply_overrides(configs.load("full_finetune_tiny"), OVERRIDES + list(extra))


def _train_rows(rows):
    return {r["step"]: r for r in rows if r["split"] == "train"}


def _flat(tree) -> dict[str, np.ndarray]:
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(tree)}


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("full_finetune"))
    return workdir, trainer.train(_cfg(), workdir)


# ----------------------------------------------------------------------------------------------------------
# Optimizer (no model)
# ----------------------------------------------------------------------------------------------------------


def _fake_params(depth=3):
    return {
        "warp_head": {"proj": {"kernel": jnp.ones((4, 4)), "bias": jnp.ones(4)}},
        "cnn1": {"conv": {"kernel": jnp.ones((3, 3, 2, 4))}},
        "backbone": {
            "patch_embed": {"kernel": jnp.ones((2, 2, 3, 4)), "bias": jnp.ones(4)},
            "enc_blocks": {"fc": {"kernel": jnp.ones((depth, 4, 4)), "bias": jnp.ones((depth, 4))},
                           "norm": {"scale": jnp.ones((depth, 4))}},
            "enc_norm": {"scale": jnp.ones(4)},
            "dec_blocks": {"fc": {"kernel": jnp.ones((depth, 4, 4))}},
        },
    }  # fmt: skip


def test_parts_get_their_learning_rates_and_no_decay_on_norms_and_biases():
    """Adam's second update of a constant gradient is ``-lr * mult`` per element (no weight decay): the head at
    ``lr``, the VGG trunk at ``fine_lr_mult``, the decoders at ``decoder_lr_mult`` and encoder block ``i`` of
    ``L`` at ``encoder_lr_mult * layer_decay ** (L - i)`` (``patch_embed`` ``** (L + 1)``, ``enc_norm`` 1)."""
    params = _fake_params()
    labels = optim.param_groups(params)
    assert labels["warp_head"]["proj"]["kernel"] == "head" and labels["cnn1"]["conv"]["kernel"] == "fine"
    assert labels["backbone"]["enc_blocks"]["norm"]["scale"] == "encoder"
    assert labels["backbone"]["dec_blocks"]["fc"]["kernel"] == "decoder"
    mask = optim.decay_mask(params)
    assert mask["warp_head"]["proj"]["kernel"] and not mask["warp_head"]["proj"]["bias"]
    assert mask["backbone"]["enc_blocks"]["fc"]["kernel"] and mask["backbone"]["patch_embed"]["kernel"]
    assert not mask["backbone"]["enc_blocks"]["fc"]["bias"] and not mask["backbone"]["enc_blocks"]["norm"]["scale"]

    cfg = OptimConfig(lr=1e-2, warmup_steps=1, min_lr_ratio=1.0, weight_decay=0.0, fine_lr_mult=0.5,
                      encoder_lr_mult=0.1, decoder_lr_mult=0.2, layer_decay=0.5, clip_norm=1e9)  # fmt: skip
    tx = optim.make_optimizer(cfg, 10, parts=("encoder", "decoder"))
    grads = jax.tree.map(jnp.ones_like, params)
    state = tx.init(params)
    _, state = tx.update(grads, state, params)  # step 0: learning rate 0 (warm-up from 0)
    updates, _ = tx.update(grads, state, params)
    lr, back = -cfg.lr, updates["backbone"]
    np.testing.assert_allclose(updates["warp_head"]["proj"]["kernel"], lr, rtol=1e-5)
    np.testing.assert_allclose(updates["cnn1"]["conv"]["kernel"], lr * 0.5, rtol=1e-5)
    np.testing.assert_allclose(back["dec_blocks"]["fc"]["kernel"], lr * 0.2, rtol=1e-5)
    per_block = lr * 0.1 * 0.5 ** (3 - np.arange(3))
    np.testing.assert_allclose(back["enc_blocks"]["fc"]["kernel"][:, 0, 0], per_block, rtol=1e-5)
    np.testing.assert_allclose(back["enc_blocks"]["norm"]["scale"][:, 0], per_block, rtol=1e-5)
    np.testing.assert_allclose(back["patch_embed"]["bias"], lr * 0.1 * 0.5**4, rtol=1e-5)
    np.testing.assert_allclose(back["enc_norm"]["scale"], lr * 0.1, rtol=1e-5)
    # without parts, the frozen-backbone optimizer: exactly the head and fine groups
    frozen_tx = optim.make_optimizer(cfg, 10)
    assert set(frozen_tx.init({"warp_head": params["warp_head"]})[1].inner_states) == {"head", "fine"}


def test_train_backbone_is_validated_and_remat_all_covers_the_backbone():
    with pytest.raises(ValueError, match="train_backbone"):
        _cfg(["train_backbone=('encoder', 'encoderr')"])
    assert _cfg(["train_backbone=('decoder',)"]).train_backbone == ("decoder",)
    model = trainer.build_model(_cfg())
    set_remat(model, "all")
    assert model.backbone.remat and model.cnn1.remat
    set_remat(model, "full")
    assert not model.backbone.remat and model.cnn1.remat


def test_remat_all_keeps_the_trained_backbones_gradients():
    """``remat='all'`` (every scanned ViT block recomputed in the backward pass) against ``'full'``, the
    backbone trained: the same value and gradients of every trained backbone leaf, with one optimization
    barrier per scanned stack. ``'all'`` differs from ``'full'`` in the backbone alone (the heads' and VGG's
    units are ``'full'``'s, tests/test_policy.py), so the loss here is a scalar of the backbone's outputs
    (encoder, both decoders): its backward is the one remat changes, without compiling the heads' (two
    whole-model gradient compiles took 385 s; this, ~50 s). A remat that dropped the blocks' parameter
    gradients (``jax.checkpoint`` of the scan body with ``stop_gradient`` on the block weights) fails here."""
    import chex

    from spider_jax.data.pipeline import fixed_batches, put_batch
    from spider_jax.testing.workloads import remat_loss_and_grads

    grads, barriers = {}, {}
    for remat in ("full", "all"):
        cfg = _cfg([f"remat={remat!r}", "data.batch_size=1"])
        batch = put_batch(fixed_batches(cfg.data.sources[0], 1, (48, 64), 1)[0])
        model, barriers[remat], grads[remat] = remat_loss_and_grads(cfg, batch, backbone_only=True)
        assert model.backbone.remat == (remat == "all") and model.cnn1.remat
    assert barriers == {"full": 0, "all": 3}, barriers  # the encoder's scan (each image) and the decoders'
    backbone = grads["all"][1]["backbone"]
    assert set(BACKBONE_PARTS["encoder"] + BACKBONE_PARTS["decoder"]) <= set(backbone)
    for name in ("enc_blocks", "dec_blocks", "dec_blocks2"):  # every scanned block gets a gradient
        assert all(float(jnp.abs(g).max()) > 0 for g in jax.tree.leaves(backbone[name])), name
    chex.assert_trees_all_close(grads["all"], grads["full"], rtol=1e-4, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------
# The tiny run
# ----------------------------------------------------------------------------------------------------------


def test_backbone_trains_and_loss_falls(full_run):
    _, result = full_run
    rows = _train_rows(result.rows)
    losses = [rows[s]["loss"] for s in range(1, STEPS + 1)]
    assert all(np.isfinite(losses))
    assert np.mean(losses[-4:]) < 0.85 * np.mean(losses[:4]), losses
    state = result.state
    assert "backbone" not in state["frozen"] or not jax.tree.leaves(state["frozen"]["backbone"])
    assert set(state["opt_state"][1].inner_states) == {"head", "fine", "encoder", "decoder"}
    fresh = nnx.state(trainer.build_model(_cfg()).backbone, nnx.Param)
    trained = state["params"]["backbone"]
    for part, modules in BACKBONE_PARTS.items():
        for name in modules:
            want, got = _flat(fresh[name]), _flat(trained[name])
            assert want.keys() == got.keys(), name
            moved = max(float(np.abs(got[k] - want[k]).max()) for k in want)
            assert moved > 1e-5, (part, name, moved)


def test_killed_run_resumes_identically(full_run, tmp_path):
    _, full = full_run
    workdir = str(tmp_path)
    killed = trainer.train(_cfg(), workdir, stop_at=KILL)  # dies 3 steps after its checkpoint at CKPT
    assert max(_train_rows(killed.rows)) == KILL
    resumed = trainer.train(_cfg(), workdir)
    ref, got = _train_rows(full.rows), _train_rows(resumed.rows)
    assert sorted(got) == list(range(CKPT + 1, STEPS + 1))
    for step in got:
        assert got[step]["loss"] == pytest.approx(ref[step]["loss"], rel=1e-6, abs=1e-7), step
    want, have = _flat(full.state["params"]), _flat(resumed.state["params"])
    assert want.keys() == have.keys() and any("enc_blocks" in k for k in want)
    for k in want:
        np.testing.assert_allclose(have[k], want[k], rtol=1e-6, atol=1e-7, err_msg=k)


def test_exported_weights_hold_the_trained_backbone(full_run, tmp_path):
    """``convert_weights.py WORKDIR``: the backbone written is the run's trained one (from the checkpoint),
    bit for bit, not the initialisation rebuilt for a frozen one."""
    workdir, result = full_run
    out, step = weights.export_weights(workdir, tmp_path / "w")
    assert step == STEPS
    got = nnx.to_pure_dict(nnx.state(checkpoint.load(out, expect_config=_cfg().model).backbone))
    trained = nnx.to_pure_dict(result.state["params"]["backbone"])
    fresh = nnx.to_pure_dict(nnx.state(trainer.build_model(_cfg()).backbone))
    for name in (m for modules in BACKBONE_PARTS.values() for m in modules):
        for k, v in _flat(trained[name]).items():
            np.testing.assert_array_equal(_flat(got[name])[k], v, err_msg=f"{name}{k}")
        assert any(not np.array_equal(_flat(fresh[name])[k], v) for k, v in _flat(got[name]).items()), name
