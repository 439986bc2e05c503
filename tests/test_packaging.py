"""The runtime wheel holds the runtime only, and works from any working directory.

Built the way a user's `pip install .` builds it (isolated build, setuptools from the registry), then
installed without dependencies into a scratch target that shadows the checkout's editable install.
"""
from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--disable-pip-version-check",
                        "--no-deps", "-w", str(out), str(REPO)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    (whl,) = out.glob("cranio-*.whl")
    return whl


def test_wheel_holds_the_runtime_only(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"cranio", next(t for t in tops if t.endswith(".dist-info"))}, sorted(tops)
    assert "cranio/models/default/manifest.json" in names           # the embedded bundle is package data
    assert not any(n.endswith((".safetensors", ".pt")) for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    requires = [l for l in meta.splitlines() if l.startswith("Requires-Dist:") and "extra ==" not in l]
    assert not any(heavy in l for l in requires for heavy in ("torch", "onnx==", "trimesh", "kornia")), requires


def test_installed_wheel_runs_from_any_directory(wheel, tmp_path):
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                        "--no-deps", "--target", str(target), str(wheel)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = dict(os.environ, PYTHONPATH=str(target))
    r = subprocess.run([sys.executable, "-c", "import cranio, sys; print(cranio.__file__)"], cwd=elsewhere,
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0 and Path(r.stdout.strip()).is_relative_to(target), (r.stdout, r.stderr)
    # the console script pip wrote, run from an unrelated folder on the embedded bundle
    r = subprocess.run([str(target / "bin" / "cranio"), "info"], cwd=elsewhere, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "SHA-256 and byte counts: ok" in r.stdout, r.stdout[:2000]
