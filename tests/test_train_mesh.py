"""`train.py --mesh 4x2 --shard-backbone`: the real SPIDER train step (the tiny config's warp head, the whole
model forward and backward, the backbone sharded too) on a 4x2 mesh of fake CPU devices against one device:
the same train losses, held-out losses and final train state. The config's default held-out evaluation is
on: 16 pairs in batches of 4, which the 8-device run sizes up to batches of 8 (the one-device run is given
batches of 8: a warp loss is a ratio of sums over a batch, so only equal groupings give equal means)."""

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


def _run(workdir: Path, *args: str) -> dict[str, list[float]]:
    # Both runs at XLA:CPU's backend level 0 (conftest.xla_flags): the same partitioned HLO, ~25 s less compile
    # a run; the default build's train step runs in tests/test_train.py.
    env = {**os.environ, "XLA_FLAGS": xla_flags(8, compile_only=True), "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, str(REPO / "train.py"), "--config", "warp_head_tiny", "--workdir", str(workdir),
           "--steps", "2", *args, "data.batch_size=8", "log_every=1"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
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
    (Adam first moment < 1e-7 on one device) are left out of the state comparison."""
    one = _run(tmp_path / "one", "eval_batch=8")
    # The tiny model's leaves are all under the default 1 MiB: split those of 4 KiB and more.
    sharded = _run(tmp_path / "mesh", "--mesh", "4x2", "--shard-backbone", "--min-shard-bytes", "4096")
    assert len(one["train"]) == len(sharded["train"]) == 2
    assert len(one["eval"]) == len(sharded["eval"]) == 2  # step 0 and the last step
    assert np.isfinite(one["train"] + one["eval"]).all()
    np.testing.assert_allclose(sharded["train"], one["train"], rtol=1e-4)
    np.testing.assert_allclose(sharded["eval"], one["eval"], rtol=1e-4)

    ref, got = _final_states(tmp_path / "one", tmp_path / "mesh")
    assert got.keys() == ref.keys()
    assert _fsdp_split(tmp_path / "mesh") > 0 == _fsdp_split(tmp_path / "one")  # the state was FSDP-split
    noise = {_leaf(k) for k in ref if "['mu']" in k and np.abs(ref[k]).max() < 1e-7}
    checked = 0
    for k in ref:
        if _leaf(k) in noise:
            continue
        assert np.isfinite(ref[k]).all(), k
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-4, atol=5e-5, err_msg=k)  # lr 1e-3: 5 % of a step
        checked += 1
    assert checked > 200 and len(noise) < 40, (checked, len(noise))
