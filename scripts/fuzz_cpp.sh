#!/usr/bin/env bash
# Builds the libFuzzer targets (clang, ASan + UBSan) and runs each for a bounded time or number of runs.
# Usage: scripts/fuzz_cpp.sh [SECONDS_PER_TARGET] [TARGET...]   (default 20 s, all three targets)
#   CRANIO_FUZZ_RUNS=N   run each target for N executions instead (the recorded long runs use 1000000;
#                        they take minutes each, so they stay out of the CI test command)
#   CRANIO_FUZZ_BUILD    build dir (default cpp_runtime/build-fuzz); one that already holds the three targets
#                        (e.g. a clang ASan build: scripts/build_cpp.sh --sanitize) is used as it is
# Prints executions, seconds, coverage (libFuzzer's cov/ft) and corpus size per target. Exit status is
# non-zero if a target finds a crash, leak, timeout or UB; the reproducer is left in the work dir.
set -euo pipefail
cd "$(dirname "$0")/.."
secs="${1:-20}"
shift || true
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(fuzz_bundle fuzz_image_decode fuzz_mesh_read)
build="${CRANIO_FUZZ_BUILD:-cpp_runtime/build-fuzz}"
prebuilt=1
for target in fuzz_bundle fuzz_image_decode fuzz_mesh_read; do [ -x "$build/$target" ] || prebuilt=0; done
if [ "$prebuilt" = 0 ] || [ ! -f "$build/CMakeCache.txt" ] || ! grep -q "CRANIO_SANITIZE:BOOL=ON" "$build/CMakeCache.txt"; then
  bash scripts/build_cpp.sh --fuzz --build-dir "$build" >/dev/null
fi
build="$(cd "$build" && pwd)"
work="$build/fuzz-work"
rm -rf "$work/seeds"; mkdir -p "$work"
for target in "${targets[@]}"; do rm -rf "$work/corpus_$target" "$work/$target.log"; done
# the seeds need numpy + OpenCV: the project's venv when there is one
python="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || command -v python3 )}"
"$python" cpp_runtime/fuzz/make_seeds.py "$work/seeds"
export ASAN_OPTIONS="detect_leaks=1:abort_on_error=1" UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1"
limit=(-max_total_time="$secs")
[ -n "${CRANIO_FUZZ_RUNS:-}" ] && limit=(-runs="$CRANIO_FUZZ_RUNS")
status=0
for target in "${targets[@]}"; do
  seeds="$work/seeds/bundle"; [ "$target" = fuzz_image_decode ] && seeds="$work/seeds/image"
  [ "$target" = fuzz_mesh_read ] && seeds="$work/seeds/mesh"
  mkdir -p "$work/corpus_$target"
  start=$(date +%s)
  if (cd "$work" && "$build/$target" "${limit[@]}" -rss_limit_mb=2048 -max_len=65536 -timeout=10 \
        -print_final_stats=1 "corpus_$target" "$seeds" > "$target.log" 2>&1); then
    runs=$(grep -m1 -o 'stat::number_of_executed_units: *[0-9]*' "$work/$target.log" | awk '{print $2}')
    cov=$(grep -E '^#[0-9]+.*(DONE|pulse|NEW|REDUCE).*cov:' "$work/$target.log" | tail -1 | grep -o 'cov: [0-9]* ft: [0-9]*' || true)
    echo "$target: ok ($runs runs in $(( $(date +%s) - start )) s; $cov; corpus $(ls "$work/corpus_$target" | wc -l) files)"
  else
    echo "$target: FAILED (see $work/$target.log)"; tail -30 "$work/$target.log"; status=1
  fi
done
exit $status
