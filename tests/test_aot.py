"""``python -m spider_jax.aot``: ahead-of-time compiles report memory, collectives and whether they fit.

The compiles run in a fresh interpreter with 8 fake CPU devices (``XLA_FLAGS`` must be set before jax
starts) on the tiny config; the deviceless TPU compile needs ``libtpu`` (``pip install -e ".[tpu]"``)
and is skipped without it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from spider_jax.aot import analysis, lowering

from .conftest import xla_flags

ROOT = Path(__file__).resolve().parents[1]
KEYS = {
    "program", "config", "target", "mesh", "batch", "size", "precision", "remat", "per_device_bytes",
    "hbm_bytes", "fits", "flops", "bytes_accessed", "collectives", "compile_s",
}  # fmt: skip
SIZE = "32x32"

needs_libtpu = pytest.mark.skipif(not lowering.has_libtpu(), reason=f"libtpu not installed ({lowering.INSTALL_TPU})")


def _env(devices: int = 8) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_PLATFORMS")}
    env["XLA_FLAGS"] = xla_flags(devices, compile_only=True)  # nothing here runs the program
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _cli(*args: str, timeout: float = 600, env=None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "spider_jax.aot", *args]
    return subprocess.run(cmd, cwd=ROOT, env=env or _env(), capture_output=True, text=True, timeout=timeout)


# -- pure parts ----------------------------------------------------------------------------------------
def test_count_collectives_of_hlo_text():
    hlo = textwrap.dedent("""\
        %ag = f32[8,128]{1,0} all-gather(f32[1,128]{1,0} %p), replica_groups={{0,1}}, dimensions={0}
        %ar-start = (f32[4]{0}, f32[4]{0}) all-reduce-start(f32[4]{0} %x), to_apply=%add
        %ar-done = f32[4]{0} all-reduce-done((f32[4]{0}, f32[4]{0}) %ar-start)
        %cp = bf16[2,3]{1,0} collective-permute(bf16[2,3]{1,0} %y), source_target_pairs={{0,1}}
        %rs = f32[2]{0} reduce-scatter(f32[4]{0} %z), dimensions={0}, to_apply=%add
        %not = f32[2]{0} add(f32[2]{0} %a, f32[2]{0} %b)
    """)
    c = analysis.count_collectives(hlo)
    assert {k: v["count"] for k, v in c.items()} == {
        "all-gather": 1, "reduce-scatter": 1, "all-reduce": 1, "collective-permute": 1, "all-to-all": 0,
    }  # fmt: skip
    assert c["all-gather"]["bytes"] == 8 * 128 * 4 and c["collective-permute"]["bytes"] == 6 * 2
    assert c["all-reduce"]["bytes"] == 2 * 4 * 4  # the async start's tuple result


def test_hbm_table_and_fits():
    assert analysis.hbm_bytes("TPU v5 lite") == 16 * analysis.GiB  # v5e
    assert analysis.hbm_bytes("TPU v4") == 32 * analysis.GiB
    assert analysis.hbm_bytes("TPU v5") == 95 * analysis.GiB  # v5p
    assert analysis.hbm_bytes("TPU v6 lite") == 32 * analysis.GiB  # v6e
    assert analysis.hbm_bytes("NVIDIA H100 80GB HBM3") == 80 * analysis.GiB
    assert analysis.hbm_bytes("cpu") is None
    v5e = analysis.hbm_bytes("TPU v5 lite")
    assert analysis.fits(v5e, v5e) is True and analysis.fits(v5e + 1, v5e) is False
    assert analysis.fits(10**12, None) is None


def test_out_of_memory_message_and_argument_bytes():
    err = RuntimeError(
        "RESOURCE_EXHAUSTED: Ran out of memory on HBM, the total memory required for HLO temporaries (36.41G) "
        "exceeds available HBM (15.75G)."
    )
    oom = analysis.out_of_memory(err)
    assert oom["temp"] == round(36.41 * analysis.GiB) and oom["available"] == round(15.75 * analysis.GiB)
    assert analysis.out_of_memory(ValueError("shapes differ")) is None
    import jax
    import numpy as np
    from jax.sharding import NamedSharding, PartitionSpec

    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    sds = jax.ShapeDtypeStruct((4, 8), np.float32, sharding=NamedSharding(mesh, PartitionSpec()))
    assert analysis.argument_bytes({"a": sds, "b": (sds,)}) == 2 * 4 * 8 * 4


def test_bad_settings_are_clear_errors(monkeypatch):
    with pytest.raises(analysis.AotError, match="expected 'cpu', 'gpu' or 'tpu:<topology>'"):
        lowering.target_devices("tpu-v5e")
    with pytest.raises(analysis.AotError, match="expected HxW"):
        lowering.parse_size("384")
    with pytest.raises(analysis.AotError, match="multiples of 16"):
        lowering.parse_size("380x512")
    with pytest.raises(analysis.AotError, match="unknown remat policy 'everything'"):
        lowering.check_policy("bfloat16", "everything")
    lowering.check_policy("bfloat16", "full")
    monkeypatch.setattr(lowering, "has_libtpu", lambda: False)
    with pytest.raises(analysis.AotError, match=r'pip install -e "\.\[tpu\]"'):
        lowering.target_devices("tpu:v5e:2x2")


def test_cli_reports_errors_without_a_traceback():
    r = _cli("--config", "warp_head_tiny", "--target", "cpu", "--size", SIZE, "--batch", "3", timeout=300)
    assert r.returncode == 2 and "multiple of the 8 devices" in r.stderr and "Traceback" not in r.stderr


# -- compiles on 8 fake CPU devices --------------------------------------------------------------------
_WORKER = """
import json, sys
from spider_jax.aot.lowering import CompileOptions, compile_program
for kw in json.loads(sys.argv[1]):
    print(json.dumps(compile_program(CompileOptions(config="warp_head_tiny", target="cpu", **kw))), flush=True)
"""


def _check_report(rep: dict) -> None:
    assert KEYS <= set(rep), KEYS - set(rep)
    mem = rep["per_device_bytes"]
    assert set(mem) >= {"argument", "temp", "output", "alias", "total"}
    assert mem["total"] == mem["argument"] + mem["output"] - mem["alias"] + mem["temp"] > 0
    assert rep["hbm_bytes"] is None and rep["fits"] is None and rep["compile_s"] > 0
    assert rep["target"] == "cpu" and rep["size"] == SIZE
    assert (rep["precision"], rep["remat"]) == ("float32", "none")
    assert set(rep["collectives"]) == set(analysis.COLLECTIVES)


def test_cli_compiles_a_train_step_on_8_cpu_devices(tmp_path):
    out = tmp_path / "r.jsonl"
    r = _cli("--config", "warp_head_tiny", "--target", "cpu", "--size", SIZE, "--batch", "8", "--mesh", "8x1",
             "--min-shard-bytes", "4096", "--out", str(out))  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert rep == json.loads(out.read_text())
    _check_report(rep)
    assert (rep["program"], rep["mesh"], rep["batch"]) == ("train", "8x1", 8)
    # Data parallel: the state is donated (outputs alias it), the gradients are all-reduced.
    assert rep["per_device_bytes"]["alias"] > 0 and rep["collectives"]["all-reduce"] > 0


def test_inference_program_of_each_released_config_compiles():
    """``--program infer`` of every released (non-tiny) config, under its own training policy (bfloat16,
    ``remat='heads'``), compiles on one CPU device. Configs whose inference programs are the same (model,
    precision, remat) are compiled once: the released warp_head and desc_head share theirs."""
    from spider_jax import configs

    programs = {}
    for name in configs.names():
        if not name.endswith("_tiny"):
            cfg = configs.load(name)
            programs.setdefault((cfg.model, cfg.precision, cfg.remat), name)
    assert set(programs.values()) & {"warp_head", "desc_head"}
    runs = [{"config": name, "program": "infer", "batch": 1, "size": SIZE} for name in programs.values()]
    worker = _WORKER.replace('config="warp_head_tiny", ', "")
    r = subprocess.run([sys.executable, "-c", worker, json.dumps(runs)], cwd=ROOT, env=_env(1),
                       capture_output=True, text=True, timeout=900)  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    reports = [json.loads(line) for line in r.stdout.strip().splitlines()]
    assert len(reports) == len(runs)
    for rep, (_model, precision, remat) in zip(reports, programs):
        assert (rep["program"], rep["precision"], rep["remat"]) == ("infer", precision, remat)
        assert rep["per_device_bytes"]["argument"] > 2 * analysis.GiB  # the released model's weights, float32


@pytest.mark.compat  # python -m spider_jax.aot --target cpu in the compatibility subset (.ci/compat)
def test_cli_compiles_inference_on_one_cpu_device(tmp_path):
    """The cheapest AOT compile (the tiny config's inference, one device): ~8x less compile than the train step."""
    out = tmp_path / "r.jsonl"
    args = ("--program", "infer", "--config", "warp_head_tiny", "--target", "cpu", "--cpu-devices", "1", "--size", SIZE)
    r = _cli(*args, "--out", str(out))
    assert r.returncode == 0, r.stderr[-4000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert rep == json.loads(out.read_text())
    _check_report(rep)
    assert (rep["program"], rep["batch"]) == ("infer", 1)


@pytest.mark.slow
def test_cpu_memory_grows_with_batch_and_fsdp_shrinks_the_state():
    """Three train compiles beside the CLI test's data-parallel one (the same program: a compilation cache
    hit, one compile for both tests) and two inference compiles."""
    runs = [
        {"program": "train", "batch": 8, "mesh": "8x1", "min_shard_bytes": 4096},
        {"program": "train", "batch": 8, "mesh": "1x8", "min_shard_bytes": 4096, "shard_backbone": True},
        {"program": "train", "batch": 16, "mesh": "8x1", "min_shard_bytes": 4096, "overrides": ["grad_accum=2"]},
        {"program": "infer", "batch": 8},
        {"program": "infer", "batch": 16},
    ]
    runs = [{**kw, "size": SIZE} for kw in runs]
    cmd = [sys.executable, "-c", _WORKER, json.dumps(runs)]
    r = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    dp8, fsdp8, accum16, inf8, inf16 = [json.loads(line) for line in r.stdout.strip().splitlines()]
    for rep in (dp8, fsdp8, inf8):
        _check_report(rep)
    assert (dp8["mesh"], fsdp8["mesh"], inf8["mesh"]) == ("8x1", "1x8", "8")
    # FSDP over 8 (backbone too): each device holds a fraction of the state, gathered when used.
    assert fsdp8["per_device_bytes"]["argument"] < 0.7 * dp8["per_device_bytes"]["argument"]
    assert fsdp8["collectives"]["all-gather"] > 0
    # Gradient accumulation: 16 pairs as 2 micro-batches of 8 take twice the batch as an argument, yet hold
    # one micro-batch's activations, as 8 pairs do (temporaries measured 16.0 MB vs 18.7 MB for 8 pairs; 16
    # pairs in one batch took 29.4 MB), and splitting the batch moves no rows between devices (no new
    # collective).
    assert accum16["grad_accum"] == 2
    assert accum16["per_device_bytes"]["argument"] > dp8["per_device_bytes"]["argument"]  # the batch itself
    assert accum16["per_device_bytes"]["temp"] < 1.25 * dp8["per_device_bytes"]["temp"]
    assert {k: accum16["collectives"][k] for k in ("all-gather", "all-to-all", "collective-permute")} == {
        k: dp8["collectives"][k] for k in ("all-gather", "all-to-all", "collective-permute")
    }
    # Inference: replicated weights (never gathered; a few collectives move the swapped halves of the
    # both-orders batch), pairs split: activations grow with the pairs (twice the pairs per device: more
    # temporaries). The one all-gather is XLA:CPU's alone: spd_solve walks the GP's batch with lax.map there
    # (a LAPACK deadlock workaround; GPUs and TPUs keep the batched solve). The descriptor heads, which also
    # step through the batch, add none (SPIDER.head_group = the device count).
    assert inf16["per_device_bytes"]["temp"] > inf8["per_device_bytes"]["temp"]
    assert inf8["collectives"]["all-gather"] == 1 and inf8["per_device_bytes"]["alias"] == 0


# -- deviceless TPU ------------------------------------------------------------------------------------
@needs_libtpu
def test_bad_topology_is_a_clear_error():
    r = _cli("--config", "warp_head_tiny", "--target", "tpu:v5e:3x3", "--size", SIZE, timeout=300)
    assert r.returncode == 2 and "unknown or unsupported TPU topology 'v5e:3x3'" in r.stderr, r.stderr[-2000:]


@needs_libtpu
@pytest.mark.slow
def test_tpu_compile_reports_v5e_memory(tmp_path):
    out = tmp_path / "r.jsonl"
    r = _cli("--config", "warp_head_tiny", "--target", "tpu:v5e:2x2", "--size", SIZE, "--batch", "4",
             "--out", str(out), env={**os.environ})  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    assert rep == json.loads(out.read_text())
    assert rep["device_kind"] == "TPU v5 lite" and rep["hbm_bytes"] == 16 * analysis.GiB and rep["fits"] is True
    assert rep["mesh"] == "4x1" and rep["collectives"]["all-reduce"] > 0 and rep["flops"] > 0
