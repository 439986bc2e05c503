#!/usr/bin/env bash
# Builds the libFuzzer targets (clang, ASan + UBSan) and runs each for a bounded time.
# Usage: scripts/fuzz_cpp.sh [SECONDS_PER_TARGET]   (default 20; CRANIO_FUZZ_BUILD overrides the build dir)
# Exit status is non-zero if a target finds a crash, leak or UB; the reproducer is left in the work dir.
set -euo pipefail
cd "$(dirname "$0")/.."
secs="${1:-20}"
build="${CRANIO_FUZZ_BUILD:-cpp_runtime/build-fuzz}"
bash scripts/build_cpp.sh --fuzz --build-dir "$build" >/dev/null
build="$(cd "$build" && pwd)"
work="$build/fuzz-work"
rm -rf "$work"; mkdir -p "$work"
python3 cpp_runtime/fuzz/make_seeds.py "$work/seeds"
export ASAN_OPTIONS="detect_leaks=1:abort_on_error=1" UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1"
status=0
for target in fuzz_bundle fuzz_image_decode fuzz_mesh_read; do
  seeds="$work/seeds/bundle"; [ "$target" = fuzz_image_decode ] && seeds="$work/seeds/image"
  [ "$target" = fuzz_mesh_read ] && seeds="$work/seeds/mesh"
  mkdir -p "$work/corpus_$target"
  if (cd "$work" && "$build/$target" -max_total_time="$secs" -rss_limit_mb=2048 -max_len=65536 -timeout=10 \
        -print_final_stats=1 "corpus_$target" "$seeds" > "$target.log" 2>&1); then
    echo "$target: ok ($(grep -m1 -o 'stat::number_of_executed_units: *[0-9]*' "$work/$target.log" | awk '{print $2}') runs in ${secs}s)"
  else
    echo "$target: FAILED (see $work/$target.log)"; tail -30 "$work/$target.log"; status=1
  fi
done
exit $status
