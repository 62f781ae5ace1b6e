#!/usr/bin/env bash
# Idempotent set-up of a fresh machine for `make test` / `make demo`:
# system packages, then .venv with the CPU torch build, then the package with dev extras.
# Every step checks first, so a second run takes seconds.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=.venv
PY="$VENV/bin/python"

bash scripts/system-deps.sh

if [ ! -x "$PY" ]; then
  python3 -m venv "$VENV"
fi

# The CPU build of torch lies on this disk as 2.13.0; installing it before the package keeps
# pip from resolving the package's torch range to a multi-GB CUDA build.
if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  "$PY" -m pip install --quiet --upgrade pip
  "$PY" -m pip install --quiet "torch==2.13.0"
fi

"$PY" -m pip install --quiet -e ".[dev,ray]"
