"""Sharding layer and multi-process start-up.

Rules and parsing are checked here in-process. Everything that needs several devices runs
``tests/workers/sharding_worker.py`` in a fresh interpreter with fake CPU devices (``XLA_FLAGS`` must be set
before JAX starts) under a timeout, and the comparisons are made here on the ``.npz`` files it writes.
Tolerances are float32: the sharded runs reduce in a different order than one device does.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.sharding import AbstractMesh, AxisType
from jax.sharding import PartitionSpec as P

from spider_jax import distributed
from spider_jax import mesh as meshes
from spider_jax.train import sharding as sh

from .workers.processes import free_port, run_processes

ROOT = Path(__file__).resolve().parents[1]
WORKER = ROOT / "tests" / "workers" / "sharding_worker.py"
RTOL, ATOL = 1e-5, 1e-6


# -- in-process: parsing and rules -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "data", "fsdp"),
    [("4x2", 4, 2), ("8", 8, 1), ("auto", -1, 1), ("autox2", -1, 2), ("-1x4", -1, 4), (" 2X4 ", 2, 4)],
)
def test_mesh_spec_parse(text, data, fsdp):
    assert meshes.MeshSpec.parse(text) == meshes.MeshSpec(data, fsdp)


@pytest.mark.parametrize("text", ["", "4x", "x2", "0x2", "4x0", "2x2x2", "-2x1", "fsdp"])
def test_mesh_spec_rejects(text):
    with pytest.raises(ValueError, match="mesh spec"):
        meshes.MeshSpec.parse(text)


def test_mesh_spec_resolve():
    assert meshes.MeshSpec.parse("auto").resolve(8) == (8, 1)
    assert meshes.MeshSpec.parse("autox2").resolve(8) == (4, 2)
    assert str(meshes.MeshSpec.parse("autox2")) == "autox2"
    with pytest.raises(ValueError, match="needs 8 devices"):
        meshes.MeshSpec.parse("4x2").resolve(4)
    with pytest.raises(ValueError, match="needs"):
        meshes.MeshSpec.parse("autox3").resolve(8)


def test_make_mesh_is_auto_typed():
    mesh = meshes.make_mesh("1x1", jax.devices()[:1])
    assert mesh.axis_names == ("data", "fsdp")
    assert all(t == AxisType.Auto for t in mesh.axis_types)


def test_leaf_spec_rule():
    big = 1 << 20
    assert sh.leaf_spec((), 4, 8) == P()  # scalar
    assert sh.leaf_spec((1024, 1024), 4, 1) == P()  # no fsdp axis
    assert sh.leaf_spec((64,), 4, 8) == P()  # below the size threshold
    assert sh.leaf_spec((3, 3, 256, 512), 4, 8, min_bytes=big) == P(None, None, None, "fsdp")  # largest dim
    assert sh.leaf_spec((3, 3, 512, 512), 4, 8, min_bytes=big) == P(None, None, "fsdp", None)  # tie: earliest
    assert sh.leaf_spec((24, 1001, 1022), 4, 8, min_bytes=big) == P("fsdp", None, None)  # only 24 divides
    assert sh.leaf_spec((1001, 1003), 4, 8, min_bytes=1) == P()  # nothing divides: kept whole
    assert sh.logical_to_spec(["batch", None]) == P(("data", "fsdp"), None)


def _toy_state():
    params = {"conv": {"kernel": jnp.zeros((3, 3, 64, 128)), "bias": jnp.zeros((128,))}}
    return {
        "params": params,
        "frozen": {"stem": {"kernel": jnp.zeros((3, 3, 64, 256))}},
        "batch_stats": {"mean": jnp.zeros((128,))},
        "opt_state": optax.adamw(1e-3).init(params),
        "step": jnp.zeros((), jnp.int32),
        "rng": jax.random.key(0),
    }


def _specs(shardings) -> dict[str, str]:
    """``{'params/conv/kernel': "PartitionSpec(None, None, None, 'fsdp')", ...}``"""
    flat = jax.tree_util.tree_flatten_with_path(shardings)[0]
    return {jax.tree_util.keystr(p, simple=True, separator="/"): str(s.spec) for p, s in flat}


def test_state_shardings_rules():
    mesh = AbstractMesh((2, 4), ("data", "fsdp"), axis_types=(AxisType.Auto,) * 2)
    abstract = jax.eval_shape(_toy_state)
    specs = _specs(sh.state_shardings(abstract, mesh, min_bytes=4096))
    sharded = str(P(None, None, None, "fsdp"))
    assert specs["params/conv/kernel"] == sharded
    assert specs["opt_state/0/mu/conv/kernel"] == sharded and specs["opt_state/0/nu/conv/kernel"] == sharded
    assert specs["opt_state/0/count"] == str(P())  # optax counter replicated
    for key in ("params/conv/bias", "batch_stats/mean", "step", "rng", "frozen/stem/kernel"):
        assert specs[key] == str(P()), key
    frozen = _specs(sh.state_shardings(abstract, mesh, min_bytes=4096, shard_frozen=True))
    assert frozen["frozen/stem/kernel"] == sharded
    assert set(frozen) == set(specs)


def test_with_shardings_and_single_device_roundtrip():
    mesh = meshes.make_mesh("1x1", jax.devices()[:1])
    state = _toy_state()
    shardings = sh.state_shardings(jax.eval_shape(lambda: state), mesh)
    placed = sh.shard_state(state, shardings)
    assert not jax.tree.leaves(state)[0].is_deleted()
    assert all(x.sharding == s for x, s in zip(jax.tree.leaves(placed), jax.tree.leaves(shardings), strict=True))
    target = sh.with_shardings(jax.eval_shape(lambda: state), shardings)
    assert all(t.sharding == s for t, s in zip(jax.tree.leaves(target), jax.tree.leaves(shardings), strict=True))
    batch = sh.global_batch({"x": np.ones((4, 2), np.float32)}, mesh)
    assert batch["x"].sharding == meshes.batch_sharding(mesh)


def test_jit_step_single_device():
    mesh = meshes.make_mesh("1x1", jax.devices()[:1])
    state = {"w": jnp.ones((4,)), "step": jnp.zeros((), jnp.int32)}
    shardings = sh.state_shardings(jax.eval_shape(lambda: state), mesh)

    def train_step(s, b):
        return {"w": s["w"] - b["x"].mean(0), "step": s["step"] + 1}, {"loss": jnp.sum(s["w"])}

    step = sh.jit_step(train_step, shardings, meshes.batch_sharding(mesh))
    placed = sh.shard_state(state, shardings)
    batch = sh.global_batch({"x": np.ones((2, 4), np.float32)}, mesh)
    with jax.transfer_guard("disallow"):
        new, metrics = step(placed, batch)
    assert placed["w"].is_deleted()  # donated
    assert jax.device_get(metrics["loss"]) == 4.0 and int(jax.device_get(new["step"])) == 1
    assert all(x.sharding == s for x, s in zip(jax.tree.leaves(new), jax.tree.leaves(shardings), strict=True))


def test_global_batch_rejects_scalars():
    mesh = meshes.make_mesh("1x1", jax.devices()[:1])
    with pytest.raises(ValueError, match="leading axis"):
        sh.global_batch({"x": np.float32(1)}, mesh)


_CLUSTER_VARS = (
    "JAX_COORDINATOR_ADDRESS",
    "JAX_NUM_PROCESSES",
    "JAX_PROCESS_ID",
    "SLURM_JOB_ID",
    "SLURM_STEP_NODELIST",
    "SLURM_NTASKS",
    "SLURM_STEP_NUM_TASKS",
    "OMPI_MCA_orte_hnp_uri",
    "OMPI_COMM_WORLD_SIZE",
)


def test_maybe_initialize_single_process_is_a_no_op(monkeypatch):
    for name in _CLUSTER_VARS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: pytest.fail(f"initialize called: {kw}"))
    assert distributed.maybe_initialize() is False
    assert distributed.maybe_initialize(num_processes=1) is False
    assert distributed.is_main_process()
    distributed.barrier()


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}, True),
        ({"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_NTASKS": "2"}, True),
        ({"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n1", "SLURM_NTASKS": "1"}, False),
        ({"OMPI_MCA_orte_hnp_uri": "x", "OMPI_COMM_WORLD_SIZE": "4"}, True),
    ],
)
def test_maybe_initialize_reads_the_environment(monkeypatch, env, expected):
    for name in _CLUSTER_VARS:
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    monkeypatch.setattr(jax.config, "update", lambda *a: None)  # keep this process's config untouched
    assert distributed.maybe_initialize() is expected
    assert bool(calls) is expected
    if "JAX_PROCESS_ID" in env:
        assert calls[0]["coordinator_address"] == "10.0.0.1:1234"
        assert (calls[0]["num_processes"], calls[0]["process_id"]) == (2, 1)


# -- subprocesses with fake devices ------------------------------------------------------------------
def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    return env


def test_smaller_mesh_uses_the_first_devices():
    """``train.py --mesh 1x1`` (or 2x1) on a host with 4 devices uses the first ones instead of refusing."""
    code = "from spider_jax import mesh; print([mesh.make_mesh(s).devices.size for s in ('1x1', '2x1')])"
    env = {**_env(), "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[1, 2]", proc.stderr[-2000:]


def _worker(mode: str, out: Path, *args, timeout: int = 300) -> None:
    cmd = [sys.executable, str(WORKER), mode, str(out), *map(str, args)]
    try:
        proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{mode}: timed out after {timeout} s")
    if proc.returncode:
        pytest.fail(f"{mode} failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}")


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return dict(f)


def _assert_same_run(got: dict, ref: dict, label: str) -> None:
    np.testing.assert_allclose(got["losses"], ref["losses"], rtol=RTOL, atol=ATOL, err_msg=f"{label}: losses")
    keys = [k for k in ref if k.startswith("state")]
    assert keys and set(keys) <= set(got), label
    for k in keys:
        np.testing.assert_allclose(got[k], ref[k], rtol=RTOL, atol=ATOL, err_msg=f"{label}: {k}")


@pytest.fixture(scope="module")
def equivalence(tmp_path_factory):
    out = tmp_path_factory.mktemp("equivalence")
    _worker("equivalence", out)
    return {p.stem.removeprefix("equivalence_"): _load(p) for p in out.glob("equivalence_*.npz")}, out


@pytest.mark.compat  # the fake-8-device sharded step of the compatibility subset (.ci/compat)
@pytest.mark.parametrize("spec", ["8x1", "4x2", "1x8"])
def test_meshes_match_one_device(equivalence, spec):
    """3 AdamW steps (dropout, grad clipping, train-mode BatchNorm) under jax_transfer_guard('disallow')."""
    runs, _ = equivalence
    _assert_same_run(runs[spec], runs["1x1"], spec)
    assert int(runs[spec]["state['step']"]) == 3


def test_fsdp_shards_parameters_and_optimizer_state(equivalence):
    runs, _ = equivalence
    assert int(runs["8x1"]["n_sharded"]) == 0 and int(runs["1x1"]["n_sharded"]) == 0
    assert int(runs["4x2"]["n_sharded"]) > 0 and int(runs["1x8"]["n_sharded"]) > int(runs["4x2"]["n_sharded"])
    assert runs["1x8"]["bytes"] < runs["4x2"]["bytes"] < runs["8x1"]["bytes"] == runs["1x1"]["bytes"]


def test_shard_state_does_not_alias_the_callers_arrays(equivalence):
    _, out = equivalence
    assert bool(np.load(out / "equivalence_caller_state_alive.npy")), "a donated step deleted the input state"


def test_batchnorm_statistics_are_global(equivalence):
    """Running stats on 8 shards equal the 1-device ones, and per-shard stats would have been different."""
    runs, out = equivalence
    # the Variable's own key-path entry ('.value' in flax 0.12) is flax's detail: match the prefix
    (key,) = [k for k in runs["1x1"] if k.startswith("state['batch_stats']['head']['bn']['mean']")]
    local = np.load(out / "equivalence_local_bn_mean.npy")  # one step on 2 of the 16 examples
    one_step_global = _load(out / "equivalence_1x1.npz")[key]
    assert np.abs(local - one_step_global).max() > 100 * ATOL  # the check below has teeth
    for spec in ("8x1", "4x2", "1x8"):
        np.testing.assert_allclose(runs[spec][key], runs["1x1"][key], rtol=RTOL, atol=ATOL)


def test_checkpoint_4x2_restores_on_2x4_and_one_device(tmp_path):
    _worker("checkpoint", tmp_path)
    ref = _load(tmp_path / "checkpoint_ref.npz")  # 4 uninterrupted steps on 4x2
    for spec in ("2x4", "1x1"):
        got = _load(tmp_path / f"checkpoint_{spec}.npz")  # 2 steps on 4x2, save, restore on spec, 2 more
        assert bool(got["placed"]), f"{spec}: restored leaves are not in the requested shardings"
        _assert_same_run(got, ref, f"restored on {spec}")


@pytest.mark.slow
def test_two_processes_match_one_process(tmp_path):
    """2 gloo processes x 4 CPU devices on a 4x2 mesh vs 1 process on 1 device; then the 2-process
    checkpoint restores in 1 process on 2x4 and on 1 device and the next step matches."""
    port, timeout = free_port(), 180  # ~40 s on an idle 2-core machine
    cmd = [sys.executable, str(WORKER), "multiprocess", str(tmp_path)]
    logs = [tmp_path / f"process{pid}.log" for pid in (0, 1)]
    run_processes([[*cmd, str(pid), str(port)] for pid in (0, 1)], logs, cwd=ROOT, env=_env(), timeout=timeout,
                  while_running=lambda: _worker("reference", tmp_path, timeout=timeout))  # fmt: skip
    _assert_same_run(_load(tmp_path / "multiprocess.npz"), _load(tmp_path / "reference.npz"), "2 processes")

    _worker("restore_multiprocess", tmp_path, timeout=timeout)
    ref = _load(tmp_path / "reference_next.npz")
    for spec in ("2x4", "1x1"):
        got = _load(tmp_path / f"restored_{spec}.npz")
        assert bool(got["placed"])
        _assert_same_run(got, ref, f"2-process checkpoint on {spec}")
