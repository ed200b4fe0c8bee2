#!/usr/bin/env bash
# Side-by-side CPU benchmark: the official PyTorch SPIDER (not part of this repository; built by setup.sh
# from clones you provide) vs spider_jax, ROUNDS rounds, one process at a time.
#
#   bash bench/official/side_by_side.sh [ROUNDS]          (default 3; run bench/official/setup.sh first)
#   bash bench/official/side_by_side.sh --help            (this text)
#   env knobs: SIZE=384x512 RUNS=3 THREADS=2 DEST=<repo>/.cache/official_bench RESULTS=$DEST/results.jsonl
#              OFFICIAL_ARGS="--bn official" (or "--bn eval": model.eval(), like spider_jax.bench's eval BN)
#              OURS_PY=<repo>/.venv/bin/python (the interpreter with spider_jax installed)
#
# Each round: run_official.py (with $DEST/venv/bin/python), then `python -m spider_jax.bench` in the repo
# root, as separate processes, one after the other, both pinned to the same THREADS cores (taskset) with
# OMP/MKL/OPENBLAS_NUM_THREADS=THREADS. torch: torch.set_num_threads(THREADS) inside run_official.py.
# XLA:CPU: its Eigen pool has one thread per core it may run on (checked: 2 'tf_XLAEigen' threads with 2
# cores; XLA_FLAGS "--xla_cpu_multi_thread_eigen=true intra_op_parallelism_threads=2" changes nothing), so
# the taskset mask is what pins it; XLA_FLAGS is unset for the run. Every JSON line goes to RESULTS with
# "round", "impl", "batch" (one id per invocation), "loadavg_before"; the summary uses this batch only.
set -uo pipefail

usage() {  # the header comment above, without the leading '# '
  sed -n '2,/^set /{/^set /d;s/^# \{0,1\}//;p}' "${BASH_SOURCE[0]}"
}
case "${1:-}" in
  -h | --help) usage; exit 0 ;;
  '' | *[!0-9]* | 0)
    if [[ -n "${1:-}" ]]; then echo "error: ROUNDS must be a positive integer, got '$1'" >&2; usage >&2; exit 2; fi ;;
esac
if (( $# > 1 )); then echo "error: one argument at most (ROUNDS)" >&2; usage >&2; exit 2; fi
ROUNDS=${1:-3}
SIZE=${SIZE:-384x512}
RUNS=${RUNS:-3}
THREADS=${THREADS:-2}
OFFICIAL_ARGS=${OFFICIAL_ARGS:-}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
MAIN=$(cd "$HERE/../.." && pwd)  # the repo root
export DEST=${DEST:-$MAIN/.cache/official_bench}  # exported: run_official.py finds $DEST/src through it
RESULTS=${RESULTS:-$DEST/results.jsonl}
OFFICIAL_PY=$DEST/venv/bin/python
OURS_PY=${OURS_PY:-$MAIN/.venv/bin/python}
for py in "$OFFICIAL_PY" "$OURS_PY"; do
  if [[ ! -x $py ]]; then
    echo "missing $py (official venv: run bench/official/setup.sh; ours: set OURS_PY)" >&2
    exit 2
  fi
done
mkdir -p "$(dirname "$RESULTS")"
BATCH=$(date -u +%Y%m%dT%H%M%SZ)-$$
NCPU=$(nproc)
if (( THREADS > NCPU )); then echo "THREADS=$THREADS > nproc=$NCPU" >&2; exit 2; fi
CPUS=0-$((THREADS - 1))
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

pinned() {  # run "$@" pinned to $CPUS with the thread settings
  taskset -c "$CPUS" env -u XLA_FLAGS OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS" \
    OPENBLAS_NUM_THREADS="$THREADS" "$@"
}

record() {  # record ROUND IMPL RC STDOUT_FILE LOADAVG
  python3 "$HERE/../record_rows.py" "$4" "$RESULTS" --round "$1" --impl "$2" --rc "$3" --batch "$BATCH" \
    --loadavg-before "$5"
}

echo "batch $BATCH: $ROUNDS rounds, size $SIZE, runs $RUNS, threads $THREADS (cpus $CPUS) -> $RESULTS"
for ((r = 1; r <= ROUNDS; r++)); do
  echo "round $r"
  load=$(cut -d' ' -f1-3 /proc/loadavg)
  pinned "$OFFICIAL_PY" "$HERE/run_official.py" --size "$SIZE" --runs "$RUNS" --threads "$THREADS" \
    $OFFICIAL_ARGS >"$TMP/official.out" 2>"$TMP/official.err"
  rc=$?
  (( rc == 0 )) || tail -5 "$TMP/official.err" >&2
  record "$r" official "$rc" "$TMP/official.out" "$load"

  load=$(cut -d' ' -f1-3 /proc/loadavg)
  (cd "$MAIN" && pinned JAX_PLATFORMS=cpu "$OURS_PY" -m spider_jax.bench --size "$SIZE" --runs "$RUNS") \
    >"$TMP/ours.out" 2>"$TMP/ours.err"
  rc=$?
  (( rc == 0 )) || tail -5 "$TMP/ours.err" >&2
  record "$r" spider_jax "$rc" "$TMP/ours.out" "$load"
done

python3 - "$RESULTS" "$BATCH" <<'PY'
import json, statistics, sys
results, batch = sys.argv[1:]
rows = [json.loads(l) for l in open(results) if l.strip()]
rows = [d for d in rows if d.get("batch") == batch]
by = {}
for d in rows:
    by.setdefault(d["round"], {})[d["impl"]] = d
keys = ("median_s", "peak_rss_gb")
ratios = {k: [] for k in keys}
vals = {(i, k): [] for i in ("official", "spider_jax") for k in keys}
print(f"\nbatch {batch}: ratio ours/official (spider_jax / official PyTorch)")
print(f"{'round':>5} {'official s':>11} {'ours s':>8} {'time ratio':>10} {'official GB':>11} {'ours GB':>8} {'RSS ratio':>9}")
for rnd in sorted(by):
    o, j = by[rnd].get("official", {}), by[rnd].get("spider_jax", {})
    cells = []
    for k in keys:
        a, b = o.get(k), j.get(k)
        if a is not None:
            vals[("official", k)].append(a)
        if b is not None:
            vals[("spider_jax", k)].append(b)
        r = b / a if (a and b is not None) else None
        if r is not None:
            ratios[k].append(r)
        cells.append((a, b, r))
    fmt = lambda v, p: "-" if v is None else f"{v:.{p}f}"
    (a1, b1, r1), (a2, b2, r2) = cells
    print(f"{rnd:>5} {fmt(a1, 2):>11} {fmt(b1, 2):>8} {fmt(r1, 3):>10} {fmt(a2, 2):>11} {fmt(b2, 2):>8} {fmt(r2, 3):>9}")
med = lambda xs: statistics.median(xs) if xs else None
summary = {
    "batch": batch,
    "rounds": len(by),
    "median_over_rounds": {
        "official_median_s": med(vals[("official", "median_s")]),
        "ours_median_s": med(vals[("spider_jax", "median_s")]),
        "time_ratio_ours_over_official": med(ratios["median_s"]),
        "official_peak_rss_gb": med(vals[("official", "peak_rss_gb")]),
        "ours_peak_rss_gb": med(vals[("spider_jax", "peak_rss_gb")]),
        "rss_ratio_ours_over_official": med(ratios["peak_rss_gb"]),
    },
}
print(json.dumps(summary))
PY
