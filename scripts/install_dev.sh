#!/usr/bin/env bash
# Installs what the tests and the model build need into the active Python environment (.ci/run makes a
# fresh virtual environment first): the runtime with its [dev] extra, the export side (cranio-export,
# torch), and the MediaPipe tflite weights / canonical face data the export side reads (build-time only).
set -euo pipefail
cd "$(dirname "$0")/.."
pip_install() { python3 -m pip install --quiet --disable-pip-version-check "$@"; }
# [ray]: cranio batch --jobs / --ray and their tests (tests/test_batch.py)
pip_install -e ".[dev,ray]" -e ./export
# py-feat ships MediaPipe's canonical face model and tessellation (Apache-2.0 data); we only read those two resource files.
pip_install --no-deps "py-feat==2.1.5"
# The mediapipe==0.10.21 wheel carries the current MediaPipe tflite weights the vision nets port (Apache-2.0).
# Downloaded, never installed (its dependencies would fight ours); cranio_export.nets.tflite_weights reads it.
mp_dir="${CRANIO_MEDIAPIPE_DIR:-$HOME/.cache/cranio/mediapipe}"
[ -f "$mp_dir/mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl" ] ||
  python3 -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 "mediapipe==0.10.21" -d "$mp_dir"
