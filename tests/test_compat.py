"""Compatibility: spider_jax without grain (the GPU image has none), and the dry run of the GPU benchmark
script (``bench/gpu/run.sh --dry-run``: every step on CPU at tiny sizes), so that the script cannot rot."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

NO_GRAIN = """
import sys
sys.modules["grain"] = None  # import grain -> ImportError, as on an image without it
import spider_jax.cli.aot, spider_jax.api, spider_jax.cli.bench, spider_jax.cli.parity, spider_jax.train.trainer
sys.path.insert(0, "bench")
import train_bench
from spider_jax.data.pipeline import fixed_batches, make_dataset
from spider_jax import configs
cfg = configs.load("warp_head_tiny")
assert fixed_batches(cfg.data.sources[0], 1, (32, 32), 1)[0]["img0"].shape == (1, 32, 32, 3)
try:
    make_dataset(cfg.data, 0, 1)
except ImportError as err:
    print("ImportError:", err)
"""


@pytest.mark.compat
def test_imports_without_grain():
    """Inference, parity, the AOT tool, the benchmarks and the configs import without grain; only building the
    training stream needs it, and says so."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", NO_GRAIN], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "ImportError: the training input pipeline" in proc.stdout and "pip install 'grain" in proc.stdout


def test_gpu_run_dry_run(tmp_path):
    """``bash bench/gpu/run.sh --dry-run OUT``: every measurement of the GPU run leaves its JSON lines."""
    # The suite's compilation cache (tests/conftest.py): the dry run's train step is the program that
    # test_one_train_step_without_grain compiles (the tiny config, bfloat16, remat heads, 2 micro-batches of
    # 32x32 pairs), both at XLA's least effort (the dry run checks the script's plumbing and JSON lines, not
    # the CPU's speed: the train step compiled in 141 s at XLA's defaults), so one of the two is a cache hit.
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(ROOT / ".cache" / "jax_cache_dry_run")
    env = {**os.environ, "PYTHON": sys.executable, "JAX_CACHE_DIR": cache, "JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}
    env.pop("OUT", None)
    proc = subprocess.run(["bash", str(ROOT / "bench/gpu/run.sh"), "--dry-run", str(tmp_path)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=3600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = [json.loads(line) for line in (tmp_path / "results.jsonl").read_text().splitlines()]
    status = {r["measurement"]: r for r in rows if "status" in r and "rc" in r}
    for name in ("parity_gpu", "infer_bfloat16", "infer_float32", "train_default"):
        assert status[name]["status"] == "ok", (name, status.get(name, {}).get("log_tail"))
    assert {status[k]["status"] for k in ("compat", "train_float32", "infer_official")} == {"skipped"}
    assert "official_float32" in status  # ok with the official sources and torch, else skipped
    env_row = next(r for r in rows if r["measurement"] == "env")
    assert env_row["backend"] == "cpu" and env_row["versions"]["jax"]
    assert next(r for r in rows if r["measurement"] == "matmul")["float32_matmul"] == "float32"

    assert status["parity_gpu"]["failed"] == 0 and status["parity_gpu"]["compared"] > 0
    assert 0 <= status["parity_gpu"]["worst_error_over_tolerance"] <= 1
    for precision in ("float32", "bfloat16"):
        (inf,) = [r for r in rows if r["measurement"] == f"infer_{precision}" and "rc" not in r]
        assert inf["precision"] == precision and inf["batch"] == 1 and inf["size"] == [64, 64]
        assert inf["pairs_per_s"] > 0 and inf["compile_s"] > 0 and inf["xla_temp_bytes"] > 0
        assert inf["mfu"] is None and inf["peak_tflops"] is None  # no dense peak for a CPU
    (tr,) = [r for r in rows if r["measurement"] == "train_default" and "rc" not in r]
    assert (tr["precision"], tr["remat"], tr["grad_accum"], tr["batch"]) == ("bfloat16", "heads", 2, 2)
    assert tr["step_s"] > 0 and tr["pairs_per_s"] > 0 and tr["xla_tflop_per_step"] > 0 and tr["xla_temp_bytes"] > 0
    assert tr["loss"] == tr["loss"]  # not NaN


@pytest.mark.compat
@pytest.mark.xla_level0  # the dry run's train step (above): one compile for both
def test_one_train_step_without_grain():
    """One jitted, donated step of the tiny warp-head config (bfloat16, remat heads, 2 micro-batches) on
    synthetic pairs made without grain (``fixed_batches``): finite loss, non-zero gradients, step 1."""
    import dataclasses

    import jax
    import numpy as np

    from spider_jax import configs
    from spider_jax.data.pipeline import fixed_batches, put_batch
    from spider_jax.train import step as S
    from spider_jax.train.optim import make_optimizer
    from spider_jax.train.trainer import build_model

    cfg = configs.load("warp_head_tiny")
    cfg = dataclasses.replace(cfg, precision="bfloat16", remat="heads", grad_accum=2)
    batch = put_batch(fixed_batches(cfg.data.sources[0], 2, (32, 32), 2)[0])
    tx = make_optimizer(cfg.optim, cfg.steps)
    graphdef, _, state = S.init_state(build_model(cfg), cfg, tx)
    new, metrics = jax.jit(S.make_train_step(graphdef, tx, cfg), donate_argnums=0)(state, batch)
    assert np.isfinite(float(metrics["loss"])) and int(new["step"]) == 1
    assert float(metrics["grad_norm"]) > 0  # (the learning rate of step 0 is 0: the warm-up starts there)
