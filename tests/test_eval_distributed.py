"""Scale-out of the evaluation (issue 6): batches split over a device mesh, pairs split over processes.

The matcher on a 4-device ``'data'`` mesh gives the single-device outputs; ``eval.py`` on 2 gloo
processes (127.0.0.1, 2 fake devices each) writes the same results as one process on one device, and
only process 0 writes them. Subprocesses, because fake devices must be set before JAX starts.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spider_jax.testing import layouts as S

from .conftest import DATA, xla_flags
from .workers.processes import free_port, run_processes

ROOT = Path(__file__).resolve().parents[1]


def _env(devices: int) -> dict[str, str]:
    """Both sides of each comparison at XLA:CPU's backend level 0 (conftest.xla_flags: the same partitioned
    HLO in less compile time)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    return env | {"XLA_FLAGS": xla_flags(devices, compile_only=True), "PYTHONPATH": str(ROOT)}


@pytest.mark.slow
def test_matcher_data_mesh_matches_one_device(tmp_path):
    out = tmp_path / "mesh.npz"
    cmd = [sys.executable, str(ROOT / "tests" / "workers" / "eval_worker.py"), "mesh", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(4), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    got = dict(np.load(out))
    assert int(got.pop("weight_devices")) == 4
    single = {k.split("/", 1)[1]: v for k, v in got.items() if k.startswith("single/")}
    assert len(single) == 3 * 8
    # One device runs the 3 pairs as one batch, the mesh one pair per device: float32 summation orders
    # differ, so outputs agree to the parity tool's tolerances (of their range), not bit for bit: 1e-4 for
    # the descriptors, 1e-3 for what comes out of the scale-2/1 refiners (warps, certainties).
    for k, ref in single.items():
        err = np.abs(got[f"mesh/{k}"] - ref).max() / max(np.abs(ref).max(), 1e-6)
        if "kpts" in k:  # sampled matches: the same draws, so the same points up to that noise
            assert got[f"mesh/{k}"].shape == ref.shape and np.mean(np.abs(got[f"mesh/{k}"] - ref) < 1e-2) > 0.99, k
        else:
            assert err < (1e-4 if "desc" in k else 1e-3), (k, err)


def _eval_args(root: Path, out: Path) -> list[str]:
    args = ["--bench", "scannet1500", "--data-root", str(root), "--random-weights", "--coarse-size", "64"]
    return [sys.executable, str(ROOT / "eval.py"), *args, "--config", str(DATA / "micro.json"), "--out", str(out)]


@pytest.mark.slow
def test_eval_two_processes_match_one_process(tmp_path):
    root = tmp_path / "sn"
    S.write_scannet1500_layout(str(root), 3, H=96, W=128, seed=0)
    timeout = 600
    ref = subprocess.run([*_eval_args(root, tmp_path / "one.json"), "--batch", "1"], cwd=ROOT, env=_env(1),
                         capture_output=True, text=True, timeout=timeout)  # fmt: skip
    assert ref.returncode == 0, ref.stderr[-4000:]

    port, out = free_port(), tmp_path / "two.json"
    logs = [tmp_path / f"process{i}.log" for i in (0, 1)]
    flags = [["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)] for i in (0, 1)]
    run_processes([[*_eval_args(root, out), *f] for f in flags], logs, cwd=ROOT, env=_env(2), timeout=timeout)
    assert "->" in logs[0].read_text() and "->" not in logs[1].read_text()  # only process 0 reports and writes

    one, two = json.loads((tmp_path / "one.json").read_text()), json.loads(out.read_text())
    assert two["config"]["processes"] == 2 and two["config"]["devices_per_process"] == 2
    assert two["config"]["batch"] == 2 and one["config"]["batch"] == 1
    for k in ("auc5", "auc10", "auc20", "n_pairs", "n_error_samples", "n_failed_estimates"):
        assert two[k] == pytest.approx(one[k], abs=1e-6), k
    # Per pair: the same names and counts. Not the pose errors themselves: the partitioned program rounds
    # differently from the one-device one (the matcher's outputs agree to the parity tolerances, test
    # above), and RANSAC on the random-weight model's near-random matches turns that rounding into another
    # model (e_t / e_R of one pair moved by 0.6 %, 1.1 % and 5.9 % in three runs of this test). Both
    # runs must still score every pair, finitely.
    rows1, rows2 = (list(csv.DictReader(open(Path(p).with_suffix(".csv")))) for p in (tmp_path / "one.json", out))
    assert [r["pair"] for r in rows2] == [r["pair"] for r in rows1] and len(rows1) == 3
    for r1, r2 in zip(rows1, rows2):
        for k in ("n_matches", "n_descriptor_matches", "n_failed", "n_opencv_errors"):
            assert r2[k] == r1[k], k
        for k in ("e_t_mean", "e_R_mean", "e_pose_mean", "e_pose_max"):
            assert np.isfinite(float(r1[k])) and np.isfinite(float(r2[k])), k
