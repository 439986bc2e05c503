#!/usr/bin/env bash
# Debian packages the C++ runtime, its tests, sanitiser/fuzz builds and the Java binding (JDK for jni.h, Maven) need,
# plus npm for scripts/fetch_onnxruntime.sh.
# The library itself only needs a C++17 compiler, CMake, nlohmann-json, zlib and the header-only Eigen 3 and
# nanoflann (scan fit); OpenCV core + imgproc + imgcodecs are for cranio-cli, its tools and the JNI shim
# (image decoding as the Python runtime's cv2, --overlay), libpng for examples/cpp.
set -euo pipefail
pkgs=(cmake g++ make pkg-config nlohmann-json3-dev libcli11-dev zlib1g-dev libssl-dev libgtest-dev libpng-dev
      libopencv-imgcodecs-dev libopencv-imgproc-dev libopencv-core-dev libeigen3-dev libnanoflann-dev clang libclang-rt-dev maven)
missing=()
command -v javac >/dev/null || missing+=(default-jdk-headless)
command -v npm >/dev/null || missing+=(npm)   # fetch_onnxruntime.sh takes the ORT headers from an npm package
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi
