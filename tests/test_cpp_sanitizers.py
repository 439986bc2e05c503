"""The C++ runtime under AddressSanitizer + UndefinedBehaviorSanitizer, and its libFuzzer targets.

- ctest of the ASan/UBSan build (bundle tamper cases, image conversions, C ABI misuse, threads) passes
  with leak detection on (only ONNX Runtime's own one-time allocations are suppressed: tests/lsan.supp);
- the sanitised cranio-cli survives the bad-input cases (truncated/corrupt/odd images and scans, tampered
  bundle) with the right exit codes and no sanitizer report, while fitting good scans and drawing overlays;
- scripts/fuzz_cpp.sh runs the fuzz targets (bundle loader, image decoding, scan reader) for a bounded time.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from cpp_support import REPO, build, fixture_bundle, run_cpp, write_scan_fixtures

pytestmark = [pytest.mark.cpp, pytest.mark.sanitizer, pytest.mark.slow]

SANITIZER_MARKS = ("AddressSanitizer", "LeakSanitizer", "runtime error:", "UndefinedBehaviorSanitizer")


@pytest.fixture(scope="module")
def asan_build():
    return build("asan")


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO / "sdk"),
                ASAN_OPTIONS="detect_leaks=1:abort_on_error=1",
                UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1",
                LSAN_OPTIONS=f"suppressions={REPO / 'cpp_runtime' / 'tests' / 'lsan.supp'}")


def test_ctest_under_asan_ubsan(asan_build):
    r = subprocess.run(["ctest", "--output-on-failure"], cwd=asan_build, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-5000:]
    assert "100% tests passed" in r.stdout


def test_cli_bad_inputs_are_clean_under_sanitizers(asan_build, tmp_path):
    photo = cv2.imread(str(REPO / "tests" / "fixtures" / "photos" / "camera.png"), cv2.IMREAD_UNCHANGED)
    d = tmp_path / "in"
    d.mkdir()
    cv2.imwrite(str(d / "ok.png"), photo)
    png = (d / "ok.png").read_bytes()
    (d / "trunc.png").write_bytes(png[: len(png) // 3])
    bad_crc = bytearray(png)
    bad_crc[60] ^= 0xFF
    (d / "crc.png").write_bytes(bytes(bad_crc))
    ok, jpg = cv2.imencode(".jpg", photo)
    (d / "trunc.jpg").write_bytes(jpg.tobytes()[: len(jpg) // 2])
    bad_jpg = bytearray(jpg.tobytes())
    for i in range(200, len(bad_jpg) - 10, 97):
        bad_jpg[i] ^= 0x55
    (d / "noisy.jpg").write_bytes(bytes(bad_jpg))
    (d / "junk.png").write_bytes(os.urandom(500))
    (d / "empty.png").write_bytes(b"")
    cv2.imwrite(str(d / "g16.png"), (np.arange(40 * 30, dtype=np.uint16).reshape(30, 40) * 50))
    cv2.imwrite(str(d / "tall.png"), np.full((4500, 2, 3), 120, np.uint8))  # downscale leaves width 0
    cv2.imwrite(str(d / "huge.png"), np.full((2500, 3000, 3), 120, np.uint8))
    # face scans: a good one of each reader path (fitted under the sanitizers) and broken ones
    write_scan_fixtures(fixture_bundle(), d, kinds=("ply", "stl", "cloud"))
    (d / "empty.stl").write_bytes(b"")
    (d / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (d / "oob.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -9\n")
    (d / "tiny.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\n")
    ply = (d / "face_model_topology.ply").read_bytes()
    (d / "trunc.ply").write_bytes(ply[: len(ply) // 2])
    (d / "junk.ply").write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 4000000000\nproperty double x\n"
                                 b"end_header\n" + os.urandom(300))
    (d / "junkface.ply").write_bytes(ply.split(b"end_header\n")[0] + b"end_header\n" + os.urandom(len(ply) // 2))
    stl = (d / "head.stl").read_bytes()
    (d / "trunc.stl").write_bytes(stl[:-7])
    r = run_cpp(["predict", d, "-o", tmp_path / "out", "--bundle", fixture_bundle(), "--all-faces", "--parts",
                 "--overlay", "--render", "both", "--scan-units", "auto"], cwd=tmp_path, kind="asan", env=_env())
    assert r.returncode == 4, r.stderr  # some inputs unreadable
    assert not any(m in r.stderr for m in SANITIZER_MARKS), r.stderr[-4000:]
    for name in ("trunc.png", "crc.png", "trunc.jpg", "junk.png", "empty.png", "tall.png", "empty.stl", "nan.obj",
                 "oob.obj", "tiny.obj", "trunc.ply", "junk.ply", "junkface.ply", "trunc.stl"):
        assert f"{name}:" in r.stderr, name
    assert (tmp_path / "out" / "ok.json").is_file() and (tmp_path / "out" / "huge.json").is_file()
    assert (tmp_path / "out" / "ok.overlay.png").is_file()
    for name in ("ok", "head"):  # --render on a photo and on a scan (SkullInHeadFrame, RenderView)
        doc = json.loads((tmp_path / "out" / f"{name}.json").read_text())
        for face in doc["faces"]:
            assert all((tmp_path / "out" / v).is_file() for v in face["outputs"]["render"].values()), name
    for name in ("face_model_topology", "head", "cloud_m"):
        assert json.loads((tmp_path / "out" / f"{name}.json").read_text())["input_type"] == "scan", name

    tampered = tmp_path / "bundle"
    shutil.copytree(fixture_bundle(), tampered)
    (tampered / "manifest.json").write_text((tampered / "manifest.json").read_text()[:-40])
    r = run_cpp(["info", "--bundle", tampered], cwd=tmp_path, kind="asan", env=_env())
    assert r.returncode == 2 and "manifest.json" in r.stderr
    assert not any(m in r.stderr for m in SANITIZER_MARKS), r.stderr[-4000:]


def test_fuzz_targets_run_clean(asan_build):
    if shutil.which("clang++") is None:
        pytest.fail("clang++ is needed for the libFuzzer targets (scripts/install_cpp_deps.sh installs it)")
    secs = os.environ.get("CRANIO_FUZZ_SECONDS", "10")  # a smoke run; the long runs: benchmarks/results/fuzz.md
    # the ASan build already holds the targets (clang): no second instrumented build of the library
    r = subprocess.run(["bash", str(REPO / "scripts" / "fuzz_cpp.sh"), secs], cwd=REPO, capture_output=True,
                       text=True, timeout=1800, env=dict(os.environ, CRANIO_FUZZ_BUILD=str(asan_build)))
    assert r.returncode == 0, r.stdout[-5000:] + r.stderr[-3000:]
    assert "fuzz_bundle: ok" in r.stdout and "fuzz_image_decode: ok" in r.stdout and "fuzz_mesh_read: ok" in r.stdout
