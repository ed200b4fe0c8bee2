#!/usr/bin/env bash
# The ONNX export environment: jax2onnx 0.17.1 requires orbax-checkpoint<0.11.37, which conflicts
# with the project's orbax-checkpoint==0.12.13, so it lives in a venv of its own, .cache/venv_onnx.
# spider_jax goes in with --no-deps (the ONNX path never loads an orbax checkpoint: --fixture or random
# weights, or a checkpoint read beforehand in the main venv); jax, jaxlib, flax at the main venv's pins.
#   bash bench/onnx/setup.sh        # then: .cache/venv_onnx/bin/python -m spider_jax.cli.onnx check ...
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PYTHON:-python3.11}
VENV=.cache/venv_onnx
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
pin() { grep -E "^$1==" constraints.txt; }
"$VENV/bin/pip" install -q "jax2onnx==0.17.1" "onnxruntime>=1.20" "onnx>=1.17" \
    "$(pin jax)" "$(pin jaxlib)" "$(pin flax)" "$(pin numpy)" "$(pin ml_dtypes)" "$(pin pillow)" \
    "$(pin opencv-python-headless)" "$(pin flatbuffers)"
"$VENV/bin/pip" install -q --no-deps -e .
"$VENV/bin/python" -c "import jax, jax2onnx, onnxruntime, flax; print('venv_onnx:', jax.__version__, jax2onnx.__version__ if hasattr(jax2onnx, '__version__') else '', onnxruntime.__version__, flax.__version__)"
