"""calibrate.py's matching split over 2 ``jax.distributed`` processes (gloo, 127.0.0.1) sharing one
``--out`` folder, one process SIGKILLed mid-way, the job resumed on 2 processes: the same cache and the
same model as one process (issue 21.3).

"The same": every cache entry identical (SIFT is deterministic; each pair's matches do not depend on
which process made them), the same registered images and the same pose scores against the true model
(process 0 maps from the same database, as a single process does; within 0.5 deg, for the mapper's
threads).
"""

from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from .workers.processes import free_port, run_processes

ROOT = Path(__file__).resolve().parents[1]
pycolmap = pytest.importorskip("pycolmap")


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    return env | {"XLA_FLAGS": "--xla_force_host_platform_device_count=1", "PYTHONPATH": str(ROOT)}


def _cmd(root: Path, out: Path) -> list[str]:
    return [sys.executable, str(ROOT / "calibrate.py"), str(root / "images"), "--out", str(out), "--matcher", "sift",
            "--gt", str(root / "gt"), "--camera-model", "PINHOLE", "--single-camera", "--no-progress"]  # fmt: skip


def flags(port: int) -> list[list[str]]:
    return [["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)] for i in (0, 1)]


def _entries(out: Path) -> dict:
    got = {}
    for path in sorted(glob.glob(str(out / "matches" / "*.npz"))):
        with np.load(path) as f:
            got[os.path.basename(path)] = {k: f[k] for k in f.files}
    return got


@pytest.mark.slow
def test_two_processes_killed_and_resumed_match_one_process(tmp_path):
    from spider_jax.testing.scenes import make_multiview_scene, write_scene

    root = tmp_path / "scene"
    s = make_multiview_scene(10, H=192, W=256, seed=0)
    write_scene(s, root / "images", root / "gt")
    n_pairs = 45
    out = tmp_path / "two"

    # 1. Both start; process 1 is SIGKILLed once the first entries are on disk, process 0 a little later.
    logs = [open(tmp_path / f"killed{i}.log", "w") for i in (0, 1)]
    procs = [subprocess.Popen([*_cmd(root, out), *f], cwd=ROOT, env=_env(), stdout=log, stderr=log)
             for f, log in zip(flags(free_port()), logs)]  # fmt: skip
    try:
        deadline = time.time() + 300
        while len(glob.glob(str(out / "matches" / "*.npz"))) < 4 and time.time() < deadline:
            assert all(p.poll() is None for p in procs), (tmp_path / "killed0.log").read_text()[-3000:]
            time.sleep(0.05)
        procs[1].send_signal(signal.SIGKILL)
        time.sleep(2)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    done = len(glob.glob(str(out / "matches" / "*.npz")))
    assert 4 <= done < n_pairs, done
    assert not (out / "summary.json").exists()

    # 2. Resume on 2 processes: only the missing pairs are matched.
    logs = [tmp_path / f"resumed{i}.log" for i in (0, 1)]
    run_processes([[*_cmd(root, out), *f] for f in flags(free_port())], logs, cwd=ROOT, env=_env(), timeout=600)
    two = json.loads((out / "summary.json").read_text())
    assert two["config"]["processes"] == 2
    assert two["pairs_from_cache"] == done and two["pairs_matched_now"] == n_pairs - done

    # 3. One process from scratch.
    one_out = tmp_path / "one"
    ref = subprocess.run(_cmd(root, one_out), cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=600)
    assert ref.returncode == 0, ref.stderr[-3000:]
    one = json.loads((one_out / "summary.json").read_text())

    a, b = _entries(out), _entries(one_out)
    assert sorted(a) == sorted(b) and len(a) == n_pairs
    for key in a:
        for field in a[key]:
            np.testing.assert_array_equal(a[key][field], b[key][field], err_msg=f"{key} {field}")
    assert two["registered"] == one["registered"] and two["unregistered"] == one["unregistered"]
    for k in ("max_rotation_error_deg", "median_translation_angle_deg"):
        assert abs(two["scores"][k] - one["scores"][k]) < 0.5, (k, two["scores"], one["scores"])
    assert abs(two["scores"]["auc30"] - one["scores"]["auc30"]) < 2.0
