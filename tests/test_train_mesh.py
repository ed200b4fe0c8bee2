"""`train.py --config full_finetune_tiny --mesh 4x2`: the real SPIDER train step of the whole-model fine-tune
(the tiny config's warp head, VGG trunk and the backbone's encoder and decoders trained: the whole model
forward and backward) on a 4x2 mesh of fake CPU devices, parameters and Adam moments FSDP-split, against one
device on the same global batch of 8: the same train losses, held-out losses and final train state, backbone
included. The held-out evaluation is on: 8 pairs in batches of 4, which the 8-device run sizes up
to one batch of 8 (the one-device run is given batches of 8: a warp loss is a ratio of sums over a batch, so
only equal groupings give equal means).

One pair of runs serves both the frozen-backbone head training (``warp_head_tiny``) and the fine-tune: the
fine-tune's program is the frozen one's plus the backbone's backward and its FSDP-split parameters (each ~6
minutes of compile and run a side on 2 cores, too much twice). What it leaves to others:
a *frozen* backbone split too (``--shard-backbone``), whose numerics the stand-in's 1x8 run checks
(tests/test_sharding.py, ``shard_frozen``) and whose collectives the AOT sweep's FSDP compile reads
(tests/test_aot.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .conftest import xla_flags

REPO = Path(__file__).resolve().parents[1]


def _run(workdir: Path, *args: str) -> None:
    # Both runs at XLA:CPU's backend level 0 (conftest.xla_flags): the same partitioned HLO, ~25 s less compile
    # a run; the default build's train step runs in tests/test_train.py.
    env = {**os.environ, "XLA_FLAGS": xla_flags(8, compile_only=True), "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, str(REPO / "train.py"), "--config", "full_finetune_tiny", "--workdir", str(workdir),
           "--steps", "2", *args, "data.batch_size=8", "log_every=1", "eval_pairs=8"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stderr[-3000:]


def _losses(workdir: Path) -> dict[str, list[float]]:
    rows = [json.loads(r) for r in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {split: [r["loss"] for r in rows if r["split"] == split] for split in ("train", "eval")}


def _final_states(ref_dir: Path, other_dir: Path) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The last checkpoints' train states (params, batch statistics, optimizer state) by path, read on this
    process's one device: ``ref_dir``'s as saved there (on one device), ``other_dir``'s (saved on 8 devices:
    orbax needs a target on other devices) in the tree, shapes and dtypes of the first."""
    import jax
    import orbax.checkpoint as ocp

    def restore(d: Path, target=None):
        mgr = ocp.CheckpointManager(str(d / "checkpoints"), item_names=("state", "data"))
        return mgr.restore(mgr.latest_step(), args=ocp.args.Composite(state=ocp.args.StandardRestore(target))).state

    def flat(tree):
        return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}

    ref = restore(ref_dir)
    one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one), ref)
    return flat(ref), flat(restore(other_dir, target))


def _fsdp_split(workdir: Path) -> int:
    """How many leaves the last checkpoint saved split along ``'fsdp'`` (orbax's ``_sharding`` record)."""
    (last,) = sorted((workdir / "checkpoints").glob("[0-9]*"), key=lambda p: int(p.name))[-1:]
    table = json.loads((last / "state" / "_sharding").read_text())
    return sum("fsdp" in json.dumps(json.loads(v).get("partition_spec", [])) for v in table.values())


def _leaf(key: str) -> str:
    """The parameter that a params / Adam mu / Adam nu entry belongs to."""
    return next((key.split(m, 1)[1] for m in ("['params']", "['mu']", "['nu']") if m in key), key)


@pytest.mark.slow
def test_mesh_4x2_matches_one_device(tmp_path):
    """Conv biases that feed a train-mode BatchNorm have a gradient that is exactly zero in real arithmetic,
    so theirs is rounding noise, which Adam normalises into lr-sized steps of random sign; those leaves
    (Adam first moment < 1e-7 on one device) are left out of the state comparison. Tolerances: float32
    reduction-order noise of the partitioned program, measured (2026-12-25, this config): train and held-out
    losses within 1.9e-7 relative (bound 1e-4), the worst of 746 compared state leaves at 0.017 of its bound
    ``5e-5 + 1e-4 |ref|`` (30 leaves left out as noise). A one-device run on another batch (data seed 7) fails
    both the losses and, on its own, the state (381 leaves, 55 of them backbone parameters)."""
    _run(tmp_path / "one", "eval_batch=8")
    # The tiny model's leaves are all under the default 1 MiB: split those of 4 KiB and more.
    _run(tmp_path / "mesh", "--mesh", "4x2", "--min-shard-bytes", "4096")
    assert_same_run(tmp_path / "mesh", tmp_path / "one")
    assert _fsdp_split(tmp_path / "mesh") > 0 == _fsdp_split(tmp_path / "one")  # the state was FSDP-split


def assert_same_run(got_dir: Path, ref_dir: Path) -> None:
    """``got_dir``'s run (on the mesh) is ``ref_dir``'s (on one device): train and held-out losses, final state."""
    ref_losses, got_losses = _losses(ref_dir), _losses(got_dir)
    assert len(ref_losses["train"]) == len(got_losses["train"]) == 2
    assert len(ref_losses["eval"]) == len(got_losses["eval"]) == 2  # step 0 and the last step
    assert np.isfinite(ref_losses["train"] + ref_losses["eval"]).all()
    np.testing.assert_allclose(got_losses["train"], ref_losses["train"], rtol=1e-4)
    np.testing.assert_allclose(got_losses["eval"], ref_losses["eval"], rtol=1e-4)

    ref, got = _final_states(ref_dir, got_dir)
    assert got.keys() == ref.keys()
    noise = {_leaf(k) for k in ref if "['mu']" in k and np.abs(ref[k]).max() < 1e-7}
    checked = [k for k in ref if _leaf(k) not in noise]
    for part in ("patch_embed", "enc_blocks", "enc_norm", "decoder_embed", "dec_blocks", "dec_blocks2", "dec_norm"):
        assert any(f"['backbone']['{part}']" in k and "['params']" in k for k in checked), part  # trained, compared
    worst = {}
    for k in checked:
        assert np.isfinite(ref[k]).all(), k
        worst[k] = float(np.max(np.abs(got[k] - ref[k]) / (5e-5 + 1e-4 * np.abs(ref[k]))))
    print("worst error/tolerance", max(worst.values()), max(worst, key=worst.get), len(checked), len(noise))  # -s
    for k in checked:
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-4, atol=5e-5, err_msg=k)  # lr 1e-3: 5 % of a step
    assert len(checked) > 600 and len(noise) < 40, (len(checked), len(noise))
