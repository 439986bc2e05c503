#!/usr/bin/env bash
# The whole test suite (README command 2, run by .ci/run inside its virtual environment).
# Prints the 25 slowest tests and the wall time: benchmarks/results/test_suite.md records a run.
# Long fuzzing runs are not part of it: scripts/fuzz_cpp.sh (libFuzzer) and the Python fuzz script.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$(date +%s)
status=0
# One worker per core (pytest-xdist), whole files per worker (module fixtures stay shared, the C++ builds are
# locked in scripts/build_cpp.sh); CRANIO_TEST_WORKERS=0 runs in this process, as plain pytest does.
python3 -m pytest -q --durations=25 -n "${CRANIO_TEST_WORKERS:-auto}" --dist loadfile --no-loadscope-reorder \
  tests "$@" || status=$?
echo "test suite: $(( $(date +%s) - start )) s wall (exit $status)"
exit $status
