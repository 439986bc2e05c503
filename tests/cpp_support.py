"""Shared by tests/test_cpp_*.py: build the C++ runtime once per test session and run both CLIs.

The build goes through scripts/build_cpp.sh (which fetches ONNX Runtime 1.29.0 if needed) into
``$CRANIO_CPP_BUILD`` (default cpp_runtime/build); CMake rebuilds incrementally, so a warm tree costs
seconds. Needs cmake, a C++17 compiler, nlohmann-json, libpng/libjpeg and gtest (scripts/install_cpp_deps.sh).
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

REPO = Path(__file__).resolve().parents[1]


def _env() -> Dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "sdk"), str(REPO / "tests")] +
                                        ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


@functools.lru_cache(maxsize=None)
def build(kind: str = "release") -> Path:
    """Build (incrementally) and return the build directory. kind: release | asan."""
    if kind == "release":
        d = Path(os.environ.get("CRANIO_CPP_BUILD", REPO / "cpp_runtime" / "build"))
        args = ["--build-dir", str(d)]
    else:
        d = Path(os.environ.get("CRANIO_CPP_ASAN_BUILD", REPO / "cpp_runtime" / "build-asan"))
        args = ["--sanitize", "--build-dir", str(d)]
    env = dict(_env(), PYTHON=sys.executable)  # the fixture bundle is built by this interpreter (onnx)
    r = subprocess.run(["bash", str(REPO / "scripts" / "build_cpp.sh"), *args], cwd=REPO, env=env,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"scripts/build_cpp.sh {' '.join(args)} failed ({r.returncode}):\n"
                           f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return d


def cli(kind: str = "release") -> Path:
    return build(kind) / "cranio-cli"


def fixture_bundle() -> Path:
    return build() / "fixture_bundle"


def default_bundle() -> Optional[Path]:
    """The real bundle for parity runs: $CRANIO_TEST_BUNDLE if set, else the embedded default bundle."""
    p = Path(os.environ.get("CRANIO_TEST_BUNDLE", REPO / "sdk" / "cranio" / "models" / "default"))
    return p if (p / "manifest.json").is_file() else None


def run_cpp(args: Sequence[str], cwd: Path, kind: str = "release", env: Optional[Dict[str, str]] = None
            ) -> subprocess.CompletedProcess:
    return subprocess.run([str(cli(kind)), *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          env=env or _env(), timeout=600)


def run_py(args: Sequence[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cranio.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=_env(), timeout=600)


def files_under(d: Path) -> List[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())
