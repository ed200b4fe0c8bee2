#!/usr/bin/env bash
# Same-run CPU timings, in this order: ONNX Runtime on the graph `python -m spider_jax.cli.onnx check` wrote
# (`python -m spider_jax.cli.onnx time`), spider_jax (python -m spider_jax.bench, float32) and the official PyTorch SPIDER
# (bench/official/run_official.py, built by bench/official/setup.sh), ROUNDS rounds, one process at a
# time, each pinned to the same THREADS cores (taskset) with OMP/MKL/OPENBLAS_NUM_THREADS=THREADS, as
# bench/official/side_by_side.sh does.
#
#   ONNX=/tmp/spider_onnx_released/spider.onnx bash bench/onnx/side_by_side.sh [ROUNDS]     (default 1)
#   env: SIZE=384x512 RUNS=3 THREADS=2 DEST=<repo>/.cache/official_bench RESULTS=$DEST/results_onnx.jsonl
#        OURS_PY=<repo>/.venv/bin/python ORT_PY=<repo>/.cache/venv_onnx/bin/python
#        OFFICIAL_ARGS="--bn eval" (default: none, the official batch statistics, as the ONNX graph has)
# Every JSON line goes to RESULTS with "round", "impl", "batch" and "loadavg_before"/"loadavg_after"
# (/proc/loadavg's first three fields: the machine may be shared).
set -uo pipefail
ROUNDS=${1:-1}
case "$ROUNDS" in '' | *[!0-9]* | 0) echo "error: ROUNDS must be a positive integer, got '$ROUNDS'" >&2; exit 2 ;; esac
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
MAIN=$(cd "$HERE/../.." && pwd)
SIZE=${SIZE:-384x512} RUNS=${RUNS:-3} THREADS=${THREADS:-2}
OFFICIAL_ARGS=${OFFICIAL_ARGS:-}
export DEST=${DEST:-$MAIN/.cache/official_bench}
RESULTS=${RESULTS:-$DEST/results_onnx.jsonl}
OFFICIAL_PY=$DEST/venv/bin/python
OURS_PY=${OURS_PY:-$MAIN/.venv/bin/python}
ORT_PY=${ORT_PY:-$MAIN/.cache/venv_onnx/bin/python}
ONNX=${ONNX:?set ONNX=path/to/spider.onnx (python -m spider_jax.cli.onnx check --size $SIZE --out DIR writes DIR/spider.onnx)}
for f in "$OFFICIAL_PY" "$OURS_PY" "$ORT_PY"; do
  [[ -x $f ]] || { echo "missing $f (bench/official/setup.sh, bench/onnx/setup.sh, or set OURS_PY/ORT_PY)" >&2; exit 2; }
done
[[ -f $ONNX ]] || { echo "missing $ONNX" >&2; exit 2; }
(( THREADS <= $(nproc) )) || { echo "THREADS=$THREADS > nproc" >&2; exit 2; }
CPUS=0-$((THREADS - 1))
BATCH=$(date -u +%Y%m%dT%H%M%SZ)-$$
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
mkdir -p "$(dirname "$RESULTS")"

pinned() {
  taskset -c "$CPUS" env -u XLA_FLAGS OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS" \
    OPENBLAS_NUM_THREADS="$THREADS" "$@"
}

one() {  # one ROUND IMPL CMD...: run, then append its result rows with the load averages to RESULTS
  local rnd=$1 impl=$2 before after rc
  shift 2
  before=$(cut -d' ' -f1-3 /proc/loadavg)
  (cd "$MAIN" && pinned "$@") >"$TMP/$impl.out" 2>"$TMP/$impl.err"
  rc=$?
  after=$(cut -d' ' -f1-3 /proc/loadavg)
  (( rc == 0 )) || tail -5 "$TMP/$impl.err" >&2
  python3 "$HERE/../record_rows.py" "$TMP/$impl.out" "$RESULTS" --round "$rnd" --impl "$impl" --rc "$rc" \
    --batch "$BATCH" --loadavg-before "$before" --loadavg-after "$after"
}

echo "batch $BATCH: $ROUNDS round(s), size $SIZE, runs $RUNS, threads $THREADS (cpus $CPUS) -> $RESULTS"
for ((r = 1; r <= ROUNDS; r++)); do
  echo "round $r"
  one "$r" onnxruntime "$ORT_PY" -m spider_jax.cli.onnx time "$ONNX" --runs "$RUNS" --threads "$THREADS"
  one "$r" spider_jax env JAX_PLATFORMS=cpu "$OURS_PY" -m spider_jax.bench --size "$SIZE" --runs "$RUNS" \
    --precision float32
  one "$r" official "$OFFICIAL_PY" "$MAIN/bench/official/run_official.py" --size "$SIZE" --runs "$RUNS" \
    --threads "$THREADS" $OFFICIAL_ARGS
done
