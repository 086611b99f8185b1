#!/usr/bin/env bash
# Regenerates the measured tables of docs/performance.md: benchmark model files of the cpu and paper presets
# (random weights, the shapes of real ones), then benchmarks/compare.py on both at 1 and 2 threads.
# Run it on an otherwise idle machine (it prints the load average it started at); about 5 minutes on 2 cores.
#   bash benchmarks/performance.sh [extra compare.py options]
set -euo pipefail
cd "$(dirname "$0")/.."
if ! python -c "import torch, r2diff._engine" 2>/dev/null; then
  echo "performance.sh: this python cannot import torch and r2diff's bindings; run bash scripts/bootstrap.sh and source .venv/bin/activate" >&2
  exit 2
fi
python -c "import onnxruntime" 2>/dev/null || pip install -q "onnx>=1.16" "onnxruntime>=1.18"
mkdir -p build/bench
for preset in cpu paper; do
  [[ -f build/bench/$preset.safetensors ]] || python benchmarks/make_benchmark_model.py build/bench/$preset.safetensors --preset $preset
done
python benchmarks/compare.py build/bench/cpu.safetensors build/bench/paper.safetensors --threads 1 2 \
  --markdown docs/performance.md "$@"
