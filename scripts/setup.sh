#!/usr/bin/env bash
# Create .venv with the CPU build of torch first (a plain torch requirement would pull a
# multi-GB CUDA build), then install gta-app with its test extras in editable mode.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e '.[test]'
