"""Results files laid out as the paper's Table 1, in Markdown and CSV, plus one PNG bar chart per benchmark.

    spider-report results/*.json [--metric auc5|auc10|auc20] [--out results/table]
    python -m spider_jax.eval.report ...     # the same command (spider_jax.cli.report)

Columns: resolution, method, mean, the in-domain benchmarks (MegaDepth-1500, ScanNet-1500,
Aerial-MegaDepth), then ZEB's twelve datasets (GL3 ... GTA, from one ``--bench zeb`` results file's
``per_dataset``). A row is one (resolution, method): SPIDER at 512 (``--res low``) or 512 + 1600
(``--res high``), SIFT at the stored resolution; a non-default estimator is part of the method
("SIFT + poselib"), since it changes the numbers. Cells without a results file stay empty; the mean
is over the filled cells of the row and is starred when that is fewer than all fifteen. Homography
results (HPatches) are not part of Table 1 and are skipped with a note. AUC@5 by default, as in the paper.
"""

from __future__ import annotations

import csv
import io
import os
import sys

import cv2
import numpy as np

from spider_jax.eval.zeb import DATASETS as ZEB

IN_DOMAIN = (("megadepth1500", "MegaDepth-1500"), ("scannet1500", "ScanNet-1500"), ("aerialmega", "Aerial-MegaDepth"))
COLUMNS = [title for _, title in IN_DOMAIN] + [d.column for d in ZEB]
METRICS = ("auc5", "auc10", "auc20")


def row_key(result: dict) -> tuple[str, str]:
    """``(resolution, method)`` of one results file."""
    cfg = result.get("config", {})
    matcher = cfg.get("matcher", "?")
    if matcher == "spider":
        coarse, fine = cfg.get("coarse_size", 512), cfg.get("fine_size", 1600)
        resolution = f"{coarse} + {fine}" if cfg.get("res") == "high" else str(coarse)
        method = "SPIDER" if cfg.get("ensemble", "concat") == "concat" else f"SPIDER ({cfg['ensemble']})"
    else:
        resolution, method = "original", matcher.upper() if matcher == "sift" else matcher
    estimator = (result.get("estimator") or {}).get("name", cfg.get("estimator", "opencv"))
    if estimator not in ("opencv", "ransac"):
        method += f" + {estimator}"
    return resolution, method


def cells(result: dict, metric: str) -> dict[str, float]:
    """The Table-1 cells (column -> value) one results file fills."""
    bench = result.get("config", {}).get("bench")
    if bench == "zeb":
        per = result.get("per_dataset", {})
        return {d.column: float(per[d.folder][metric]) for d in ZEB if d.folder in per}
    titles = dict(IN_DOMAIN)
    return {titles[bench]: float(result[metric])} if bench in titles and metric in result else {}


def build_table(results: list[tuple[str, dict]], metric: str = "auc5", warn=None):
    """``rows``: (resolution, method) -> {column: value}, in the order first seen; a later file that fills
    the same cell replaces it (with a note on ``warn``)."""
    warn = warn or sys.stderr
    rows: dict[tuple[str, str], dict[str, float]] = {}
    for path, result in results:
        filled = cells(result, metric)
        if not filled:
            bench = result.get("config", {}).get("bench")
            print(f"note: {path}: {bench} is not a Table-1 benchmark, skipped", file=warn)
            continue
        row = rows.setdefault(row_key(result), {})
        for column, value in filled.items():
            if column in row:
                print(f"note: {path} replaces {row_key(result)} {column}", file=warn)
            row[column] = value
    return rows


def _mean(row: dict) -> str:
    if not row:
        return ""
    star = "" if len(row) == len(COLUMNS) else "*"
    return f"{np.mean(list(row.values())):.1f}{star}"


def _records(rows) -> list[list[str]]:
    return [
        [res, method, _mean(row), *(f"{row[c]:.1f}" if c in row else "" for c in COLUMNS)]
        for (res, method), row in rows.items()
    ]


def to_markdown(rows, metric: str = "auc5") -> str:
    header = ["Resolution", "Method", "Mean", *COLUMNS]
    label = {"auc5": "AUC@5°", "auc10": "AUC@10°", "auc20": "AUC@20°"}[metric]
    lines = [
        f"Pose {label} (%). In-domain: {', '.join(t for _, t in IN_DOMAIN)}; ZEB: "
        + ", ".join(f"{d.column} = {d.title}" for d in ZEB)
        + ".",
        "",
    ]
    lines += ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * len(COLUMNS)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in _records(rows)]
    if any(r[2].endswith("*") for r in _records(rows)):
        lines += ["", f"\\* mean over the filled columns only (fewer than all {len(COLUMNS)})."]
    return "\n".join(lines) + "\n"


def to_csv(rows) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["resolution", "method", "mean", *COLUMNS])
    writer.writerows(_records(rows))
    return buf.getvalue()


def bar_chart(title: str, labels: list[str], values: list[float], path: str, width: int = 760) -> str:
    """A horizontal bar chart (cv2 drawing, no plotting library): one bar per method, value written."""
    font, bar_h, gap, left, top = cv2.FONT_HERSHEY_SIMPLEX, 26, 10, 230, 48
    height = top + len(labels) * (bar_h + gap) + 30
    img = np.full((height, width, 3), 255, np.uint8)
    cv2.putText(img, title, (12, 30), font, 0.7, (20, 20, 20), 2, cv2.LINE_AA)
    span = width - left - 70
    for k, (label, value) in enumerate(zip(labels, values)):
        y = top + k * (bar_h + gap)
        cv2.putText(img, label[:30], (12, y + 18), font, 0.5, (40, 40, 40), 1, cv2.LINE_AA)
        x1 = left + int(round(span * min(max(value, 0.0), 100.0) / 100.0))
        colour = (180, 119, 31) if "SPIDER" in label else (14, 127, 255)
        cv2.rectangle(img, (left, y), (max(x1, left + 1), y + bar_h), colour, -1)
        cv2.putText(img, f"{value:.1f}", (x1 + 6, y + 18), font, 0.5, (20, 20, 20), 1, cv2.LINE_AA)
    cv2.line(img, (left, top - 4), (left, height - 24), (0, 0, 0), 1)
    for tick in (0, 25, 50, 75, 100):
        x = left + span * tick // 100
        cv2.putText(img, str(tick), (x - 8, height - 8), font, 0.4, (90, 90, 90), 1, cv2.LINE_AA)
    if not cv2.imwrite(path, img):
        raise OSError(f"cannot write {path}")
    return path


def write_report(rows, out_dir: str, metric: str = "auc5") -> list[str]:
    """``table.md``, ``table.csv`` and ``{column}.png`` for every column with results, under ``out_dir``."""
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name, text in (("table.md", to_markdown(rows, metric)), ("table.csv", to_csv(rows))):
        path = os.path.join(out_dir, name)
        with open(path, "w", newline="") as f:
            f.write(text)
        written.append(path)
    for column in COLUMNS:
        have = [(f"{m} ({res})", row[column]) for (res, m), row in rows.items() if column in row]
        if have:
            path = os.path.join(out_dir, f"{column.replace(' ', '_')}.png")
            written.append(bar_chart(f"{column}: pose AUC@{metric[3:]} (%)", *map(list, zip(*have)), path))
    return written


if __name__ == "__main__":  # python -m spider_jax.eval.report: the command (spider-report) lives in spider_jax.cli
    from spider_jax.cli.report import main

    raise SystemExit(main())
