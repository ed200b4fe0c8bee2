"""Checkpoint conversion (spider_jax.convert), the mapping table both ways, and spider_jax checkpoints.

Variants of the bundled micro checkpoint (extra / missing / mis-shaped keys, a MASt3R-like backbone,
a torchvision-style VGG) are written with ``save_pth``; the full-size manifests are checked with
shapes only, so nothing of the 663 M parameters is allocated.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import ml_dtypes
import numpy as np
import pytest
from flax import nnx

import convert_weights
from spider_jax import checkpoint
from spider_jax.cli import parity as parity_cli
from spider_jax.config import SpiderConfig, config_from_shapes
from spider_jax.convert import convert as conv
from spider_jax.convert.load import MappingError, torch_to_pure_dict
from spider_jax.convert.mapping import Target, map_key, torch_key
from spider_jax.convert.pth import load_pth, save_pth
from spider_jax.convert.rule import rule_state_dict
from spider_jax.models.params import (
    abstract_model,
    flatten,
    init_leaves,
    is_stacked,
    nest,
    random_model,
    shape_table,
)
from spider_jax.models.spider import SPIDER

from .conftest import DATA, shared_fixture
from .test_pth import damaged_copy

MICRO_PTH = DATA / "micro_spider_two.pth"
HEADS = ("cnn1", "cnn2", "warp_head", "head1", "head2")


@pytest.fixture(scope="module")
def micro():
    """``(cfg, state_dict, ctor, rule pure dict)`` of the micro fixture."""
    meta = json.loads((DATA / "micro.json").read_text())
    cfg = config_from_shapes({k: v[0] for k, v in meta["manifest"].items()}, meta["config"])
    ckpt = load_pth(MICRO_PTH)
    pure, _ = torch_to_pure_dict(cfg, rule_state_dict(meta["manifest"], meta["kinds"]))
    return cfg, dict(ckpt["model"]), ckpt["args"].model, dict(flatten(pure))


@pytest.fixture(scope="module")
def converted(micro, tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "micro"
    result = conv.convert(MICRO_PTH, out)
    return out, result


def _params(model) -> dict:
    return {p: np.asarray(v) for p, v in flatten(nnx.to_pure_dict(nnx.state(model)))}


def _write(tmp_path: Path, state: dict, ctor: str | None, name: str = "variant.pth") -> Path:
    path = tmp_path / name
    save_pth(path, {"model": state, "args": argparse.Namespace(model=ctor)} if ctor else state)
    return path


# ------------------------------------------------------------------------------------------ round trip


def test_converted_micro_equals_the_fixture_rule(micro, converted):
    cfg, _, _, rule = micro
    out, result = converted
    assert result.kind == "spider_two" and result.cfg == cfg
    assert result.report.mapped == 634 and not result.report.initialised and not result.report.unmapped
    assert set(result.report.ignored.values()) == {
        "CroCo pre-training mask token, unused by SPIDER",
        "BatchNorm step counter (only used when momentum=None)",
    }
    got = _params(checkpoint.load(out, expect_config=cfg))
    assert got.keys() == rule.keys()
    for path, want in rule.items():
        assert got[path].dtype == want.dtype and np.array_equal(got[path], want), path
    meta = checkpoint.read_metadata(out)
    assert meta["kind"] == "spider_two" and meta["source"]["path"] == str(MICRO_PTH.resolve())
    assert meta["dtype"] == "float32" and meta["versions"]["orbax-checkpoint"]
    assert meta["converter"]["report"]["mapped"] == 634


def test_parity_passes_with_converted_weights(converted, capsys):
    out, _ = converted
    assert parity_cli.main([str(DATA / "micro.npz"), "--weights", str(out), "--mode", "eval"]) == 0
    assert "0 failed" in capsys.readouterr().out


def test_bfloat16_round_trip(micro, tmp_path):
    cfg, _, _, rule = micro
    conv.convert(MICRO_PTH, tmp_path / "bf16", dtype="bfloat16")
    stored = _params(checkpoint.load(tmp_path / "bf16"))
    upcast = _params(checkpoint.load(tmp_path / "bf16", dtype="float32"))
    for path, want in rule.items():
        assert stored[path].dtype == ml_dtypes.bfloat16, path
        np.testing.assert_array_equal(stored[path], want.astype(ml_dtypes.bfloat16), err_msg=str(path))
        assert upcast[path].dtype == np.float32
        np.testing.assert_array_equal(upcast[path], want.astype(ml_dtypes.bfloat16).astype(np.float32))


# --------------------------------------------------------------------------------------- mapping table


def test_mapping_table_runs_both_ways(micro):
    cfg, state, _, _ = micro
    for path, sds in shape_table(cfg).items():
        index = 1 if is_stacked(path) else None
        key = torch_key(path, index)
        assert map_key(key, len(sds.shape) - (index is not None)) == Target(path, index), key
    for key, array in state.items():
        if not key.endswith(("num_batches_tracked", "mask_token")):
            target = map_key(key, array.ndim)
            assert torch_key(target.path, target.index) == key


def test_abstract_model_matches_nnx_rngs(micro):
    """The fast abstract model (key counter instead of nnx.Rngs) has the real model's structure."""
    cfg = micro[0]
    graphdef, state = abstract_model(cfg)
    ref_graphdef, ref_state = nnx.split(nnx.eval_shape(lambda: SPIDER(cfg, rngs=nnx.Rngs(0))))
    assert graphdef == ref_graphdef
    flat = lambda s: {p: (type(v), v.shape, v.dtype) for p, v in nnx.to_flat_state(s)}  # noqa: E731
    assert flat(state) == flat(ref_state)


# --------------------------------------------------------------------------------------------- errors


def test_unknown_key_is_an_error_unless_allowed(micro, tmp_path):
    _, state, ctor, _ = micro
    pth = _write(tmp_path, {**state, "enc_blocks.0.attn.extra.weight": np.zeros((4, 4), np.float32)}, ctor)
    with pytest.raises(MappingError, match=r"'enc_blocks\.0\.attn\.extra\.weight' has no rule"):
        conv.convert(pth, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    result = conv.convert(pth, tmp_path / "out", allow_unmapped=True)
    assert list(result.report.unmapped) == ["enc_blocks.0.attn.extra.weight"]
    assert "unmapped: enc_blocks.0.attn.extra.weight" in conv.summary(result)


def test_wrong_shape_names_the_key_and_both_shapes(micro, tmp_path):
    _, state, ctor, _ = micro
    pth = _write(tmp_path, {**state, "enc_norm.weight": np.ones(65, np.float32)}, ctor)
    with pytest.raises(MappingError, match=r"'enc_norm\.weight' has shape \(65,\) but the model expects \(64,\)"):
        conv.convert(pth, tmp_path / "out")


@pytest.mark.parametrize(
    ("key", "message"),
    [
        ("enc_norm.weight", r"'enc_norm\.weight' with shape \(64,\) \(for backbone/enc_norm/scale\)"),
        ("enc_blocks.1.mlp.fc1.weight", r"blocks \[1\] are missing .*'enc_blocks\.1\.mlp\.fc1\.weight'"),
        ("cnn2.layers.3.weight", r"'cnn2\.layers\.3\.weight' with shape \(8, 8, 3, 3\)"),
    ],
)
def test_missing_key_is_an_error_naming_it(micro, tmp_path, key, message):
    _, state, ctor, _ = micro
    pth = _write(tmp_path, {k: v for k, v in state.items() if k != key}, ctor)
    with pytest.raises(MappingError, match=message):
        conv.convert(pth, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_allow_missing_initialises_and_reports(micro, tmp_path):
    _, state, ctor, rule = micro
    pth = _write(tmp_path, {k: v for k, v in state.items() if k != "cnn2.layers.3.weight"}, ctor)
    result = conv.convert(pth, tmp_path / "out", allow_missing=True)
    assert result.report.initialised == ["cnn2/convs/1/kernel"]
    assert result.report.modules["cnn2"]["initialised"] == 1
    got = _params(checkpoint.load(tmp_path / "out"))
    assert got[("cnn2", "convs", 1, "kernel")].std() > 0
    assert np.array_equal(got[("cnn1", "convs", 1, "kernel")], rule[("cnn1", "convs", 1, "kernel")])


def test_init_leaves_follows_flax_defaults(micro):
    cfg = micro[0]
    paths = [("warp_head", "embedding_decoder", "blocks", "fc1", "kernel"), ("head1", "head_desc1", "kernel"),
             ("head1", "head_desc1", "bias"), ("cnn1", "bns", 0, "scale"), ("cnn1", "bns", 0, "var")]  # fmt: skip
    leaves = dict(flatten(init_leaves(cfg, paths, seed=3)))
    for path in paths:
        assert leaves[path].shape == shape_table(cfg)[path].shape
    stacked = leaves[paths[0]]  # [depth, in, out]: the fan-in is `in`, not depth * in
    fan_in = stacked.shape[1]
    assert abs(stacked.std() * np.sqrt(fan_in) - 1) < 0.1
    assert np.abs(stacked).max() <= 2 / np.sqrt(fan_in) / 0.87962566103423978 + 1e-6  # truncated at 2 sigma
    assert not leaves[paths[2]].any() and (leaves[paths[3]] == 1).all() and (leaves[paths[4]] == 1).all()
    again = dict(flatten(init_leaves(cfg, paths[:1], seed=3)))
    assert np.array_equal(again[paths[0]], stacked)


def test_random_model_is_init_leaves_of_every_parameter(micro):
    cfg = micro[0]
    have = _params(random_model(cfg, seed=3))
    want = dict(flatten(init_leaves(cfg, list(shape_table(cfg)), seed=3)))
    assert have.keys() == want.keys()
    for path, value in want.items():
        np.testing.assert_array_equal(have[path], value, err_msg=str(path))


# ------------------------------------------------------------------------------------- other sources


def _mast3r_state(state: dict) -> dict:
    """A MASt3R-like checkpoint: the micro backbone without dec_blocks2, plus DPT / local-feature heads."""
    backbone = {k: v for k, v in state.items() if conv.BACKBONE_KEYS.fullmatch(k) and "dec_blocks2" not in k}
    heads = {f"downstream_head{h}.{n}": np.ones((3, 3), np.float32) for h in (1, 2)
             for n in ("dpt.scratch.layer1_rn.weight", "head_local_features.fc1.weight")}  # fmt: skip
    return backbone | heads


def test_mast3r_backbone_with_duplicated_dec_blocks2(micro, tmp_path):
    cfg, state, ctor, rule = micro
    mast3r_ctor = ctor.replace("SPIDER_two(", "AsymmetricMASt3R(")
    pth = _write(tmp_path, _mast3r_state(state), mast3r_ctor)
    result = conv.convert(pth, tmp_path / "out", config=cfg)
    assert result.kind == "mast3r" and result.cfg == cfg
    assert {p.split("/")[0] for p in result.report.initialised} == set(HEADS)
    assert any("dec_blocks2 absent" in n for n in result.report.notes)
    assert sum("DPT" in why or "local-feature" in why for why in result.report.ignored.values()) == 4
    got = _params(checkpoint.load(tmp_path / "out"))
    for path in rule:
        if path[0] == "backbone":
            want = rule[path if path[1] != "dec_blocks2" else (path[0], "dec_blocks") + path[2:]]
            assert np.array_equal(got[path], want), path


def test_vgg19_bn_fills_the_chosen_trunk_and_backbone_from(micro, tmp_path):
    cfg, state, ctor, rule = micro
    tv = {f"features.{k[len('cnn1.layers.') :]}": v for k, v in state.items() if k.startswith("cnn1.layers.")}
    tv["classifier.0.weight"] = np.zeros((4, 4), np.float32)
    assert conv.detect_kind(tv) == "vgg19_bn"
    mast3r = _write(tmp_path, _mast3r_state(state), ctor.replace("SPIDER_two(", "AsymmetricMASt3R("), "m.pth")
    pth = _write(tmp_path, tv, None, "vgg.pth")
    result = conv.convert(pth, tmp_path / "out", config=cfg, vgg_into=("cnn2",), backbone_from=mast3r)
    assert {p.split("/")[0] for p in result.report.initialised} == {"cnn1", "warp_head", "head1", "head2"}
    assert "the ImageNet classifier, unused by SPIDER" in result.report.ignored.values()
    got = _params(checkpoint.load(tmp_path / "out", expect_config=cfg))
    for path in rule:
        if path[0] == "cnn2":
            assert np.array_equal(got[path], rule[("cnn1",) + path[1:]]), path
        if path[0] == "backbone" and path[1] != "dec_blocks2":
            assert np.array_equal(got[path], rule[path]), path


def test_detect_kind():
    assert conv.detect_kind(["a.weight"], argparse.Namespace(model="SPIDER_two(enc_depth=2)")) == "spider_two"
    assert conv.detect_kind(["patch_embed.proj.weight", "dec_blocks.0.norm1.weight"]) == "mast3r"
    assert conv.detect_kind(["0.weight", "1.running_var"]) == "vgg19_bn"
    with pytest.raises(MappingError, match="cannot tell"):
        conv.detect_kind(["foo.weight"])
    with pytest.raises(MappingError, match="only SPIDER_two"):
        conv.detect_kind([], "SPIDER(enc_depth=2)")


# ------------------------------------------------------------------------------ full-size, shapes only


FULL = {  # variant: (manifest, constructor in manifests_summary.json, initialised modules, mapped, ignored)
    "spider_two": ("manifest_spider_two_full.json", "spider_two", set(), 1691, 103),
    "mast3r": ("manifest_mast3r_vitlarge_basedecoder_512_catmlpdpt.json", "mast3r", set(HEADS), 872, 145),
    "mast3r_no_dec_blocks2": (
        "manifest_mast3r_vitlarge_basedecoder_512_catmlpdpt.json",
        "mast3r",
        set(HEADS),
        872,
        145,
    ),
    "vgg19_bn": ("manifest_vgg19_bn_features40.json", None, {"backbone", "warp_head", "head1", "head2"}, 144, 12),
    "torchvision": ("manifest_vgg19_bn_features40.json", None, {"backbone", "warp_head", "head1", "head2"}, 144, 15),
}


@pytest.mark.shared
@pytest.mark.parametrize("variant", list(FULL))
def test_full_manifests_map_onto_the_released_configuration(variant):
    name, ctor_of, init, mapped, ignored = FULL[variant]
    shapes = {k: tuple(v[0]) for k, v in json.loads(shared_fixture(name).read_text()).items()}
    ctor = json.loads(shared_fixture("manifests_summary.json").read_text())[ctor_of]["config"] if ctor_of else None
    if variant == "mast3r_no_dec_blocks2":  # dec_blocks2 then comes from dec_blocks, as the official loader does
        shapes = {k: v for k, v in shapes.items() if not k.startswith("dec_blocks2.")}
    if variant == "torchvision":  # the whole vgg19_bn state_dict: features[40:] and the classifier too
        shapes = {f"features.{k}": v for k, v in shapes.items()}
        shapes |= {
            "features.40.weight": (512, 512, 3, 3),
            "features.41.running_var": (512,),
            "classifier.6.bias": (1000,),
        }
    recipe, report = conv.dry_run(shapes, ctor=ctor)
    assert recipe.cfg == SpiderConfig()
    assert (report.mapped, len(report.ignored), len(report.unmapped)) == (mapped, ignored, 0)
    assert {p.split("/")[0] for p in report.initialised} == init
    assert sum(m["values"] for m in report.modules.values()) == 663_443_634


# ------------------------------------------------------------------------------- checkpoint directory


def test_save_is_atomic_and_never_overwrites(micro, tmp_path, monkeypatch):
    cfg, _, _, rule = micro
    model = nest(rule)  # save() takes a model or its pure dict
    target = tmp_path / "ckpt"

    def fail(*args, **kwargs):
        raise OSError("disk full (simulated)")

    with monkeypatch.context() as m:
        m.setattr(checkpoint, "atomic_write_json", fail)
        with pytest.raises(OSError, match="simulated"):
            checkpoint.save(target, model, cfg)
    assert list(tmp_path.iterdir()) == []  # no output, no leftover temp directory
    checkpoint.save(target, model, cfg, metadata={"tag": "first"})
    with pytest.raises(FileExistsError, match="overwrite"):
        checkpoint.save(target, model, cfg, metadata={"tag": "second"})
    with pytest.raises(FileExistsError):
        conv.convert(MICRO_PTH, target)
    assert checkpoint.read_metadata(target)["tag"] == "first"
    checkpoint.save(target, model, cfg, metadata={"tag": "second"}, overwrite=True)
    assert checkpoint.read_metadata(target)["tag"] == "second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_overwrite_never_replaces_a_foreign_path(micro, tmp_path, capsys, kind):
    """--overwrite replaces an earlier checkpoint only; a user's file or folder stays, byte-identical."""
    cfg, _, _, rule = micro
    out = tmp_path / "out"
    if kind == "file":
        out.write_bytes(b"notes\n")
    else:
        out.mkdir()
        (out / "metadata.json").write_text('{"format": "something else"}')
    before = out.read_bytes() if kind == "file" else (out / "metadata.json").read_bytes()
    assert convert_weights.main([str(MICRO_PTH), "--out", str(out), "--overwrite"]) == 2
    err = capsys.readouterr().err
    assert "did not write" in err and "even with --overwrite" in err
    with pytest.raises(FileExistsError, match="did not write"):
        checkpoint.save(out, nest(rule), cfg, overwrite=True)
    assert (out.read_bytes() if kind == "file" else (out / "metadata.json").read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert kind == "file" or sorted(p.name for p in out.iterdir()) == ["metadata.json"]


@pytest.mark.parametrize("damage", ["member", "truncated"])
def test_cli_refuses_a_damaged_checkpoint_and_writes_nothing(tmp_path, capsys, damage):
    """A .pth with 4 KiB zeroed inside a storage (which would convert to wrong weights) is refused naming the
    member (the zip CRC), like a truncated file; no output folder, no temporary."""
    src = tmp_path / "spider_two.pth"
    if damage == "member":
        damaged_copy(src)
        message = "member micro_spider_two/data/197 is damaged"
    else:
        src.write_bytes(MICRO_PTH.read_bytes()[:-100_000])
        message = "truncated or corrupt zip"
    assert convert_weights.main([str(src), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {src}: ") and message in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spider_two.pth"]


def test_load_rejects_missing_partial_and_mismatched(micro, converted, tmp_path):
    cfg, *_ = micro
    out, _ = converted
    with pytest.raises(FileNotFoundError, match="no spider_jax checkpoint"):
        checkpoint.load(tmp_path / "nothing")
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "config.json").write_text(cfg.to_json())
    with pytest.raises(checkpoint.CheckpointError, match="not a complete .*missing state, metadata.json"):
        checkpoint.load(partial)
    other = dataclasses.replace(cfg, desc_dim=16)
    with pytest.raises(checkpoint.CheckpointError, match=r"desc_dim=24 \(expected 16\)"):
        checkpoint.load(out, expect_config=other)


# ----------------------------------------------------------------------------------------------- CLI


def test_cli_converts_and_reports(tmp_path, capsys):
    assert convert_weights.main([str(MICRO_PTH), "--out", str(tmp_path / "o"), "--dtype", "bfloat16"]) == 0
    out = capsys.readouterr().out
    assert "702 tensors; 634 mapped, 68 ignored, 0 unmapped" in out
    for module in ("backbone", *HEADS):
        assert f"\n  {module} " in out
    assert checkpoint.read_metadata(tmp_path / "o")["dtype"] == "bfloat16"


@pytest.mark.parametrize("case", ["missing", "not_a_checkpoint", "exists", "bad_vgg_into"])
def test_cli_errors_are_one_line(tmp_path, capsys, case):
    src, args = MICRO_PTH, []
    if case == "missing":
        src = tmp_path / "nope.pth"
    elif case == "not_a_checkpoint":
        src = tmp_path / "text.pth"
        src.write_text("hello")
    elif case == "exists":
        (tmp_path / "o").mkdir()
    else:
        args = ["--vgg-into", "cnn3"]
    assert convert_weights.main([str(src), "--out", str(tmp_path / "o"), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err


def test_converted_arrays_survive_page_release():
    state = load_pth(MICRO_PTH)["model"]
    key = "enc_blocks.0.mlp.fc1.weight"
    before = np.array(state[key])
    conv._drop_pages(state[key])
    np.testing.assert_array_equal(state[key], before)
    assert jax.device_put(state[key]).shape == before.shape


def test_cli_without_out_writes_next_to_the_checkpoint(tmp_path, capsys):
    """``python convert_weights.py ckpt.pth`` (the design card's form): ``<name>_spider_jax/`` beside it."""
    src = tmp_path / "spider_two.pth"
    src.write_bytes(MICRO_PTH.read_bytes())
    assert convert_weights.main([str(src)]) == 0
    out = tmp_path / "spider_two_spider_jax"
    assert f"wrote {out}" in capsys.readouterr().out
    assert checkpoint.load(out).cfg.enc_depth == 2
    assert convert_weights.main([str(src)]) == 2  # never over an existing conversion without --overwrite
    assert "exist" in capsys.readouterr().err
