"""Deployment export: ``python -m spider_jax.export`` of the micro fixture model, loaded back with
``spider_jax.export.load`` in a fresh process where Flax and the model code cannot be imported, against
``SpiderMatcher`` on the same uint8 images.

Tolerance: the artefact runs the program ``SpiderMatcher`` jits (the same pass, the normalisation moved into
the graph) on the same platform, so the two differ only by float32 rounding where XLA fuses or orders
differently. ``spider_jax/parity_noise.json`` holds, for these very inputs (the micro fixture's images), the
measured float32 error of each output against a float64 run (``e_ours``, relative to the output's max):
two float32 programs can each be that far from float64, so they may differ by twice it; we allow 4x.
Measured (jax 0.10.2, XLA:CPU): warps 1.5e-6, certainties 3.8e-5, descriptors 3.7e-6, confidences 1.9e-6
relative, all within 2x of the table.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from spider_jax.export import OUTPUTS, ArtifactError, load

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "data" / "micro.json"
SIZE = (48, 64)  # the micro fixture's own images
# MatchResult field -> the micro fixture's arrays of the same quantity in parity_noise.json (official mode)
NOISE_KEYS = {
    "warp_0to1": ["post/match12/warp"],
    "certainty_0to1": ["post/match12/certainty"],
    "warp_1to0": ["post/match21_inverse/warp"],
    "certainty_1to0": ["post/match21_inverse/certainty"],
    "desc0": ["sym/res11/desc", "sym/res12/desc", "sym/res21/desc", "sym/res22/desc"],
    "desc1": ["sym/res11/desc", "sym/res12/desc", "sym/res21/desc", "sym/res22/desc"],
    "desc_conf0": ["sym/res11/desc_conf", "sym/res12/desc_conf", "sym/res21/desc_conf", "sym/res22/desc_conf"],
    "desc_conf1": ["sym/res11/desc_conf", "sym/res12/desc_conf", "sym/res21/desc_conf", "sym/res22/desc_conf"],
}

# Run in a fresh interpreter: Flax, the model code, the API and the writer are made unimportable first.
LOADER = textwrap.dedent(
    """
    import json, sys
    for name in ("flax", "spider_jax.models", "spider_jax.api", "spider_jax.export.write"):
        sys.modules[name] = None
    import numpy as np
    from spider_jax.export import load
    f = load(sys.argv[1])
    d = np.load(sys.argv[2])
    a, b = d["input/img1_uint8"], d["input/img2_uint8"]
    out = {k: np.asarray(v) for k, v in f(a, b).items()}
    batched = {k: np.asarray(v) for k, v in f(a[None], b[None]).items()}
    np.savez(sys.argv[3], **out, **{"batched/" + k: v for k, v in batched.items()})
    loaded = sorted(k for k, v in sys.modules.items() if v is not None and k.startswith(("flax", "spider_jax")))
    print(json.dumps({"modules": loaded}))
    """
)


def _images():
    d = np.load(FIXTURE.with_suffix(".npz"))
    return d["input/img1_uint8"], d["input/img2_uint8"]


@pytest.fixture(scope="module")
def artefact(tmp_path_factory):
    """The CLI's export of the micro fixture at its own size, for cpu, cuda and tpu."""
    out = tmp_path_factory.mktemp("export") / "micro"
    cmd = [sys.executable, "-m", "spider_jax.export", "--fixture", str(FIXTURE), "--size", "48x64"]
    cmd += ["--platforms", "cpu,cuda,tpu", "--out", str(out)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, json.loads(proc.stdout)


@pytest.fixture(scope="module")
def outputs(artefact, tmp_path_factory):
    """``(exported, matcher, loader_report)``: the artefact's outputs from a model-free process and
    SpiderMatcher's on the same images, computed side by side."""
    path, _ = artefact
    saved = tmp_path_factory.mktemp("loaded") / "out.npz"
    args = [sys.executable, "-c", LOADER, str(path), str(FIXTURE.with_suffix(".npz")), str(saved)]
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    from spider_jax.fixtures import fixture_matcher

    r = fixture_matcher(FIXTURE, coarse_size=max(SIZE)).match(*_images())
    matcher = {k: np.asarray(getattr(r, k)) for k in OUTPUTS}
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stdout + stderr
    return dict(np.load(saved)), matcher, json.loads(stdout.strip().splitlines()[-1])


def _tolerances() -> dict[str, float]:
    table = json.loads((ROOT / "spider_jax" / "parity_noise.json").read_text())
    (entry,) = [e for e in table.values() if e["fixture"] == "micro.npz"]
    return {k: 4 * max(entry["arrays"][f"official/{a}"][1] for a in keys) for k, keys in NOISE_KEYS.items()}


def test_cli_writes_all_platforms(artefact):
    path, summary = artefact
    assert summary["platforms"] == ["cpu", "cuda", "tpu"]
    manifest = json.loads((path / "manifest.json").read_text())
    assert list(manifest["outputs"]) == list(OUTPUTS)
    assert manifest["inputs"]["img0"] == {"shape": [1, *SIZE, 3], "dtype": "uint8"}
    assert manifest["versions"]["calling_convention"] == summary["versions"]["calling_convention"]


def test_matches_spider_matcher(outputs):
    exported, matcher, _ = outputs
    tol = _tolerances()
    for k in OUTPUTS:
        assert exported[k].shape == matcher[k].shape, k
        err = np.max(np.abs(exported[k] - matcher[k])) / np.max(np.abs(matcher[k]))
        assert err <= tol[k], f"{k}: relative error {err:.2e} > {tol[k]:.2e}"
        # the batch-2 program is another program: its first pair agrees to the same noise, not bit for bit
        batched = np.max(np.abs(exported["batched/" + k][0] - exported[k])) / np.max(np.abs(exported[k]))
        assert batched <= tol[k], f"batched/{k}: relative error {batched:.2e} > {tol[k]:.2e}"


def test_loader_needs_no_model_code(outputs):
    *_, report = outputs
    assert report["modules"] == ["spider_jax", "spider_jax.export", "spider_jax.export.artifact"]


def test_weights_not_embedded(artefact):
    path, summary = artefact
    module = (path / "module.jax_export").read_bytes()
    assert summary["module_bytes"] == len(module) and summary["weights_bytes"] > 10 * len(module)
    with np.load(path / "weights.npz") as npz:
        biggest = max(npz.files, key=lambda k: npz[k].size)
        assert npz[biggest].tobytes()[:64] not in module  # the kernel is an argument, not a constant


def test_wrong_input_is_refused(artefact):
    f = load(artefact[0])
    a, b = _images()
    with pytest.raises(ArtifactError, match=r"img1 has shape \[64, 64, 3\]; this artefact was exported for \[48, 64"):
        f(a, np.zeros((64, 64, 3), np.uint8))
    with pytest.raises(ArtifactError, match="img0 must be uint8 RGB.*got dtype float32"):
        f(a.astype(np.float32), b)
    with pytest.raises(ArtifactError, match=r"exported for \[48, 64, 3\] or \[1, 48, 64, 3\]"):
        f(np.stack([a, a]), np.stack([b, b]))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"calling_convention": 99}, "incompatible jax: the artefact uses jax.export calling convention version 99"),
        ({"serialization": 999}, "incompatible jax: the artefact's jax.export serialization version is 999"),
        ({"jax": "99.0.0"}, "incompatible jax: the artefact was written by jax 99.0.0, newer than this jax"),
        ({"platforms": ["tpu"]}, "lowered for \\['tpu'\\], not for this platform"),
        ({"format": "other/1"}, "not a spider_jax.export/1 artefact"),
    ],
)
def test_incompatible_manifest_is_refused(artefact, tmp_path, edit, message):
    src = artefact[0]
    dst = tmp_path / "edited"
    dst.mkdir()
    for name in ("module.jax_export", "weights.npz"):
        os.symlink(src / name, dst / name)
    manifest = json.loads((src / "manifest.json").read_text())
    for key, value in edit.items():
        (manifest if key in ("platforms", "format") else manifest["versions"])[key] = value
    (dst / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match=message):
        load(dst)


def test_incomplete_folder_is_refused(artefact, tmp_path):
    dst = tmp_path / "partial"
    shutil.copytree(artefact[0], dst)
    (dst / "weights.npz").unlink()
    with pytest.raises(ArtifactError, match="weights.npz is missing"):
        load(dst)


def test_cli_refuses_bad_size(tmp_path, capsys):
    from spider_jax.cli.export import main

    assert main(["--fixture", str(FIXTURE), "--size", "50x64", "--out", str(tmp_path / "x")]) == 2
    assert "multiples of 16" in capsys.readouterr().err


def _snapshot(path: Path) -> dict:
    """Every path under ``path`` (itself included) -> its bytes (None for a folder): equal iff untouched."""
    paths = [path, *sorted(path.rglob("*"))] if path.is_dir() else [path]
    return {str(p.relative_to(path.parent)): None if p.is_dir() else p.read_bytes() for p in paths}


def _export_cli(out: Path, *extra: str) -> int:
    from spider_jax.cli.export import main

    return main(["--fixture", str(FIXTURE), "--size", "48x64", "--platforms", "cpu", "--out", str(out), *extra])


@pytest.mark.parametrize("overwrite", [(), ("--overwrite",)], ids=["plain", "overwrite"])
@pytest.mark.parametrize("kind", ["folder", "file", "foreign_manifest"])
def test_cli_never_replaces_what_it_did_not_write(tmp_path, capsys, kind, overwrite):
    """--out onto a user's folder (a finished calibration, say) or file is refused (before the model is built)
    and left byte-identical, with or without --overwrite."""
    out = tmp_path / "out"
    if kind == "file":
        out.write_bytes(b"someone's file\n")
    else:
        (out / "sparse" / "0").mkdir(parents=True)
        (out / "sparse" / "0" / "cameras.bin").write_bytes(b"\x00\x01 calibration")
        if kind == "foreign_manifest":  # a manifest.json of some other tool
            (out / "manifest.json").write_text(json.dumps({"format": "other/1"}))
    before = _snapshot(out)
    assert _export_cli(out, *overwrite) == 2
    err = capsys.readouterr().err
    assert f"{out} already exists" in err and "--overwrite" in err
    assert "refusing to replace it" in err
    assert _snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary left either


def test_cli_overwrite_replaces_an_earlier_artefact(tmp_path, capsys):
    """An earlier artefact (its manifest.json) is refused without --overwrite and replaced whole with it."""
    out = tmp_path / "micro"
    out.mkdir()
    (out / "manifest.json").write_text(json.dumps({"format": "spider_jax.export/1", "platforms": ["tpu"]}))
    (out / "stale.txt").write_text("from the earlier export")
    before = _snapshot(out)
    assert _export_cli(out) == 2
    assert "an earlier export artefact); pass --overwrite to replace it" in capsys.readouterr().err
    assert _snapshot(out) == before
    assert _export_cli(out, "--overwrite") == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "module.jax_export", "weights.npz"]
    assert json.loads((out / "manifest.json").read_text())["platforms"] == ["cpu"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["micro"]


def test_cg_solve_matches_cholesky(micro_model):
    """The ONNX export's GP solver: on a GP-like kernel (``cos_kernel + 0.1 I``) of 40 tokens, 40 conjugate
    gradient steps reach the Cholesky solution to float32 noise, and the solver is a model option."""
    import jax
    import jax.numpy as jnp

    from spider_jax.models.warp_head import GP, GP_NOISE, cos_kernel, set_gp_solver
    from spider_jax.ops.linalg import spd_solve

    rng = np.random.default_rng(0)
    y = jnp.asarray(rng.standard_normal((2, 40, 16)), jnp.float32)
    k = cos_kernel(y, y) + GP_NOISE * jnp.eye(40)
    b = jnp.asarray(rng.standard_normal((2, 40, 8)), jnp.float32)
    want = spd_solve(k, b)
    got = jax.jit(lambda k, b: spd_solve(k, b, method="cg", iterations=40))(k, b)
    assert float(jnp.max(jnp.abs(got - want)) / jnp.max(jnp.abs(want))) < 1e-4
    with pytest.raises(ValueError, match="iterations >= 1"):
        spd_solve(k, b, method="cg")

    gp = micro_model.warp_head.gp
    assert isinstance(gp, GP) and (gp.solver, gp.cg_iterations) == ("cholesky", 0)
    set_gp_solver(micro_model, "cg", 12)
    assert (gp.solver, gp.cg_iterations) == ("cg", 12)
    set_gp_solver(micro_model)
    with pytest.raises(ValueError, match="solver must be one of"):
        set_gp_solver(micro_model, "lu")
