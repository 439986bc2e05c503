#!/usr/bin/env bash
# Builds the C++ runtime (library, cranio-cli, gtest units, fixture bundle) and optionally runs ctest.
# Usage: scripts/build_cpp.sh [--build-dir DIR] [--sanitize] [--fuzz] [--test] [--install PREFIX]
#   --sanitize   ASan + UBSan build (default dir cpp_runtime/build-asan); with clang it holds the fuzz targets too
#   --fuzz       clang libFuzzer targets (default dir cpp_runtime/build-fuzz)
#   --test       run ctest afterwards
# ONNX Runtime comes from scripts/fetch_onnxruntime.sh (run here if missing) or $ONNXRUNTIME_ROOT.
# Jobs default to 2 (shared machine); override with CRANIO_JOBS.
set -euo pipefail
cd "$(dirname "$0")/.."
build_dir="" sanitize=OFF fuzz=OFF run_tests=0 prefix=""
while (($#)); do
  case "$1" in
    --build-dir) build_dir="$2"; shift 2 ;;
    --sanitize) sanitize=ON; shift ;;
    --fuzz) fuzz=ON; shift ;;
    --test) run_tests=1; shift ;;
    --install) prefix="$2"; shift 2 ;;
    *) echo "build_cpp.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
if [ -z "$build_dir" ]; then
  build_dir=cpp_runtime/build
  [ "$sanitize" = ON ] && build_dir=cpp_runtime/build-asan
  [ "$fuzz" = ON ] && build_dir=cpp_runtime/build-fuzz
fi
# The test suite runs on every core (pytest-xdist), so two workers may ask for the same build at once:
# one builds, the other waits for it and then finds it up to date. flock is util-linux (always on Debian).
mkdir -p "$build_dir"
exec 9>"$build_dir/.build.lock"
flock 9
ort_root="${ONNXRUNTIME_ROOT:-$PWD/cpp_runtime/third_party/onnxruntime}"
if [ ! -f "$ort_root/include/onnxruntime_cxx_api.h" ]; then
  mkdir -p "$(dirname "$ort_root")"
  (flock 8; [ -f "$ort_root/include/onnxruntime_cxx_api.h" ] || bash scripts/fetch_onnxruntime.sh "$ort_root"
  ) 8>"$ort_root.lock"
fi
# The fixture bundle is written by the Python that has the project's packages (onnx, numpy).
python="${PYTHON:-$(command -v python3)}"
cmake_args=(-S cpp_runtime -B "$build_dir" -DONNXRUNTIME_ROOT="$ort_root" -DCRANIO_SANITIZE="$sanitize"
            -DPython3_EXECUTABLE="$python")
if [ "$fuzz" = ON ]; then
  cmake_args+=(-DCRANIO_BUILD_FUZZERS=ON -DCRANIO_BUILD_TESTS=OFF -DCRANIO_BUILD_CLI=OFF
               -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++ -DCMAKE_BUILD_TYPE=RelWithDebInfo)
elif [ "$sanitize" = ON ]; then
  cmake_args+=(-DCMAKE_BUILD_TYPE=RelWithDebInfo -DCRANIO_BUILD_JNI=OFF)  # no test runs the JNI shim instrumented
  # With clang the ASan/UBSan build also carries the libFuzzer targets (the library compiled once with
  # fuzzer-no-link coverage hooks, which the ASan runtime stubs out for the tests and the CLI), so the
  # test suite's fuzz smoke run needs no second instrumented build of the library.
  if command -v clang++ >/dev/null; then
    cmake_args+=(-DCRANIO_BUILD_FUZZERS=ON -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++)
  fi
fi
# Instrumented builds at -O1 with line tables only (ASan's recommended level): half the compile time of
# -O2 -g on this 2-core machine (predictor.cc: 40 -> 20 s CPU), and the reports keep file:line.
if [ "$fuzz" = ON ] || [ "$sanitize" = ON ]; then
  cmake_args+=(-DCMAKE_CXX_FLAGS_RELWITHDEBINFO="-O1 -g1 -DNDEBUG" -DCMAKE_C_FLAGS_RELWITHDEBINFO="-O1 -g1 -DNDEBUG")
fi
[ -n "$prefix" ] && cmake_args+=(-DCMAKE_INSTALL_PREFIX="$prefix")
cmake "${cmake_args[@]}" >/dev/null
cmake --build "$build_dir" -j "${CRANIO_JOBS:-2}"
if [ "$run_tests" = 1 ]; then
  (cd "$build_dir" && ctest --output-on-failure)
fi
if [ -n "$prefix" ]; then
  cmake --install "$build_dir" >/dev/null
fi
echo "built $build_dir"
