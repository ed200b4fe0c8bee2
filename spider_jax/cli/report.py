"""``spider-report`` (``python -m spider_jax.eval.report``): results files laid out as the paper's Table 1
(Markdown, CSV, one PNG bar chart per benchmark); the layout: :mod:`spider_jax.eval.report`.

    spider-report results/*.json [--metric auc5|auc10|auc20] [--out results/table]
"""

from __future__ import annotations

import argparse
import json
import sys

from spider_jax.eval import report


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="spider-report", description=report.__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", help="results JSON files written by spider-eval (eval.py)")
    ap.add_argument("--metric", default="auc5", choices=report.METRICS,
                    help="the pose AUC to tabulate: %(choices)s (default auc5, as the paper)")  # fmt: skip
    ap.add_argument("--out", default="results/table",
                    help="folder for table.md, table.csv and the PNG charts (default results/table)")  # fmt: skip
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    results = []
    for path in args.results:
        try:
            with open(path) as f:
                results.append((path, json.load(f)))
        except (OSError, ValueError) as e:
            print(f"error: {path}: {e}", file=sys.stderr)
            return 2
    rows = report.build_table(results, args.metric)
    if not rows:
        print("error: no Table-1 results among the files", file=sys.stderr)
        return 2
    written = report.write_report(rows, args.out, args.metric)
    print(report.to_markdown(rows, args.metric))
    print("wrote " + ", ".join(written))
    return 0
