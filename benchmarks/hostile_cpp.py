"""Cost of refusing issue #14's hostile inputs in cranio-cli (C++): wall time and peak RSS per input.

The C++ twin of benchmarks/hostile_python.py (same scenario builders, from tests/test_hostile_inputs.py,
and the same complete 7 MB PNG declaring 30000x30000 RGBA16): each input in a fresh ``cranio-cli``
process under ``/usr/bin/time`` on the test-fixture bundle; ``cranio-cli info`` gives the floor.
The binary is $CRANIO_CPP_BUILD/cranio-cli (default cpp_runtime/build; scripts/build_cpp.sh builds it).
Results: benchmarks/results/fuzz.md ("C++") and hostile_cpp.json.

    python benchmarks/hostile_cpp.py [--out benchmarks/results/hostile_cpp.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "tests"), str(REPO / "benchmarks")]

import bundle_fixtures as bf  # noqa: E402
import hostile_python as hp  # noqa: E402  (full_png, run_timed)
import test_hostile_inputs as th  # noqa: E402  (the scenario builders of the test table)

CLI = Path(os.environ.get("CRANIO_CPP_BUILD", REPO / "cpp_runtime" / "build")) / "cranio-cli"


def timed(args, cwd: Path) -> dict:
    return hp.run_timed([CLI, *args], cwd)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="cranio-hostile-cpp-"))
    bundle = bf.build_fixture_bundle(tmp / "bundle")
    rows = {"floor: info on the fixture bundle": timed(["info", "--bundle", bundle], tmp)}
    png = hp.full_png(tmp / "huge.png")
    rows[f"7 MB PNG ({png.stat().st_size / 1e6:.1f} MB) declaring 30000x30000 RGBA16, all data present"] = \
        timed(["predict", png, "-o", tmp / "o1", "--bundle", bundle, "-q"], tmp)
    for label, row in (("/dev/zero", "dev_zero"), ("FIFO with no writer", "fifo"),
                       ("binary PLY with a negative list length", "ply_negative_list"),
                       ("binary PLY with 20 M empty faces (20 MB)", "ply_empty_faces"),
                       ("zip bundle: 4 entries of 1 GiB of zeros (4 MB zip)", "zip_bomb"),
                       ("manifest nested 200,000 deep", "nested_manifest"),
                       ("model with ONNX external data", "external_data_info")):
        d = tmp / row
        d.mkdir()
        case = th.ROWS[row](d, bundle)
        rows[label] = timed(case.args, case.cwd or d)
    for r in rows.values():
        r["message"] = r["message"].replace(str(tmp), "<tmp>")
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.machine())
    info = {"machine": f"{cpu}, {os.cpu_count()} cores (shared)", "cli": subprocess.run(
        [str(CLI), "--version"], capture_output=True, text=True).stdout.strip(), "rows": rows}
    text = json.dumps(info, indent=1)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
