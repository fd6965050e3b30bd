#!/usr/bin/env bash
# Creates .venv (if missing) and installs pamp with the extras named as arguments (default: test);
# CPU torch pinned. Idempotent: a second run only checks that everything is installed.
#   bash scripts/setup.sh                # pamp + test extras
#   bash scripts/setup.sh test genesis   # + the Genesis sim-to-sim engine (~2.5 min, ~2.7 GB)
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch 2.13.0 first, so that the project's `torch>=2.6` is already met. The development and CI machines'
# pip finds the CPU build in a local wheel store; where pip reaches PyPI instead, a plain install on
# Linux pulls the multi-GB CUDA build: set TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu.
.venv/bin/python -m pip install --quiet torch==2.13.0 ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
extras=$(IFS=,; echo "${*:-test}")
.venv/bin/python -m pip install --quiet -e ".[${extras}]"
# Offline machines: use the local Menagerie copy beside the checkout when there is one.
if [[ -z "${MENAGERIE_ROOT:-}" && -d ../shared/menagerie ]]; then
  echo "hint: export MENAGERIE_ROOT=$(realpath ../shared/menagerie)"
fi
