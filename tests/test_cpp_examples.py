"""Embedding examples (examples/c, examples/cpp) are built and run, and print the same skull
coefficients, bit for bit, as the Python runtime on the same PNG and bundle.

C and C++ build against an install of the runtime (cmake --install) through pkg-config and
find_package(cranio). Java is a binding over the C ABI, tested in tests/test_java_binding.py.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpp_support import REPO, build, default_bundle, fixture_bundle

sys.path.insert(0, str(REPO / "sdk"))
import cranio  # noqa: E402

pytestmark = [pytest.mark.cpp, pytest.mark.slow]

PHOTO = REPO / "tests" / "fixtures" / "photos" / "astronaut.png"


@pytest.fixture(scope="module")
def prefix(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("prefix")
    r = subprocess.run(["cmake", "--install", str(build()), "--prefix", str(p)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (p / "lib" / "cmake" / "cranio" / "cranioConfig.cmake").is_file()
    assert (p / "lib" / "pkgconfig" / "cranio.pc").is_file()
    return p


def _bundles():
    return [pytest.param("fixture", id="fixture-bundle"),
            pytest.param("default", id="default-bundle",
                         marks=pytest.mark.skipif(default_bundle() is None, reason="default bundle not built yet"))]


def _bundle(name):
    return fixture_bundle() if name == "fixture" else default_bundle()


def _python_coeffs(bundle: Path) -> np.ndarray:
    faces = cranio.Predictor.from_bundle(bundle).predict(str(PHOTO))
    assert faces, "the Python runtime should find the face"
    return np.asarray(faces[0].skull_coeffs, np.float32)


def _printed_coeffs(stdout: str) -> np.ndarray:
    doc = json.loads(stdout.strip().splitlines()[-1])
    return np.asarray(doc["faces"][0]["skull_coeffs"], np.float64).astype(np.float32)


@pytest.fixture(scope="module")
def c_example(prefix, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("c_example")
    env = dict(os.environ, PKG_CONFIG_PATH=str(prefix / "lib" / "pkgconfig"))
    r = subprocess.run(["make", "-f", str(REPO / "examples" / "c" / "Makefile")], cwd=d, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return d / "cranio_c_example"


@pytest.fixture(scope="module")
def cpp_example(prefix, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cpp_example")
    for args in (["cmake", "-S", str(REPO / "examples" / "cpp"), "-B", str(d), f"-DCMAKE_PREFIX_PATH={prefix}"],
                 ["cmake", "--build", str(d)]):
        r = subprocess.run(args, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
    return d / "cranio_cpp_example"


@pytest.mark.parametrize("bundle", _bundles())
@pytest.mark.parametrize("which", ["c", "cpp"])
def test_native_examples_match_python(which, bundle, c_example, cpp_example, tmp_path):
    exe = c_example if which == "c" else cpp_example
    b = _bundle(bundle)
    r = subprocess.run([str(exe), str(b), str(PHOTO), str(tmp_path / "skull.obj")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(_printed_coeffs(r.stdout), _python_coeffs(b))
    py_mesh = cranio.Predictor.from_bundle(b).predict(str(PHOTO))[0].skull.to_bytes("obj")
    assert (tmp_path / "skull.obj").read_bytes() == py_mesh


def test_native_examples_report_errors(c_example, cpp_example, tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"nope")
    for exe in (c_example, cpp_example):
        r = subprocess.run([str(exe), str(fixture_bundle()), str(junk)], capture_output=True, text=True)
        assert r.returncode == 4 and r.stderr
        r = subprocess.run([str(exe), str(tmp_path / "no_bundle"), str(PHOTO)], capture_output=True, text=True)
        assert r.returncode == 2 and "bundle not found" in r.stderr
