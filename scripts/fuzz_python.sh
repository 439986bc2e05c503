#!/usr/bin/env bash
# Fuzzes the Python runtime's readers with atheris (tests/fuzz/fuzz_python.py): read_mesh, load_image,
# Bundle.load, each for a bounded time. Not part of the CI test command (the seeds and random mutations
# run in tests/test_hostile_inputs.py). Needs the `fuzz` extra: pip install -e ".[fuzz,dev]".
# Usage: scripts/fuzz_python.sh [SECONDS_PER_TARGET] [TARGET...]   (default 60 s; mesh image bundle)
# CRANIO_FUZZ_PY_WORK sets the work dir (default /tmp/cranio-fuzz-py; corpora are kept between runs).
# Exit status is non-zero if a target finds an input that raises anything but its documented error;
# the reproducer is left in the work dir as crash-*/timeout-*.
set -euo pipefail
cd "$(dirname "$0")/.."
repo="$(pwd)"
secs="${1:-60}"; shift || true
targets=("$@"); [ $# -eq 0 ] && targets=(mesh image bundle)
py="${PYTHON:-$repo/.venv/bin/python}"; [ -x "$py" ] || py="$(command -v python3)"
work="${CRANIO_FUZZ_PY_WORK:-/tmp/cranio-fuzz-py}"
mkdir -p "$work"
status=0
for t in "${targets[@]}"; do
  mkdir -p "$work/corpus_$t"
  if (cd "$work" && "$py" "$repo/tests/fuzz/fuzz_python.py" "$t" -max_total_time="$secs" -rss_limit_mb=2048 \
        -max_len=65536 -timeout=20 -print_final_stats=1 "corpus_$t" > "$t.log" 2>&1); then
    runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$work/$t.log" | awk '{print $2}' | tail -1)
    cov=$(grep -o 'cov: [0-9]* ft: [0-9]*' "$work/$t.log" | tail -1)
    echo "$t: ok ($runs runs in ${secs}s; $cov; corpus $(ls "$work/corpus_$t" | wc -l) inputs)"
  else
    echo "$t: FAILED (see $work/$t.log)"; tail -30 "$work/$t.log"; status=1
  fi
done
exit $status
