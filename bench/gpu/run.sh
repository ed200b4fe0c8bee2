#!/usr/bin/env bash
# One prepared benchmark run on a GPU host without network (an H100 / H200 image with Python 3.12, jax + the
# CUDA plugin, flax, optax, orbax, chex, OpenCV, torch; grain not needed).
#
#   bash bench/gpu/run.sh [--dry-run] [OUT_DIR]      # OUT_DIR: default $OUT, else results/gpu-<time>
#
# Writes OUT_DIR/results.jsonl as it goes: one JSON line per measurement (tagged "measurement"), then one
# status line per step ({"measurement": ..., "status": "ok" | "failed" | "timeout" | "skipped", "rc",
# "wall_s"}), so a time-out still leaves every finished result. Each step is its own process under
# `timeout`; a failed step does not stop the others. Logs: OUT_DIR/logs/<step>.log.
#
# Steps (in order; after `compat`, a step is skipped once the time budget for the measurements, BUDGET_S=480 s
# by default, cannot fit it; `compat` has its own limit, COMPAT_S=300 s, and SKIP_COMPAT=1 skips it):
#   install     pip install --no-deps --no-build-isolation -e . (plus those of bench/gpu/wheels/*.whl the image
#               lacks: bench/gpu/fetch_wheels.sh fetches pytest & co. and Pillow beforehand); the steps run
#               with PYTHONPATH=<repo> anyway
#   env         python, jax.devices(), package versions, what float32 matmuls run as
#   compat      .ci/compat on the host's jax, on its CPU (JAX_PLATFORMS=cpu: the tolerances are CPU ones):
#               micro parity in both BatchNorm modes + `pytest -m compat` (the Python 3.12 subset of .ci/run)
#   parity_gpu  micro parity on the GPU in float32 (jax_default_matmul_precision=highest: no TF32); at the
#               end, time permitting, parity_gpu_default_precision: the same at the default (TF32) precision
#   infer_*     python -m spider_jax.bench at 384x512, --batch 1,max, per precision (float32, official,
#               bfloat16): pairs/s, compile s, peak device memory, MFU vs the card's dense peak
#   train_*     bench/train_bench.py, the released warp_head step at 384x512: its policy (bfloat16, remat
#               heads, grad_accum 4) and float32
#   official_*  bench/official/run_official.py with the host's torch on the same GPU, float32 (autocast
#               off) and bfloat16 (autocast over the whole call); needs the official sources beside this
#               script (bench/gpu/official_src/{spider,mast3r}, or OFFICIAL_SRC), never committed
#
# --dry-run: the same steps on CPU at tiny sizes (micro widths, 64x64 / 32x32, 1 run) into OUT_DIR, without
# installing anything, without the compat step (.ci/run runs that subset), without train_float32 (the
# train_default code path at another precision) and without infer_official (infer_float32's at another
# precision); tests/test_compat.py runs it.
# Environment: PYTHON (default python3), BUDGET_S, COMPAT_S, SKIP_COMPAT, SCALE (timeout multiplier; dry run
# 5), JAX_CACHE_DIR (persistent compilation cache, default .cache/jax_cache), TRAIN_BATCH (default 16),
# MAX_BATCH (cap of the largest inference batch, default 64), OFFICIAL_SRC, OFFICIAL_PYTHON.
set -uo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
DRY=0
DEST="${OUT:-}"
for arg in "$@"; do
  case "$arg" in
    --dry-run) DRY=1 ;;
    -h | --help) awk 'NR > 1 && !/^#/ {exit} NR > 1 {print}' "$0"; exit 0 ;;
    *) DEST="$arg" ;;
  esac
done
DEST="${DEST:-$REPO/results/gpu-$(date +%Y%m%d-%H%M%S)}"
mkdir -p "$DEST/logs" "$DEST/raw"
DEST="$(cd "$DEST" && pwd)"
RES="$DEST/results.jsonl"
PY="${PYTHON:-python3}"
CACHE="${JAX_CACHE_DIR:-$REPO/.cache/jax_cache}"  # persistent compilation cache: a rerun skips the compiles
cd "$REPO"
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"

if [ "$DRY" = 1 ]; then
  export JAX_PLATFORMS=cpu
  BUDGET_S="${BUDGET_S:-3600}" SCALE="${SCALE:-10}"  # XLA:CPU compiles on 2 shared cores: 10x the GPU limits
  SIZE=64x64 TRAIN_SIZE=32x32 MODEL=tiny TRAIN_CONFIG=warp_head_tiny RUNS=1 BATCHES=1 TRAIN_BATCH=2 ACCUM=2
  MAX_BATCH="${MAX_BATCH:-2}" PARITY_MODES=eval OFFICIAL_SIZE=64x64 OFFICIAL_DEVICE=cpu
  TRAIN_POLICY="--precision bfloat16 --remat heads"  # warp_head's policy (warp_head_tiny's is float32, none)
else
  BUDGET_S="${BUDGET_S:-480}" SCALE="${SCALE:-1}"
  SIZE=384x512 TRAIN_SIZE=384x512 MODEL=full TRAIN_CONFIG=warp_head RUNS=3 BATCHES=1,max
  TRAIN_BATCH="${TRAIN_BATCH:-16}" ACCUM=4 MAX_BATCH="${MAX_BATCH:-64}" PARITY_MODES=both
  OFFICIAL_SIZE=384x512 OFFICIAL_DEVICE=cuda TRAIN_POLICY=""  # warp_head's own: bfloat16, remat heads
  export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
fi
START=$SECONDS
export PY REPO HERE CACHE SIZE TRAIN_SIZE MODEL TRAIN_CONFIG RUNS BATCHES TRAIN_BATCH ACCUM MAX_BATCH PARITY_MODES
export OFFICIAL_SIZE OFFICIAL_DEVICE TRAIN_POLICY

# step NAME TIMEOUT_S MIN_S CMD... : run CMD under `timeout` (cut to what is left of the budget), skip it when
# less than MIN_S is left; the tool's own JSON lines go to $DEST/raw/NAME.jsonl ($RAW in CMD).
step() {
  local name="$1" limit=$(($2 * SCALE)) min="$3"
  shift 3
  local left=$((BUDGET_S - (SECONDS - START)))
  local log="$DEST/logs/$name.log" raw="$DEST/raw/$name.jsonl"
  if [ "$left" -lt "$min" ]; then
    "$PY" "$HERE/collect.py" step "$RES" "$name" skipped 0 0 "$log"
    return 0
  fi
  [ "$limit" -gt "$left" ] && limit=$left
  echo "== $name (timeout ${limit} s)" >&2
  local t0=$SECONDS rc status
  RAW="$raw" timeout -k 10 "$limit" bash -c '"$@"' "$name" "$@" >"$log" 2>&1  # the steps are exported functions
  rc=$?
  case $rc in 0) status=ok ;; 124 | 137) status=timeout ;; *) status=failed ;; esac
  "$PY" "$HERE/collect.py" step "$RES" "$name" "$status" "$rc" "$((SECONDS - t0))" "$log" "$raw"
}

run_raw() { "$@" --out "$RAW"; }  # the bench tools append their JSON lines to --out
export -f run_raw

if [ "$DRY" = 0 ]; then
  install() {
    local whl dist  # bench/gpu/fetch_wheels.sh: pytest & co., Pillow; only those the image lacks
    for whl in "$HERE"/wheels/*.whl; do
      [ -e "$whl" ] || continue
      dist=$(basename "$whl" | cut -d- -f1)
      "$PY" -c "import importlib.metadata as m, sys; m.version(sys.argv[1])" "$dist" 2>/dev/null && continue
      "$PY" -m pip install --no-deps --no-index "$whl" || return 1
    done
    # no network: no build isolation (it would fetch setuptools); if this fails the steps still import the
    # checkout through PYTHONPATH
    "$PY" -m pip install --no-deps --no-build-isolation -e "$REPO"
  }
  export -f install
  step install 120 10 install
fi
require=--require-gpu
[ "$DRY" = 1 ] && require=
"$PY" "$HERE/collect.py" env "$RES" $require >"$DEST/logs/env.log" 2>&1 || {
  cat "$DEST/logs/env.log" >&2
  echo "no usable GPU: stopping (results so far: $RES)" >&2
  exit 1
}
"$PY" -c "from spider_jax.bench import float32_matmul_mode as m; import json; print(json.dumps({'measurement': 'matmul', **m()}))" \
  >>"$RES" 2>>"$DEST/logs/env.log"

if [ "$DRY" = 0 ] && [ -z "${SKIP_COMPAT:-}" ]; then
  measure_budget=$BUDGET_S
  BUDGET_S=$((SECONDS - START + ${COMPAT_S:-300}))
  step compat "${COMPAT_S:-300}" 0 env JAX_PLATFORMS=cpu bash "$REPO/.ci/compat" "$PY"
  START=$SECONDS BUDGET_S=$measure_budget # the measurements' budget starts now
else
  "$PY" "$HERE/collect.py" step "$RES" compat skipped 0 0 /dev/null
fi

parity() {
  JAX_DEFAULT_MATMUL_PRECISION=highest JAX_COMPILATION_CACHE_DIR="$CACHE" \
    "$PY" -m spider_jax.parity tests/data/micro.npz --mode "$PARITY_MODES"
}
export -f parity
step parity_gpu 120 30 parity

bench() {
  run_raw "$PY" -m spider_jax.bench --size "$SIZE" --model "$MODEL" --runs "$RUNS" --batch "$BATCHES" \
    --max-batch "$MAX_BATCH" --cache-dir "$CACHE" --precision "$1"
}
export -f bench
step infer_bfloat16 150 40 bench bfloat16
step infer_float32 150 40 bench float32

train() {  # train POLICY...: the step of TRAIN_CONFIG at TRAIN_SIZE, batch TRAIN_BATCH (OOM: a quarter of it)
  local args=(bench/train_bench.py --config "$TRAIN_CONFIG" --size "$TRAIN_SIZE" --runs "$((RUNS + 1))"
    --grad-accum "$ACCUM" --cache-dir "$CACHE" $TRAIN_POLICY "$@")  # later flags win
  run_raw "$PY" "${args[@]}" --batch "$TRAIN_BATCH" && return 0
  local small=$((TRAIN_BATCH / 4 > ACCUM ? TRAIN_BATCH / 4 : ACCUM))
  [ "$small" -lt "$TRAIN_BATCH" ] && run_raw "$PY" "${args[@]}" --batch "$small"
}
export -f train
step train_default 150 40 train  # the config's policy: bfloat16, remat heads
if [ "$DRY" = 0 ]; then
  step train_float32 150 40 train --precision float32
else  # its code path is train_default's; its compile (~2 CPU minutes) would double the dry run
  echo "dry run: train_float32 is train_default with --precision float32" >"$DEST/logs/train_float32.log"
  "$PY" "$HERE/collect.py" step "$RES" train_float32 skipped 0 0 "$DEST/logs/train_float32.log"
fi

export OFFICIAL_SRC="${OFFICIAL_SRC:-$HERE/official_src}"
official() {  # official AUTOCAST
  local args=(--size "$OFFICIAL_SIZE" --runs "$RUNS" --device "$OFFICIAL_DEVICE" --manifest '')
  [ "$OFFICIAL_DEVICE" = cuda ] && args+=(--autocast "$1")
  run_raw "${OFFICIAL_PYTHON:-$PY}" bench/official/run_official.py "${args[@]}"
}
export -f official
if [ -d "$OFFICIAL_SRC/spider" ] && "${OFFICIAL_PYTHON:-$PY}" -c "import torch" 2>/dev/null; then
  step official_float32 120 30 official off
  [ "$DRY" = 0 ] && step official_bfloat16 120 30 official bf16
else
  echo "official sources ($OFFICIAL_SRC/spider) or torch missing: official steps skipped" >"$DEST/logs/official.log"
  "$PY" "$HERE/collect.py" step "$RES" official_float32 skipped 0 0 "$DEST/logs/official.log"
fi
if [ "$DRY" = 0 ]; then
  step infer_official 150 40 bench official
else  # infer_float32's code path with --precision official (tests/test_policy.py checks that precision)
  echo "dry run: infer_official is infer_float32 with --precision official" >"$DEST/logs/infer_official.log"
  "$PY" "$HERE/collect.py" step "$RES" infer_official skipped 0 0 "$DEST/logs/infer_official.log"
fi
if [ "$DRY" = 0 ]; then  # for the record: parity with float32 matmuls at the default precision (TF32 on GPUs)
  parity_tf32() { JAX_COMPILATION_CACHE_DIR="$CACHE" "$PY" -m spider_jax.parity tests/data/micro.npz --mode both; }
  export -f parity_tf32
  step parity_gpu_default_precision 90 30 parity_tf32
fi

echo "done in $((SECONDS - START)) s: $RES" >&2
