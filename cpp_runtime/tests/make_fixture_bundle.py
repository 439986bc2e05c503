"""Builds the C++ tests' fixture bundle with the repo's tests/bundle_fixtures.py (tiny real ONNX graphs
with the contract's I/O). Usage: make_fixture_bundle.py OUT_DIR"""
import sys
from pathlib import Path

repo = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(repo / "tests"))
from bundle_fixtures import build_fixture_bundle  # noqa: E402

build_fixture_bundle(Path(sys.argv[1]))
