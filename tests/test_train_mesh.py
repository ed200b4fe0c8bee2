"""`train.py --mesh`: the same tiny run on a 4x2 mesh of fake CPU devices and on one device, with the
config's default held-out evaluation on: 16 pairs in batches of 4, which the 8-device run sizes up to
batches of 8 (the one-device run is given batches of 8: a warp loss is a ratio of sums over a batch, so
only equal groupings give equal means)."""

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
    env = {**os.environ, "XLA_FLAGS": xla_flags(8), "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, str(REPO / "train.py"), "--config", "warp_head_tiny", "--workdir", str(workdir),
           "--steps", "2", *args, "data.batch_size=8", "log_every=1"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(r) for r in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {split: [r["loss"] for r in rows if r["split"] == split] for split in ("train", "eval")}


@pytest.mark.slow
def test_mesh_4x2_matches_one_device(tmp_path):
    one = _run(tmp_path / "one", "eval_batch=8")
    sharded = _run(tmp_path / "mesh", "--mesh", "4x2", "--shard-backbone")
    assert len(one["train"]) == len(sharded["train"]) == 2
    assert len(one["eval"]) == len(sharded["eval"]) == 2  # step 0 and the last step
    np.testing.assert_allclose(sharded["train"], one["train"], rtol=1e-4)
    np.testing.assert_allclose(sharded["eval"], one["eval"], rtol=1e-4)
