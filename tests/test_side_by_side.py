"""``bench/official/side_by_side.sh`` on stand-in interpreters: one JSON line each, as ``run_official.py``
and ``python -m spider_jax.bench`` print them, so the script's bookkeeping (the rows it records, the
ratio summary) is checked without torch or a model."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "official" / "side_by_side.sh"


def _fake_python(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f"#!/bin/sh\necho 'log line'\necho '{json.dumps(row)}'\n")
    path.chmod(0o755)


def _stand_ins(tmp_path: Path) -> dict:
    """The environment of a run on stand-ins for the official venv's and our interpreters."""
    dest = tmp_path / "official"
    _fake_python(dest / "venv" / "bin" / "python", {"median_s": 30.0, "peak_rss_gb": 4.0})
    # the benchmark's row has its own "batch" (pairs per call): it must not hide the round's row
    _fake_python(tmp_path / "ours" / "python", {"batch": 1, "median_s": 24.0, "peak_rss_gb": 4.6})
    env = {**os.environ, "DEST": str(dest), "OURS_PY": str(tmp_path / "ours" / "python"), "THREADS": "1"}
    return env | {"RESULTS": str(tmp_path / "results.jsonl")}


@pytest.mark.skipif(shutil.which("taskset") is None, reason="side_by_side.sh pins with taskset")
def test_the_summary_pairs_both_rows_of_a_round(tmp_path):
    env = _stand_ins(tmp_path)
    out = subprocess.run(["bash", str(SCRIPT), "1"], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])["median_over_rounds"]
    assert summary["time_ratio_ours_over_official"] == pytest.approx(0.8)
    assert summary["rss_ratio_ours_over_official"] == pytest.approx(1.15)
    rows = [json.loads(line) for line in open(env["RESULTS"])]
    assert [r["impl"] for r in rows] == ["official", "spider_jax"]
    assert rows[1]["pairs_per_call"] == 1 and rows[0]["batch"] == rows[1]["batch"]


def test_help_prints_the_usage():
    out = subprocess.run(["bash", str(SCRIPT), "--help"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "ROUNDS" in out.stdout


@pytest.mark.skipif(shutil.which("taskset") is None, reason="side_by_side.sh pins with taskset")
def test_the_onnx_script_keeps_each_rows_invocation_id(tmp_path):
    """``bench/onnx/side_by_side.sh``: ONNX Runtime, ours and the official code, one row each, all with this
    invocation's id (the benchmark's own ``batch`` recorded as ``pairs_per_call``)."""
    env = _stand_ins(tmp_path)
    _fake_python(tmp_path / "ort" / "python", {"median_s": 60.0, "peak_rss_gb": 7.0})
    (tmp_path / "spider.onnx").write_bytes(b"")
    env |= {"ORT_PY": str(tmp_path / "ort" / "python"), "ONNX": str(tmp_path / "spider.onnx")}
    script = SCRIPT.parents[1] / "onnx" / "side_by_side.sh"
    out = subprocess.run(["bash", str(script), "1"], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in open(env["RESULTS"])]
    assert [r["impl"] for r in rows] == ["onnxruntime", "spider_jax", "official"]
    assert len({r["batch"] for r in rows}) == 1 and rows[1]["pairs_per_call"] == 1
    assert [r["median_s"] for r in rows] == [60.0, 24.0, 30.0]


def test_the_shared_recorder_skips_logs_and_stage_rows_and_records_a_silent_failure(tmp_path):
    """``bench/record_rows.py``, which both scripts call: result rows only, and an error row for a process
    that printed none."""
    recorder = SCRIPT.parents[1] / "record_rows.py"
    out, results = tmp_path / "out.txt", tmp_path / "results.jsonl"
    out.write_text('log {"not": "json"\n{"stage": "encoder", "s": 7.0}\n{"median_s": 3.0, "batch": 2, "impl": "x"}\n')
    common = ["--round", "2", "--batch", "ID", "--loadavg-before", "1 2 3"]
    for impl, rc in (("ours", 0), ("theirs", 1)):
        cmd = ["python3", str(recorder), str(out), str(results), "--impl", impl, "--rc", str(rc), *common]
        subprocess.run(cmd, check=True, capture_output=True, timeout=60)
        out.write_text("Traceback: no row\n")
    rows = [json.loads(line) for line in open(results)]
    assert rows[0] == {"median_s": 3.0, "pairs_per_call": 2, "round": 2, "impl": "ours", "batch": "ID", "rc": 0,
                       "loadavg_before": "1 2 3"}  # fmt: skip
    assert rows[1]["error"] == "exit 1, no JSON line" and rows[1]["impl"] == "theirs" and len(rows) == 2
