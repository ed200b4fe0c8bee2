"""Append one benchmark process's result rows to a side-by-side results file: the recorder that
``bench/official/side_by_side.sh`` and ``bench/onnx/side_by_side.sh`` share.

    python3 bench/record_rows.py STDOUT_FILE RESULTS --round R --impl NAME --rc RC --batch ID \\
        --loadavg-before "L1 L5 L15" [--loadavg-after "L1 L5 L15"]

Every JSON object line of STDOUT_FILE (a benchmark's stdout) is a result row, except per-stage rows (those with
a ``"stage"`` key); other lines are logs. A row's own ``"batch"`` (the benchmark's pairs per call) is kept as
``"pairs_per_call"`` so that it cannot replace the invocation id ``--batch`` that the scripts' summaries select
by; its ``"impl"`` gives way to ``--impl``. A process that printed no row leaves one error row with its exit
status. Standard library only: it runs under the system ``python3``.
"""

from __future__ import annotations

import argparse
import json


def result_rows(lines) -> list[dict]:
    rows = []
    for line in lines:
        line = line.strip()
        if not line.startswith("{"):
            continue
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict) and "stage" not in row:
            rows.append(row)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("stdout_file")
    p.add_argument("results")
    p.add_argument("--round", type=int, required=True)
    p.add_argument("--impl", required=True)
    p.add_argument("--rc", type=int, required=True)
    p.add_argument("--batch", required=True, help="this invocation's id")
    p.add_argument("--loadavg-before", required=True)
    p.add_argument("--loadavg-after")
    args = p.parse_args(argv)
    with open(args.stdout_file) as f:
        rows = result_rows(f) or [{"error": f"exit {args.rc}, no JSON line"}]
    load = {"loadavg_before": args.loadavg_before}
    if args.loadavg_after is not None:
        load["loadavg_after"] = args.loadavg_after
    with open(args.results, "a") as f:
        for row in rows:
            row = {("pairs_per_call" if k == "batch" else k): v for k, v in row.items() if k != "impl"}
            d = {**row, "round": args.round, "impl": args.impl, "batch": args.batch, "rc": args.rc, **load}
            f.write(json.dumps(d) + "\n")
            loads = " -> ".join(load.values())
            print(f"  {args.impl}: median_s={d.get('median_s')} run_s={d.get('run_s')} "
                  f"peak_rss_gb={d.get('peak_rss_gb')} load {loads} rc={args.rc}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
