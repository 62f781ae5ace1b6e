#!/usr/bin/env bash
# Pretraining steps/s on a GPU against the CPU of the same machine, same preset, one run:
#   1 process on CPU (the baseline), 1 process with the learner and acting on CUDA, the same in bf16.
# Prepared for a lent device machine (none was lent when this was written, so it has not run yet).
# Needs a CUDA build of torch in .venv (the CPU build on this disk has no CUDA): it stops with one
# line when torch sees no GPU. Takes about 4 minutes; prints the card's name and one JSON object.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
JEMALLOC=/usr/lib/x86_64-linux-gnu/libjemalloc.so.2
if [ -e "$JEMALLOC" ]; then export LD_PRELOAD=$JEMALLOC MALLOC_CONF=dirty_decay_ms:-1,muzzy_decay_ms:-1; fi

"$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else f"no CUDA device visible to torch {torch.__version__}; install a CUDA build in .venv")'
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" -c 'import torch; print("torch", torch.__version__, "on", torch.cuda.get_device_name(0))'
out=${OUT:-outputs}/gpu_check.json
mkdir -p "$(dirname "$out")"
"$PY" benchmarks/ddppo_throughput.py --preset "${PRESET:-demo}" --total-steps "${STEPS:-8192}" --configs 1:cpu,1:cuda,1:cuda:bf16 | tee "$out"
