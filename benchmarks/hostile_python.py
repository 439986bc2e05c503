"""Cost of refusing issue #14's hostile inputs in the Python CLI: wall time and peak RSS per input.

Each scenario runs ``python -m cranio`` in a fresh process under ``/usr/bin/time`` on the test-fixture
bundle; a plain ``cranio info`` gives the floor (interpreter, imports, bundle load). The 7 MB PNG is the
issue's: 30000x30000 RGBA16 with all its (zero) pixel data, built in well under a second from one
full-flushed deflate block per row repeated. Results: benchmarks/results/fuzz.md ("Python") and hostile_python.json.

    python benchmarks/hostile_python.py [--out benchmarks/results/hostile_python.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "tests")]

import bundle_fixtures as bf  # noqa: E402
import test_hostile_inputs as th  # noqa: E402  (the scenario builders of the test table)


def full_png(path: Path, w: int = 30000, h: int = 30000) -> Path:
    """A complete, valid RGBA16 PNG of zeros: every row 'filter 0 + zeros', deflated once and repeated."""
    row = bytes(1 + w * 8)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = c.compress(row) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(row) + c.flush(zlib.Z_FULL_FLUSH)
    n = len(row) * h
    adler = ((n % 65521) << 16) | 1  # adler32 of n zero bytes: a = 1, b = n mod 65521
    idat = b"\x78\xda" + first + block * (h - 1) + c.flush() + struct.pack(">I", adler)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + th._png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 6, 0, 0, 0))
                     + th._png_chunk(b"IDAT", idat) + th._png_chunk(b"IEND", b""))
    return path


def timed(args, cwd: Path) -> dict:
    return run_timed([sys.executable, "-m", "cranio", *map(str, args)], cwd, th._env())


def run_timed(cmd: list, cwd: Path, env: dict | None = None) -> dict:
    """Exit code, wall time, peak RSS and the last message line of one CLI run (GNU time)."""
    r = subprocess.run(["/usr/bin/time", "-f", "%e %M", *map(str, cmd)], cwd=cwd, env=env, capture_output=True,
                       text=True, timeout=600)
    wall, rss_kb = r.stderr.strip().splitlines()[-1].split()
    msg = [ln for ln in r.stderr.splitlines()[:-1] if ln.strip() and not ln.startswith("Command exited")]
    return {"exit": r.returncode, "wall_s": float(wall), "peak_rss_mb": round(int(rss_kb) / 1024, 1),
            "message": msg[-1] if msg else ""}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="cranio-hostile-"))
    bundle = bf.build_fixture_bundle(tmp / "bundle")
    rows = {}
    rows["floor: info on the fixture bundle"] = timed(["info", "--bundle", bundle], tmp)
    png = full_png(tmp / "huge.png")
    rows[f"7 MB PNG ({png.stat().st_size / 1e6:.1f} MB) declaring 30000x30000 RGBA16, all data present"] = \
        timed(["predict", png, "-o", tmp / "o1", "--bundle", bundle, "-q"], tmp)
    for label, row in (("/dev/zero", "dev_zero"), ("FIFO with no writer", "fifo"),
                       ("ASCII PLY with a negative list length", "ply_negative_list_ascii"),
                       ("binary PLY with 20 M empty faces (20 MB)", "ply_empty_faces"),
                       ("zip bundle: 4 entries of 1 GiB of zeros (4 MB zip)", "zip_bomb"),
                       ("manifest nested 200,000 deep", "nested_manifest")):
        d = tmp / row
        d.mkdir()
        case = th.ROWS[row](d, bundle)
        rows[label] = timed(case.args, d)
    for r in rows.values():
        r["message"] = r["message"].replace(str(tmp), "<tmp>")
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), platform.machine()) if Path("/proc/cpuinfo").exists() else platform.machine()
    info = {"machine": f"{cpu}, {os.cpu_count()} cores (shared), Python {platform.python_version()}", "rows": rows}
    text = json.dumps(info, indent=1)
    print(text)
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
