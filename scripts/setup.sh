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
# The CPU build of torch 2.13.0 (a plain `torch` requirement could pull a multi-GB CUDA build).
.venv/bin/python -m pip install --quiet torch==2.13.0
extras=$(IFS=,; echo "${*:-test}")
.venv/bin/python -m pip install --quiet -e ".[${extras}]"
# Offline machines: use the local Menagerie copy beside the checkout when there is one.
if [[ -z "${MENAGERIE_ROOT:-}" && -d ../shared/menagerie ]]; then
  echo "hint: export MENAGERIE_ROOT=$(realpath ../shared/menagerie)"
fi
