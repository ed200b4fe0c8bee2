"""The parity tool's tolerance rules, on an official dump at sizes no shared fixture has.

``tests/data/micro_32x48_48x32.{npz,json}``: the micro model, a landscape 32x48 and a portrait 48x32 image
(seeds 31, 32), both BatchNorm modes, made by ``bench/official/dump_fixture.py --detail min`` from the
official code. It has no entry in ``parity_noise.json``, so it is judged by the unseen-fixture rule, which
uses our float64 pass and never its reference outputs.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from spider_jax import parity
from spider_jax.cli import parity as parity_cli

DATA = Path(__file__).parent / "data"
UNSEEN = DATA / "micro_32x48_48x32.npz"
_RUNS: dict = {}


@pytest.fixture
def cached_runs(monkeypatch):
    """Our outputs depend on the fixture's model and inputs only, not on its reference arrays: a planted copy
    reuses the float32 / float64 passes of the faithful file (same weights rule, same images)."""
    run = parity.run_mode

    def cached(model, arrays, mode, dtype=np.float32):
        key = (mode, np.dtype(dtype).name, arrays["input/img1"].tobytes(), arrays["input/img2"].tobytes())
        if key not in _RUNS:
            _RUNS[key] = run(model, arrays, mode, dtype)
        return _RUNS[key]

    monkeypatch.setattr(parity, "run_mode", cached)


def test_fallback_rule_matches_mode_prefixed_names():
    for name in ("official/post/match12/certainty", "eval/post/match21_inverse/warp", "eval/warp/refiner1/delta_flow"):
        assert parity.tolerance(name, None) == parity.RTOL_FINE, name
    assert parity.tolerance("official/post/extract_correspondences_sub8/conf", None) == parity.FLOOR
    assert parity.tolerance("eval/decoder/img1/out", None) == parity.FLOOR


def test_noise_classes_and_learnt_bounds():
    assert parity.noise_class("official/sym/res12/desc") == "sym/res*/desc"
    assert parity.noise_class("eval/decoder/img2/block01") == "decoder/img*/block*"
    assert parity.noise_class("eval/sym/corresps21/s1/certainty") == "sym/corresps*/s1/certainty"
    assert parity.noise_class("official/desc_head2/out/desc_conf") == "desc_head*/out/desc_conf"
    bounds = parity.learnt_bounds()
    # learnt from the four shared fixtures only: every class of micro.npz is there
    assert parity.noise_class("eval/post/match12/certainty") in bounds
    rho, e_max = bounds["post/match12/certainty"]
    assert 0.5 < rho < 10 and 1e-5 < e_max < 1e-2
    # an entry of another fixture (e.g. someone's --measure-noise of their own dump) teaches nothing
    table = {**parity.read_noise_table(), "x": {"fixture": "mine.npz", "arrays": {"eval/decoder/img1/out": [1, 1e-9]}}}
    assert parity.learnt_bounds(table)["decoder/img*/out"] == bounds["decoder/img*/out"]
    # the rule: floor, K x (e_ours + max(rho e_ours, e_max))
    assert parity.unseen_tolerance("eval/post/match12/certainty", 1e-3, bounds) == pytest.approx(
        parity.K * (1e-3 + max(rho * 1e-3, e_max))
    )
    assert parity.unseen_tolerance("eval/decoder/img1/out", 1e-6, bounds) == parity.FLOOR


def test_measure_noise_refuses_other_fixtures(tmp_path, capsys):
    for suffix in (".npz", ".json"):
        shutil.copy(UNSEEN.with_suffix(suffix), tmp_path / ("mine" + suffix))
    assert parity_cli.main([str(tmp_path / "mine.npz"), "--measure-noise"]) == 2
    assert "pass itself" in capsys.readouterr().err


def _failures(out: str) -> set:
    return set(re.findall(r"^FAIL (\S+)", out, flags=re.M))


def test_unseen_official_dump_passes_both_modes(cached_runs, capsys):
    assert parity.fixture_noise(UNSEEN) is None, "the unseen-fixture test data must not have stored noise"
    rc = parity_cli.main([str(UNSEEN)])
    out = capsys.readouterr().out
    assert rc == 0, out
    last = out.strip().splitlines()[-1]
    assert "unseen fixture" in last
    assert float(re.search(r"worst error/tolerance ([\d.]+)", last).group(1)) <= 0.5, last


def plant(src: Path, dst_dir: Path, changes: dict) -> Path:
    """Copy fixture ``src`` into ``dst_dir`` with ``{name: fraction}``: ``fraction x`` the array's range added at
    three positions (its first, middle and last element)."""
    arrays = dict(np.load(src))
    for name, frac in changes.items():
        a = arrays[name].astype(np.float32).copy()
        flat = a.reshape(-1)
        delta = frac * float(np.max(np.abs(flat)))
        for i in (0, flat.size // 2, flat.size - 1):
            flat[i] += delta
        arrays[name] = a
    dst = dst_dir / src.name
    np.savez_compressed(dst, **arrays)
    shutil.copy(src.with_suffix(".json"), dst.with_suffix(".json"))
    return dst


def _tolerances(out: str) -> dict:
    return dict(re.findall(r"^(?:ok  |FAIL) (\S+)\s.* tol=(\S+)", out, flags=re.M))


def test_planted_errors_fail_exactly_there(cached_runs, tmp_path, capsys):
    """Errors at about twice their tolerance, at three positions: 2e-4 of a decoder output's range (its
    tolerance is the 1e-4 floor; its noise ~1e-6) and 3e-3 at a match certainty (tolerance ~1.2e-3, set by
    e_max; its noise ~5e-5). Exactly those two fail, and the tolerances are the faithful file's: they never
    look at the reference arrays."""
    assert parity_cli.main([str(UNSEEN), "--mode", "official", "-v"]) == 0
    faithful = _tolerances(capsys.readouterr().out)
    planted = {"official/decoder/img1/out": 2e-4, "official/post/match21_inverse/certainty": 3e-3}
    bad = plant(UNSEEN, tmp_path, planted)
    assert parity_cli.main([str(bad), "--mode", "official", "-v"]) == 1
    out = capsys.readouterr().out
    assert _failures(out) == set(planted), out
    assert _tolerances(out) == faithful


HIGH = DATA / "micro_high_48x64_64x48.npz"


def test_high_res_official_dump_passes_both_modes(cached_runs, capsys):
    """``tests/data/micro_high_48x64_64x48``: ``dump_fixture.py --res high`` (coarse 48x64 + 64x48, fine
    96x128 + 128x96, crop windows of long side 64, several crop pairs in each mode). Every ``high/*`` array is
    compared; the crop windows, the selected pairs (in order) and the crop matches exactly."""
    arrays = np.load(HIGH)
    assert all(len(arrays[f"{m}/high/crops/cells1"]) >= 2 for m in parity.MODES)
    assert parity_cli.main([str(HIGH), "-v"]) == 0
    out = capsys.readouterr().out
    compared = set(re.findall(r"^ok   (\S+)", out, flags=re.M))
    high = {k for k in arrays if "/high/" in k}
    assert high <= compared, sorted(high - compared)
    for m in parity.MODES:
        for name in ("crops/grid1", "crops/grid2", "crops/cells1", "crops/cells2", "crops/xy1", "fine/xy2"):
            assert re.search(rf"^ok   {m}/high/{name}\s.* rel=0\.000e\+00 tol=0\.0e\+00", out, flags=re.M), name


def test_high_res_planted_errors_fail_exactly_there(cached_runs, tmp_path, capsys):
    """A crop window of image 1 shifted by one pixel, and an upsample-mode flow (scale 2, image 1 -> 2) moved by
    about twice its tolerance at three positions: exactly those two arrays fail."""
    assert parity_cli.main([str(HIGH), "--mode", "official", "-v"]) == 0
    faithful = _tolerances(capsys.readouterr().out)
    flow = "official/high/corresps12/s2/flow"
    bad = plant(HIGH, tmp_path, {flow: 2 * float(faithful[flow])})
    arrays = dict(np.load(bad))
    cells = arrays["official/high/crops/cells1"].copy()
    cells[0, [0, 2]] += 1
    arrays["official/high/crops/cells1"] = cells
    np.savez_compressed(bad, **arrays)
    assert parity_cli.main([str(bad), "--mode", "official", "-v"]) == 1
    out = capsys.readouterr().out
    assert _failures(out) == {flow, "official/high/crops/cells1"}, out
    assert _tolerances(out) == faithful
