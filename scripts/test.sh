#!/usr/bin/env bash
# The whole test suite (README command 2).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pytest -q tests "$@"
