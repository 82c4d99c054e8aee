#!/usr/bin/env bash
# Fresh-machine setup: a virtual environment in .venv with riskscreen and everything it needs.
# torch is installed first, pinned (constraints.txt: 2.13.0+cpu), so pip takes the local CPU build
# instead of a multi-GB CUDA one.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
"$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# constraints.txt: the exact versions of every dependency (the CI and the Docker image use the same file)
.venv/bin/python -m pip install -q -c constraints.txt "torch==2.13.0"
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev,ray]"  # ray: the optional --engine ray (tests use it)
# the numba loops, compiled once into their disk cache (about 45 s on 2 cores), so that the first
# `riskscreen serve` loads them (about 1 s) instead of compiling them before it turns ready
.venv/bin/python -m service.precompile
echo "riskscreen installed in $(pwd)/.venv"
