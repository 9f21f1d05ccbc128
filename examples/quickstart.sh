#!/usr/bin/env bash
# The README's main example. Replaced step by step as the pipeline lands.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=.venv/bin
OUT=${OUT:-out/quickstart}
echo "placeholder: the pipeline is not built yet" >&2
exit 1
