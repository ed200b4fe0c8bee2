"""The trainer on the tiny configs: the loss falls, a killed run resumes identically, the backbone stays
frozen and out of the optimizer, a non-finite step stops the run before it is saved, the workdir records
the run. One warp-head run (compiled once, shared through ``compile_steps``) serves most tests."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx

from spider_jax import configs
from spider_jax.data.pipeline import describe, describe_before_hw
from spider_jax.models.params import abstract_model
from spider_jax.train import trainer
from spider_jax.train.config import TrainConfig, apply_overrides, from_json, to_json
from spider_jax.train.losses import ROMA_CONFIG, WarpLossConfig
from spider_jax.train.optim import make_optimizer
from spider_jax.train.step import CHECKPOINTED, init_state, loss_function

STEPS, CKPT, KILL = 24, 12, 15
OVERRIDES = [
    *(f"steps={STEPS}", "log_every=1", f"ckpt_every={CKPT}", "eval_pairs=0"),
    *("data.sources.0.length=2", "data.jitter=(0, 0, 0, 0)", "optim.lr=3e-3", "optim.warmup_steps=3"),
]  # two scenes, no jitter: the loss must fall within a few dozen steps


def _cfg(extra=()):
    return apply_overrides(configs.load("warp_head_tiny"), OVERRIDES + list(extra))


def _train_rows(rows):
    return {r["step"]: r for r in rows if r["split"] == "train"}


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    workdir = str(tmp_path_factory.mktemp("full"))
    return workdir, trainer.train(_cfg(), workdir)


def test_loss_falls(full_run):
    _, result = full_run
    rows = _train_rows(result.rows)
    losses = [rows[s]["loss"] for s in range(1, STEPS + 1)]
    assert all(np.isfinite(losses))
    first, last = np.mean(losses[:5]), np.mean(losses[-5:])
    assert last < 0.85 * first, losses
    assert {"epe_px", "pck1", "pck3", "pck5", "delta_regression_loss_1", "gm_cls_loss_16"} <= set(rows[1])


def test_killed_run_resumes_identically(full_run, tmp_path):
    _, full = full_run
    workdir = str(tmp_path)
    killed = trainer.train(_cfg(), workdir, stop_at=KILL)  # dies 3 steps after its checkpoint at CKPT
    assert max(_train_rows(killed.rows)) == KILL
    # ... and as if SIGKILLed mid-write: a step it was saving (orbax's temporary directory, which
    # latest_step skips) and a torn last line of metrics.jsonl; the resume starts from CKPT all the same
    ckpts = os.path.join(workdir, "checkpoints")
    shutil.copytree(os.path.join(ckpts, str(CKPT)), os.path.join(ckpts, f"{KILL}.orbax-checkpoint-tmp-1766300000"))
    with open(os.path.join(workdir, "metrics.jsonl"), "a") as f:
        f.write(f'{{"step": {KILL + 1}, "split": "train", "lo')
    resumed = trainer.train(_cfg(), workdir)
    ref, got = _train_rows(full.rows), _train_rows(resumed.rows)
    assert sorted(got) == list(range(CKPT + 1, STEPS + 1))
    for step in got:
        assert got[step]["loss"] == pytest.approx(ref[step]["loss"], rel=1e-6, abs=1e-7), step
    for a, b in zip(jax.tree.leaves(full.state["params"]), jax.tree.leaves(resumed.state["params"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        logged = [json.loads(line)["step"] for line in f]
    assert logged == list(range(1, STEPS + 1))  # the killed run's rows after the checkpoint were dropped


def _paths(tree):
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(tree)]


def test_backbone_frozen_and_not_optimized(full_run):
    _, result = full_run
    state = result.state
    assert not [p for p in _paths(state["params"]) + _paths(state["opt_state"]) if "backbone" in p]
    assert any("warp_head" in p for p in _paths(state["params"]))
    assert any("cnn1" in p for p in _paths(state["params"]))  # the fine encoder trains in this config
    fresh = nnx.state(trainer.build_model(_cfg()).backbone)
    trained = state["frozen"]["backbone"]
    for a, b in zip(jax.tree.leaves(fresh), jax.tree.leaves(trained), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_workdir_records_the_run(full_run):
    workdir, result = full_run
    with open(os.path.join(workdir, "config.json")) as f:
        assert json.load(f)["steps"] == STEPS
    with open(os.path.join(workdir, "versions.json")) as f:
        assert json.load(f)["jax"] == jax.__version__
    with open(os.path.join(workdir, "metrics.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    assert all("step" in r and "loss" in r for r in rows)
    assert sorted(os.listdir(os.path.join(workdir, "checkpoints"))) == [str(CKPT), str(STEPS)]
    assert set(CHECKPOINTED) == set(result.state) - {"frozen"}


def test_cli_resumes_a_finished_run(full_run):
    import train as cli

    workdir, _ = full_run
    argv = ["--config", "warp_head_tiny", "--workdir", workdir, "--steps", str(STEPS), *OVERRIDES[1:]]
    assert cli.main(argv) == 0  # the latest checkpoint is the last step: nothing left to do


def test_a_workdir_becomes_a_weights_directory(full_run, tmp_path):
    """``convert_weights.py WORKDIR`` writes the run's whole model (trained head and fine encoder from the
    checkpoint, frozen backbone rebuilt as the run built it) as a ``--weights`` directory."""
    import convert_weights
    from spider_jax import checkpoint
    from spider_jax.train import weights

    workdir, result = full_run
    out, step = weights.export_weights(workdir, tmp_path / "last")
    assert step == STEPS
    state = result.state  # the final state in memory, not read back through the exporter's restore
    graphdef = init_state(trainer.build_model(_cfg()), _cfg(), make_optimizer(_cfg().optim, STEPS))[0]
    want = nnx.to_pure_dict(nnx.state(nnx.merge(graphdef, state["params"], state["batch_stats"], state["frozen"])))
    got = nnx.to_pure_dict(nnx.state(checkpoint.load(out, expect_config=_cfg().model)))
    flat_want, flat_got = dict(_flat(want)), dict(_flat(got))
    assert flat_want.keys() == flat_got.keys()
    for path, value in flat_want.items():
        np.testing.assert_array_equal(flat_got[path], np.asarray(value), err_msg=path)
    assert checkpoint.read_metadata(out)["source"] == {
        "kind": "train_workdir", "workdir": os.path.abspath(workdir), "step": STEPS, "head": "warp"
    }  # fmt: skip

    assert convert_weights.main([workdir, "--step", str(CKPT), "--out", str(tmp_path / "mid")]) == 0
    mid = dict(_flat(nnx.to_pure_dict(nnx.state(checkpoint.load(tmp_path / "mid")))))
    moved = [p for p in flat_want if "warp_head" in p and not np.array_equal(mid[p], flat_got[p])]
    assert moved, "the step-12 weights equal the final ones: --step was not honoured"
    assert all(np.array_equal(mid[p], flat_got[p]) for p in flat_want if p.startswith("backbone"))

    assert convert_weights.main([workdir, "--step", "5", "--out", str(tmp_path / "x")]) == 2  # no such step
    assert convert_weights.main([workdir, "--out", str(tmp_path / "mid")]) == 2  # exists: nothing overwritten
    moved_init = tmp_path / "moved"
    (moved_init / "checkpoints").mkdir(parents=True)
    (moved_init / "config.json").write_text(to_json(_cfg([f"init={tmp_path / 'gone'}"])))
    with pytest.raises(weights.WorkdirError, match="init=.*gone.*pass init=PATH"):
        weights.export_weights(moved_init, tmp_path / "y")


def _flat(tree, prefix=""):
    for k, v in tree.items():
        path = f"{prefix}{k}"
        yield from _flat(v, path + "/") if isinstance(v, dict) else [(path, np.asarray(v))]


def test_non_finite_step_stops_before_saving(tmp_path, monkeypatch):
    calls = []

    def poisoned(batch):  # the third batch carries a NaN pixel
        calls.append(1)
        if len(calls) == 3:
            batch = {**batch, "img0": batch["img0"].copy()}
            batch["img0"][0, 0, 0, 0] = np.nan
        return jax.device_put(batch)

    monkeypatch.setattr(trainer, "put_batch", poisoned)
    cfg = _cfg(["ckpt_every=2"])
    with pytest.raises(trainer.NonFiniteError, match="step 3 .*last checkpoint is step 2"):
        trainer.train(cfg, str(tmp_path))
    assert os.listdir(tmp_path / "checkpoints") == ["2"]


@pytest.mark.parametrize("name", ["warp_head", "desc_head", "warp_head_tiny", "desc_head_tiny", "full_finetune"])
def test_config_json_roundtrip(name):
    """A workdir's config.json reads back into the same TrainConfig (bench/real_pair_eval.py uses it)."""
    cfg = configs.load(name)
    assert from_json(to_json(cfg)) == cfg


def test_overrides():
    cfg = _cfg(["optim.lr=3e-4", "data.batch_size=4", "data.sources.0.root=/x", "train_fine_encoder=False"])
    assert (cfg.optim.lr, cfg.data.batch_size, cfg.data.sources[0].root) == (3e-4, 4, "/x")
    assert not cfg.train_fine_encoder
    for bad in ("nope=1", "steps=abc", "train_fine_encoder=1", "data.sources.5.root=/x", "steps"):
        with pytest.raises(ValueError):
            _cfg([bad])


def test_override_typo_names_the_closest_key(tmp_path, capsys):
    """A mistyped override (``optim.lrr=3e-4``) names the level, the closest key and the valid ones, not a bare
    KeyError; a bad index says how many entries there are. Refused by train.py before anything is built."""
    import train

    assert train.main(["--config", "warp_head", "--workdir", str(tmp_path / "run"), "optim.lrr=3e-4"]) == 2
    err = capsys.readouterr().err
    assert "cannot apply override 'optim.lrr=3e-4': unknown key 'lrr' in optim; did you mean 'lr'? valid: lr, " in err
    assert "b1, b2" in err and not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match=r"unknown key 'stepz' in the config; did you mean 'steps'\? valid: head, "):
        _cfg(["stepz=3"])
    with pytest.raises(ValueError, match=r"unknown key 'rooot' in data.sources.0; did you mean 'root'\?"):
        _cfg(["data.sources.0.rooot=/x"])
    with pytest.raises(ValueError, match=r"data.sources has \d+ entries: index 0\.\.\d+, not '5'"):
        _cfg(["data.sources.5.root=/x"])
    with pytest.raises(ValueError, match="steps is a int, it has no key 'x'"):
        _cfg(["steps.x=1"])


def test_desc_head_trains_and_evaluates(tmp_path):
    cfg = apply_overrides(
        configs.load("desc_head_tiny"),
        ["steps=3", "log_every=1", "eval_pairs=2", "eval_batch=2", "data.sources.0.length=4"],
    )
    result = trainer.train(cfg, str(tmp_path))
    train_rows = [r for r in result.rows if r["split"] == "train"]
    eval_rows = [r for r in result.rows if r["split"] == "eval"]
    assert [r["step"] for r in train_rows] == [1, 2, 3] and [r["step"] for r in eval_rows] == [0, 3]
    assert all(np.isfinite(r["loss"]) and 0 <= r["match_acc"] <= 1 for r in train_rows + eval_rows)


def test_cli_without_data_names_the_override(tmp_path, capsys):
    """``python train.py --config warp_head`` with no dataset: one clear line and exit 2, no traceback."""
    import train

    assert train.main(["--config", "warp_head", "--workdir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "all_metadata.npz not found" in err and "data.sources.0.root=DIR, data.sources.1.root=DIR" in err
    assert train.main(["--config", "no_such_config", "--workdir", str(tmp_path / "run")]) == 2
    assert "no config 'no_such_config'" in capsys.readouterr().err


def test_config_json_of_an_older_run_loads():
    """Workdirs written before the precision policies carry ``compute_dtype``: it becomes ``precision``."""
    d = json.loads(to_json(configs.load("warp_head_tiny")))
    d.pop("precision"), d.pop("remat")
    d["compute_dtype"] = "bfloat16"
    cfg = from_json(json.dumps(d))
    assert (cfg.precision, cfg.remat) == ("bfloat16", "none")


def test_the_descriptor_head_is_desc_and_old_names_still_resolve():
    """The descriptor head is ``'desc'`` (``TrainConfig.head``, the config names); the released names of the
    ``'feature'`` days raise an error naming the new one, and a run's config.json with ``head: feature``
    reads back as ``'desc'``, so no existing run is lost."""
    cfg = configs.load("desc_head_tiny")
    assert cfg.head == "desc"
    for old, new in (("feature_head", "desc_head"), ("feature_head_tiny", "desc_head_tiny")):
        with pytest.raises(FileNotFoundError, match=f"now called '{new}'"):
            configs.load(old)
    d = json.loads(to_json(cfg))
    d["head"] = "feature"
    assert from_json(json.dumps(d)) == cfg
    with pytest.raises(ValueError, match="head must be one of"):
        dataclasses.replace(cfg, head="feature")


def test_config_json_with_wh_sizes_loads_as_hw():
    """config.json files written while ``data.resolutions`` and ``eval_size`` were ``(w, h)`` (no
    ``size_order`` key) load with the same sizes as ``(h, w)``; ``render_hw`` always was ``(h, w)``."""
    cfg = apply_overrides(configs.load("warp_head_tiny"), ["data.resolutions=((48, 64), (64, 32))"])
    d = json.loads(to_json(cfg))
    assert d.pop("size_order") == "hw"
    d["data"]["resolutions"] = [[64, 48], [32, 64]]
    d["eval_size"] = [64, 48]
    old = from_json(json.dumps(d))
    assert old == cfg and old.data.resolutions == ((48, 64), (64, 32)) and old.eval_size == (48, 64)
    assert old.data.sources[0].render_hw == (72, 96)
    with pytest.raises(ValueError, match="size_order"):
        from_json(json.dumps({**d, "size_order": "xy"}))
    # the checkpoints of such a run recorded the pipeline with (w, h) resolutions: the same pipeline
    legacy = dataclasses.replace(cfg.data, resolutions=((64, 48), (32, 64)))
    assert describe_before_hw(cfg.data) == describe(legacy) != describe(cfg.data)


def test_warp_loss_settings_are_part_of_the_config():
    """``TrainConfig.warp_loss`` reaches the step's loss, survives config.json and overrides; a config.json
    written before it existed gets RoMa's settings (what the step always used then)."""
    cfg = _cfg(["warp_loss.alpha=1.0", "warp_loss.c=1e-3", "warp_loss.local_dist=((1, 4.0), (2, 4.0))"])
    assert cfg.warp_loss == WarpLossConfig(alpha=1.0, c=1e-3, local_dist=((1, 4.0), (2, 4.0)))
    assert from_json(to_json(cfg)) == cfg
    assert loss_function(cfg).keywords == {"config": cfg.warp_loss}
    d = json.loads(to_json(cfg))
    d.pop("warp_loss")
    assert from_json(json.dumps(d)).warp_loss == ROMA_CONFIG


def test_configs_load_by_name_from_the_package(tmp_path):
    """Every config is a module of the installed package (``spider_jax.configs``), found by name through the
    import system rather than a path next to a checkout; a ``.py`` path anywhere loads the same way."""
    assert set(configs.names()) == {
        *("warp_head", "desc_head", "warp_head_tiny", "desc_head_tiny", "full_finetune", "full_finetune_tiny")
    }
    for name in configs.names():
        assert isinstance(configs.load(name), TrainConfig)
        assert sys.modules[f"spider_jax.configs.{name}"].__name__ == f"spider_jax.configs.{name}"
    copy = tmp_path / "my_run.py"
    copy.write_text(Path(sys.modules["spider_jax.configs.warp_head_tiny"].__file__).read_text())
    assert configs.load(str(copy)) == configs.load("warp_head_tiny")
    with pytest.raises(FileNotFoundError, match="warp_head_tiny"):
        configs.load("warp_head_tiny_typo")
    with pytest.raises(FileNotFoundError):
        configs.load(str(tmp_path / "missing.py"))


@pytest.mark.parametrize("name", configs.names())
def test_every_config_builds_its_train_state(name):
    """``jax.eval_shape`` of the fresh train state (model, optimizer state) of every packaged config."""
    cfg = configs.load(name)
    graphdef, abstract = abstract_model(cfg.model)
    tx = make_optimizer(cfg.optim, cfg.steps, cfg.train_backbone)
    state = jax.eval_shape(lambda s: init_state(nnx.merge(graphdef, s), cfg, tx)[2], abstract)
    assert set(state) == {"step", "params", "opt_state", "batch_stats", "frozen"}
    n_params = sum(x.size for x in jax.tree.leaves(state["params"]))
    n_all = sum(x.size for x in jax.tree.leaves(abstract))
    assert 0 < n_params < n_all  # the other head (and a frozen backbone) is not trained
    assert ("backbone" in state["params"]) == bool(cfg.train_backbone)


@pytest.mark.xla_level0
def test_grad_accum_is_the_mean_of_its_micro_batches():
    """``grad_accum=2`` on 4 pairs = the mean of two plain steps on micro-batches 0 and 1 (rows 0, 2 and 1, 3),
    the second starting from the first one's BatchNorm statistics: with SGD at learning rate 1 the new
    parameters are the mean of the two steps' parameters, the loss the mean of their losses."""
    import dataclasses

    import jax.numpy as jnp
    import optax

    from spider_jax.data.pipeline import make_dataset
    from spider_jax.train.step import make_train_step, micro_batches

    cfg = apply_overrides(configs.load("desc_head_tiny"), ["data.batch_size=4", "data.sources.0.length=4"])
    batch = jax.tree.map(jnp.asarray, next(iter(make_dataset(cfg.data))))
    tx = optax.sgd(1.0)
    graphdef, _, state = init_state(trainer.build_model(cfg), cfg, tx)
    plain = jax.jit(make_train_step(graphdef, tx, cfg))
    accum = jax.jit(make_train_step(graphdef, tx, dataclasses.replace(cfg, grad_accum=2)))
    m0, m1 = (jax.tree.map(lambda x, k=k: x[k], micro_batches(batch, 2)) for k in (0, 1))
    np.testing.assert_array_equal(m1["img0"], batch["img0"][1::2])
    s0, out0 = plain(state, m0)
    s1, out1 = plain({**state, "batch_stats": s0["batch_stats"]}, m1)
    s2, out2 = accum(state, batch)
    expected = jax.tree.map(lambda a, b: (a + b) / 2, s0["params"], s1["params"])
    moved = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(*map(jax.tree.leaves, (state["params"], s2["params"]))))
    assert moved > 0.1  # the step moved the parameters, so the comparison below means something
    for want, got in zip(jax.tree.leaves(expected), jax.tree.leaves(s2["params"]), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-4 * moved)  # measured 3e-6 x moved
    for want, got in zip(jax.tree.leaves(s1["batch_stats"]), jax.tree.leaves(s2["batch_stats"]), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out2["loss"], (out0["loss"] + out1["loss"]) / 2, rtol=1e-5)
    assert int(s2["step"]) == 1
    with pytest.raises(ValueError, match="grad_accum=3 must be >= 1 and divide data.batch_size=4"):
        dataclasses.replace(cfg, grad_accum=3)
