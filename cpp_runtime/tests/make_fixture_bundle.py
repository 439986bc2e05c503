"""Builds the C++ tests' fixture bundle with the repo's tests/bundle_fixtures.py (tiny real ONNX graphs
with the contract's I/O), plus two zipped copies: OUT_DIR.zip (files at the top level, deflated) and
OUT_DIR.nested.zip (inside one top-level folder, stored). Usage: make_fixture_bundle.py OUT_DIR"""
import sys
import zipfile
from pathlib import Path

repo = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(repo / "tests"))
from bundle_fixtures import build_fixture_bundle  # noqa: E402

out = Path(sys.argv[1])
build_fixture_bundle(out)
with zipfile.ZipFile(out.with_suffix(".zip"), "w", zipfile.ZIP_DEFLATED) as z:
    for p in sorted(out.iterdir()):
        z.write(p, p.name)
with zipfile.ZipFile(out.with_suffix(".nested.zip"), "w", zipfile.ZIP_STORED) as z:
    for p in sorted(out.iterdir()):
        z.write(p, f"bundle/{p.name}")
