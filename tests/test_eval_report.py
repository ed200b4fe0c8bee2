"""``python -m spider_jax.eval.report``: results files as the paper's Table 1 (Markdown, CSV, PNG charts)."""

from __future__ import annotations

import csv
import importlib
import json

import cv2
import numpy as np

from spider_jax.cli import report as report_cli
from spider_jax.data import synthetic as S
from spider_jax.eval.zeb import DATASETS as ZEB
from spider_jax.testing import layouts as L

eval_cli = importlib.import_module("eval")


def _result(bench, matcher="sift", estimator="opencv", res=None, **values):
    cfg = {"bench": bench, "matcher": matcher, "estimator": estimator}
    if matcher == "spider":
        cfg |= {"res": res or "low", "coarse_size": 512, "fine_size": 1600, "ensemble": "concat"}
    return {**values, "config": cfg, "estimator": {"name": estimator}}


def _write(tmp_path, name, result):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(result))
    return str(path)


def test_table_markdown_csv_and_charts(tmp_path, capsys):
    per = {d.folder: {"auc5": 10.0 + k, "auc10": 20.0 + k, "auc20": 30.0 + k, "n_pairs": 5} for k, d in enumerate(ZEB)}
    files = [
        _write(tmp_path, "md_sift", _result("megadepth1500", auc5=40.0, auc10=55.0, auc20=70.0)),
        _write(tmp_path, "md_sift_pl", _result("megadepth1500", estimator="poselib", auc5=50.0, auc10=60, auc20=75)),
        _write(tmp_path, "md_spider", _result("megadepth1500", "spider", auc5=62.5, auc10=75.0, auc20=85.0)),
        _write(tmp_path, "sn_spider", _result("scannet1500", "spider", auc5=30.0, auc10=50.0, auc20=65.0)),
        _write(tmp_path, "ae_spider", _result("aerialmega", "spider", auc5=20.0, auc10=40.0, auc20=60.0)),
        _write(tmp_path, "zeb_spider", _result("zeb", "spider", auc5=99.0, per_dataset=per)),
        _write(tmp_path, "md_spider_hi", _result("megadepth1500", "spider", res="high", auc5=66.0, auc10=1, auc20=2)),
        _write(tmp_path, "hp", _result("hpatches", auc3=1.0, auc5=2.0, auc10=3.0)),
    ]
    out = tmp_path / "table"
    assert report_cli.main([*files, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "hpatches is not a Table-1 benchmark" in captured.err
    md = (out / "table.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| Resolution"))
    assert header.split(" | ")[3:6] == ["MegaDepth-1500", "ScanNet-1500", "Aerial-MegaDepth"]
    assert header.rstrip(" |").split(" | ")[-12:] == [d.column for d in ZEB]
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert [(r["resolution"], r["method"]) for r in rows] == [
        ("original", "SIFT"),
        ("original", "SIFT + poselib"),
        ("512", "SPIDER"),
        ("512 + 1600", "SPIDER"),
    ]
    spider = rows[2]
    assert spider["MegaDepth-1500"] == "62.5" and spider["GL3"] == "10.0" and spider["GTA"] == "21.0"
    full = [62.5, 30.0, 20.0, *(10.0 + k for k in range(12))]
    assert spider["mean"] == f"{np.mean(full):.1f}"  # all 15 columns: no star
    assert rows[0]["ScanNet-1500"] == "" and rows[0]["mean"] == "40.0*" and "\\* mean over" in md
    charts = {p.name for p in out.glob("*.png")}
    assert charts == {
        f"{c}.png" for c in ("MegaDepth-1500", "ScanNet-1500", "Aerial-MegaDepth", *(d.column for d in ZEB))
    }
    img = cv2.imread(str(out / "MegaDepth-1500.png"))
    assert img is not None and img.shape[1] == 760 and img.shape[0] > 4 * 36
    assert report_cli.main([*files[:1], "--metric", "auc20", "--out", str(out)]) == 0
    assert "| original | SIFT | 70.0* | 70.0 |" in (out / "table.md").read_text()


def test_refusals(tmp_path, capsys):
    assert report_cli.main([str(tmp_path / "missing.json"), "--out", str(tmp_path)]) == 2
    assert report_cli.main([_write(tmp_path, "hp", _result("hpatches", auc5=1.0)), "--out", str(tmp_path)]) == 2
    assert "no Table-1 results" in capsys.readouterr().err


def test_real_results_files(tmp_path, capsys):
    """eval.py's own output (SIFT on a mini MegaDepth-1500 and Aerial layout) goes straight into the table;
    Aerial-MegaDepth says it evaluates all pairs rather than the official 300."""
    from .test_eval import _write_aerial

    L.write_megadepth1500_layout(str(tmp_path / "md"), 2, H=96, W=128, seed=0)
    _write_aerial(tmp_path / "ae", [S.make_pair(i, 96, 128, seed=7) for i in range(2)])
    files = []
    for bench, root in (("megadepth1500", "md"), ("aerialmega", "ae")):
        out = tmp_path / f"{bench}.json"
        args = ["--bench", bench, "--data-root", str(tmp_path / root), "--matcher", "sift", "--out", str(out)]
        assert eval_cli.main(args) == 0
        files.append(str(out))
    assert "evaluating all 2 pairs" in capsys.readouterr().err
    assert "300" in json.loads(open(files[1]).read())["config"]["pairs_note"]
    assert report_cli.main([*files, "--out", str(tmp_path / "t")]) == 0
    row = next(csv.DictReader(open(tmp_path / "t" / "table.csv")))
    assert row["method"] == "SIFT" and row["MegaDepth-1500"] and row["Aerial-MegaDepth"] and not row["GL3"]
