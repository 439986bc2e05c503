"""Issue #14: hostile inputs, folders and bundles, one table for both CLIs (``python -m cranio`` and
``cranio-cli``).

Each row builds one scenario in a temporary folder and runs the CLI as a subprocess (with a timeout, so
a regression that hangs fails instead of blocking the suite). Every row checks:

- the exit code (the contract below), and that the process was not killed by a signal;
- that stderr names the problem (a regular expression per row) and holds no Python traceback;
- that no user file changed or vanished (SHA-256 of each protected file before and after);
- a row-specific check of what was written.

Exit codes (README, both CLIs): 0 every input gave a face; 3 some input had no face; 4 some input could
not be read; 5 an output could not be written (output folder cannot be created or written, disk full),
which takes precedence over 4 and 3; 2 usage or configuration error (bad arguments, invalid or tampered
bundle, an output that would overwrite an input).

Shared limits (C++ is the reference): input files are read only if they are regular files (a FIFO,
/dev/zero or a socket is refused before any read), at most 1 GiB; images at most 2^28 pixels, checked on
the header before decoding; bundle files at most 1 GiB each and 1 GiB in all; JSON nesting at most 64
levels; a bundle model that references ONNX external data is refused with an error naming the model;
--threads at most 256; a PLY list length must not be negative or run past the data, and a PLY face
needs at least 3 vertex indices (so 20 M empty faces are refused at once).

Output names (both CLIs, reserved for the whole batch before anything is written): an input's base name
is its stem; its full file name when stems collide (case-insensitively) or when its stem is another
input's stem + ".face<digits>" (x.face0.png beside x.png, whose faces are x.face<i>.skull.<ext>); then
"-2", "-3", ... until the name is neither used nor a used name + ".face<digits>" nor the prefix of one.
A file in an input folder named like an output (x.skull.obj) is skipped as cranio's own output only if
its header says "cranio skull mesh"; otherwise it is an input like any other.

The ``cpp`` rows skip when ``cranio-cli`` is not built ($CRANIO_CPP_BUILD, default cpp_runtime/build;
``bash scripts/build_cpp.sh`` builds it).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import cv2
import numpy as np
import pytest

import bundle_fixtures as bf

REPO = Path(__file__).resolve().parents[1]
CPP_CLI = Path(os.environ.get("CRANIO_CPP_BUILD", REPO / "cpp_runtime" / "build")) / "cranio-cli"
TIMEOUT = 60  # seconds per CLI run: every row finishes in a few seconds when the limits hold
IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def _env() -> Dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "sdk")] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def _command(cli: str) -> List[str]:
    if cli == "python":
        return [sys.executable, "-m", "cranio"]
    if not CPP_CLI.is_file():
        pytest.skip(f"cranio-cli not built ({CPP_CLI}); bash scripts/build_cpp.sh builds it")
    return [str(CPP_CLI)]


@dataclasses.dataclass
class Case:
    args: Sequence[str]
    rc: int
    message: Optional[str] = None       # regular expression stderr must match (case-insensitive)
    protect: Sequence[Path] = ()        # user files that must survive byte for byte
    check: Optional[Callable[["Run"], None]] = None
    cwd: Optional[Path] = None
    close_stdout: bool = False          # the reader goes away at once (``cranio info | head -0``)


@dataclasses.dataclass
class Run:
    rc: int
    out: str
    err: str
    tmp: Path


# -- fixtures ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    return bf.build_fixture_bundle(tmp_path_factory.mktemp("hostile") / "bundle")


def _png(path: Path, img: Optional[np.ndarray] = None) -> Path:
    ok, buf = cv2.imencode(".png", np.ascontiguousarray((bf.face_image() if img is None else img)[:, :, ::-1]))
    assert ok
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.tobytes())
    return path


def _copy_bundle(bundle: Path, dst: Path) -> Path:
    shutil.copytree(bundle, dst)
    return dst


def _jsons(d: Path) -> List[dict]:
    return [json.loads(p.read_bytes().decode("utf-8")) for p in sorted(d.glob("*.json"))]


def _no_partials(d: Path) -> None:
    left = [p.name for p in d.iterdir() if "partial" in p.name or p.name.startswith(".cranio")]
    assert not left, f"temporary files left behind: {left}"


def _skulls_consistent(out: Path, n_json: int, n_skulls: int) -> None:
    docs = _jsons(out)
    assert len(docs) == n_json, [p.name for p in out.iterdir()]
    assert len({d["input"] for d in docs}) == n_json
    skulls = [f["outputs"]["skull"] for d in docs for f in d["faces"]]
    assert len(skulls) == n_skulls and len(set(skulls)) == n_skulls, f"a skull name is shared: {skulls}"
    for s in skulls:
        assert (out / s).is_file() and not (out / s).is_symlink(), s


# -- scenario builders ---------------------------------------------------------------------------

def row_symlink_at_partial(tmp: Path, bundle: Path) -> Case:
    """1. Links planted at the temporary and final output names must not be followed."""
    photo = _png(tmp / "in" / "photo.png")
    victim = tmp / "victim.txt"
    victim.write_bytes(b"precious\n")
    out = tmp / "out"
    out.mkdir()
    for name in ("photo.json.partial", "photo.skull.obj.partial", "photo.json.tmp"):
        os.symlink(photo, out / name)
    os.symlink(victim, out / "photo.skull.obj")  # at the final name: replaced, never written through

    def check(r: Run) -> None:
        for name in ("photo.json", "photo.skull.obj"):
            assert (out / name).is_file() and not (out / name).is_symlink(), name
        assert json.loads((out / "photo.json").read_text())["faces"][0]["outputs"]["skull"] == "photo.skull.obj"
    return Case(["predict", photo, "-o", out, "--bundle", bundle, "-q"], 0, None, [photo, victim], check)


def row_colliding_face_names(tmp: Path, bundle: Path) -> Case:
    """2. x.png with 3 faces writes x.face<i>.skull.obj; the input x.face0.png must not take one of them."""
    d = tmp / "in"
    a, b = _png(d / "x.png"), _png(d / "x.face0.png")
    out = tmp / "out"
    return Case(["predict", d, "-o", out, "--bundle", bundle, "--all-faces", "-q"], 0, None, [a, b],
                lambda r: _skulls_consistent(out, 2, 6))


def row_input_inside_outdir(tmp: Path, bundle: Path) -> Case:
    """2. A user's file in the input folder that is named like an output is an input, never overwritten."""
    d = tmp / "d"
    photo = _png(d / "a.png")
    mine = d / "a.skull.obj"
    mine.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")  # the user's scan, not a cranio output
    return Case(["predict", d, "-o", d, "--bundle", bundle, "-q"], 2, r"overwrite an input", [photo, mine])


def row_rerun_replaces_own_outputs(tmp: Path, bundle: Path) -> Case:
    """2. (counterpart) Re-running into the input folder replaces cranio's own outputs, not feeding them back."""
    d = tmp / "d"
    photo = _png(d / "a.png")
    subprocess.run([sys.executable, "-m", "cranio", "predict", str(photo), "-o", str(d), "--bundle", str(bundle),
                    "-q", "--overlay"], env=_env(), check=True, timeout=TIMEOUT, capture_output=True)
    assert (d / "a.skull.obj").is_file()

    def check(r: Run) -> None:
        assert [json.loads(x)["input"] for x in r.out.splitlines()] == [str(photo)]
    return Case(["predict", d, "-o", d, "--bundle", bundle, "-q", "--json"], 0, None, [photo], check)


def row_dev_zero(tmp: Path, bundle: Path) -> Case:
    """3. /dev/zero is not read until memory runs out."""
    return Case(["predict", "/dev/zero", "-o", tmp / "out", "--bundle", bundle, "-q"], 4, r"not a regular file")


def row_fifo(tmp: Path, bundle: Path) -> Case:
    """3. A FIFO (no writer) does not hang the run; the other input is still processed."""
    d = tmp / "in"
    photo = _png(d / "a.png")
    os.mkfifo(d / "pipe.png")
    out = tmp / "out"
    return Case(["predict", photo, d / "pipe.png", "-o", out, "--bundle", bundle, "-q"], 4,
                r"pipe\.png.*not a regular file", [photo], lambda r: _skulls_consistent(out, 1, 1))


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def row_huge_declared_png(tmp: Path, bundle: Path) -> Case:
    """4. A PNG declaring 30000x30000 RGBA16 is refused from its header, before any pixel is decoded."""
    rows = zlib.compress(bytes(1 + 30000 * 8) * 64, 9)  # the first 64 rows of zeros; the rest is missing
    png = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 30000, 30000, 16, 6, 0, 0, 0))
           + _png_chunk(b"IDAT", rows) + _png_chunk(b"IEND", b""))
    p = tmp / "huge.png"
    p.write_bytes(png)
    return Case(["predict", p, "-o", tmp / "out", "--bundle", bundle, "-q"], 4, r"30000x30000.*pixels", [p])


def _ply_header(n_vertices: int, n_faces: int, count_type: str) -> bytes:
    return ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {n_vertices}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {n_faces}\nproperty list {count_type} int vertex_indices\nend_header\n").encode("ascii")


def row_ply_negative_list_ascii(tmp: Path, bundle: Path) -> Case:
    """5. A negative list length in an ASCII PLY (the 184-byte file of the issue) does not loop forever."""
    p = tmp / "neg.ply"
    p.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
                  b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n-1 0 1 2\n")
    return Case(["predict", p, "-o", tmp / "out", "--bundle", bundle, "-q"], 4, r"neg\.ply.*(negative|list length)", [p])


def row_ply_negative_list(tmp: Path, bundle: Path) -> Case:
    """5. A negative list length in a binary PLY is malformed, not an endless read."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4").tobytes()
    p = tmp / "neg.ply"
    p.write_bytes(_ply_header(3, 2, "char") + v + struct.pack("<b3i", 3, 0, 1, 2) + struct.pack("<b", -1)
                  + struct.pack("<3i", 0, 1, 2))
    return Case(["predict", p, "-o", tmp / "out", "--bundle", bundle, "-q"], 4, r"neg\.ply.*(negative|list length)", [p])


def row_ply_empty_faces(tmp: Path, bundle: Path) -> Case:
    """5. 20 M empty faces (20 MB) are read in bounded time and reported (a face needs 3 vertices)."""
    v = np.random.default_rng(0).normal(0, 50, (12, 3)).astype("<f4").tobytes()
    p = tmp / "empty_faces.ply"
    p.write_bytes(_ply_header(12, 20_000_000, "uchar") + v + bytes(20_000_000))
    return Case(["predict", p, "-o", tmp / "out", "--bundle", bundle, "-q"], 4,
                r"empty_faces\.ply.*(fewer than 3|at least 3)", [p])


def _zip_bundle(bundle: Path, dst: Path, bombs: int) -> Path:
    """The bundle as a zip (raw deflate, written by hand), plus ``bombs`` real 1 GiB entries of zeros (1 MB
    compressed each) listed in the manifest: 4 GiB of output from a few MB, each entry within the 1 GiB
    per-file limit. Built from one full-flushed deflate block repeated, so it takes well under a second."""
    entries: Dict[str, tuple] = {}
    m = json.loads((bundle / "manifest.json").read_text())
    for f in sorted(p.name for p in bundle.iterdir()):
        if f == "manifest.json":
            continue
        data = (bundle / f).read_bytes()
        c = zlib.compressobj(6, zlib.DEFLATED, -15)
        entries[f] = (c.compress(data) + c.flush(), zlib.crc32(data), len(data))
    if bombs:
        mib = bytes(1 << 20)
        c = zlib.compressobj(9, zlib.DEFLATED, -15)
        first = c.compress(mib) + c.flush(zlib.Z_FULL_FLUSH)
        block = c.compress(mib) + c.flush(zlib.Z_FULL_FLUSH)  # stateless after a full flush: repeatable
        stream = first + block * 1023 + c.flush()
        crc = 0
        for _ in range(1024):
            crc = zlib.crc32(mib, crc)
        for i in range(bombs):
            name = f"pad{i}.bin"
            entries[name] = (stream, crc, 1 << 30)
            m["files"].append({"path": name, "sha256": "0" * 64, "bytes": 1 << 30})
    man = json.dumps(m).encode()
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    entries = {"manifest.json": (c.compress(man) + c.flush(), zlib.crc32(man), len(man)), **entries}
    local, central = [], []
    off = 0
    for name, (comp, crc, size) in entries.items():
        n = name.encode()
        hdr = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(comp), size, len(n), 0) + n
        local += [hdr, comp]
        central.append(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(comp), size,
                                   len(n), 0, 0, 0, 0, 0, off) + n)
        off += len(hdr) + len(comp)
    cd = b"".join(central)
    eocd = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(entries), len(entries), len(cd), off, 0)
    dst.write_bytes(b"".join(local) + cd + eocd)
    return dst


def row_zip_bomb(tmp: Path, bundle: Path) -> Case:
    """6. A zip bundle whose entries add up to more than the total limit is refused before inflating."""
    z = _zip_bundle(bundle, tmp / "bomb.zip", bombs=4)
    return Case(["info", "--bundle", z], 2, r"total", [z])


def row_zip_bundle_ok(tmp: Path, bundle: Path) -> Case:
    """6. (counterpart) the same hand-written zip without the bomb entries loads."""
    z = _zip_bundle(bundle, tmp / "ok.zip", bombs=0)
    return Case(["info", "--bundle", z], 0, None, [z])


def row_zip_bad_utf8_name(tmp: Path, bundle: Path) -> Case:
    """6. A zip entry flagged UTF-8 whose name is not UTF-8 is a bundle error, not a UnicodeDecodeError."""
    import io
    import zipfile
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("manifest.json", "{}")
    b = bytearray(buf.getvalue())
    i = b.find(b"PK\x01\x02")
    b[i + 9] |= 0x08  # general purpose flag bit 11: the name is UTF-8
    b[b.find(b"manifest.json", i)] = 0xFF
    z = tmp / "bad.zip"
    z.write_bytes(bytes(b))
    return Case(["info", "--bundle", z], 2, r"bad\.zip", [z])


def row_nested_manifest(tmp: Path, bundle: Path) -> Case:
    """7. A manifest nested 200,000 deep is refused with a message, not a stack overflow/RecursionError."""
    b = _copy_bundle(bundle, tmp / "b")
    (b / "manifest.json").write_text('{"schema": "cranio.bundle", "x": ' + "[" * 200_000 + "]" * 200_000 + "}")
    return Case(["info", "--bundle", b], 2, r"nest|deep")


def row_huge_shape(tmp: Path, bundle: Path) -> Case:
    """7. An array shape of [2^70] is a bundle error, not an OverflowError."""
    b = _copy_bundle(bundle, tmp / "b")
    bf.rewrite_manifest(b, lambda m: m["arrays"]["skull_parts"].__setitem__("shape", [2 ** 70]))
    return Case(["info", "--bundle", b], 2, r"skull_parts.*shape")


def _unwritable_dir(tmp: Path) -> Path:
    """A folder nobody can create files in: chmod 555, or /sys (read-only even for root) when root."""
    if IS_ROOT:
        return Path("/sys/fs")
    d = tmp / "ro"
    d.mkdir()
    d.chmod(0o555)
    return d


def row_readonly_parent(tmp: Path, bundle: Path) -> Case:
    """7. -o under a read-only parent: an output error naming the folder, exit 5."""
    photo = _png(tmp / "in" / "a.png")
    out = _unwritable_dir(tmp) / "cranio_out"
    return Case(["predict", photo, "-o", out, "--bundle", bundle, "-q"], 5, re.escape(str(out)), [photo])


def row_readonly_outdir(tmp: Path, bundle: Path) -> Case:
    """9. An output folder that cannot be written is an output problem (exit 5), not an unreadable input."""
    photo = _png(tmp / "in" / "a.png")
    out = _unwritable_dir(tmp)

    def check(r: Run) -> None:
        assert "could not be read" not in r.err, r.err
    return Case(["predict", photo, "-o", out, "--bundle", bundle, "-q"], 5, r"output", [photo], check)


def _external_data_bundle(bundle: Path, dst: Path) -> Path:
    """skull_decoder's weights moved to an ONNX external-data file 'weights.bin' (beside the model and in
    the working directory, where ONNX Runtime would look for it); the manifest checksums the model only."""
    import onnx
    from onnx import external_data_helper

    b = _copy_bundle(bundle, dst / "b")
    model = onnx.load_from_string((b / "skull_decoder.onnx").read_bytes())
    external_data_helper.convert_model_to_external_data(model, all_tensors_to_one_file=True, location="weights.bin",
                                                        size_threshold=0)
    onnx.save_model(model, str(b / "skull_decoder.onnx"))
    shutil.copy(b / "weights.bin", dst / "weights.bin")
    bf.refresh_checksum(b, "skull_decoder.onnx")
    return b


def row_external_data_info(tmp: Path, bundle: Path) -> Case:
    """8. `info` refuses a model that keeps its weights outside the checksummed bundle."""
    b = _external_data_bundle(bundle, tmp)
    return Case(["info", "--bundle", b], 2, r"skull_decoder.*external", cwd=tmp)


def row_external_data_predict(tmp: Path, bundle: Path) -> Case:
    """8. So does `predict`, before any output is written."""
    b = _external_data_bundle(bundle, tmp)
    photo = _png(tmp / "in" / "a.png")
    out = tmp / "out"

    def check(r: Run) -> None:
        assert not out.exists() or not list(out.iterdir())
    return Case(["predict", photo, "-o", out, "--bundle", b, "-q"], 2, r"skull_decoder.*external", [photo],
                check, cwd=tmp)


def row_non_utf8_name(tmp: Path, bundle: Path) -> Case:
    """9. A file name that is not UTF-8 is processed like any other; every skull has its JSON."""
    d = tmp / "in"
    a = _png(d / "a.png")
    odd = Path(os.fsdecode(bytes(d) + b"/caf\xe9.png"))
    _png(odd)
    out = tmp / "out"

    def check(r: Run) -> None:
        _skulls_consistent(out, 2, 2)
        _no_partials(out)
    return Case(["predict", d, "-o", out, "--bundle", bundle, "-q"], 0, None, [a, odd], check)


def row_broken_pipe_info(tmp: Path, bundle: Path) -> Case:
    """9. `cranio info | head -0`: the reader leaving is not a traceback or a signal."""
    return Case(["info", "--bundle", bundle], 0, None, close_stdout=True)


def row_missing_second_order(tmp: Path, bundle: Path) -> Case:
    """9. Problems are reported in the order the inputs were given."""
    photo = _png(tmp / "a.png")
    missing = tmp / "missing.png"

    def check(r: Run) -> None:
        assert [json.loads(x)["input"] for x in r.out.splitlines()] == [str(photo), str(missing)]
    return Case(["predict", photo, missing, "-o", tmp / "out", "--bundle", bundle, "-q", "--json"], 4,
                r"missing\.png.*not found", [photo], check)


def row_bom_manifest(tmp: Path, bundle: Path) -> Case:
    """9. A manifest saved with a UTF-8 byte-order mark loads in both runtimes."""
    b = _copy_bundle(bundle, tmp / "b")
    mp = b / "manifest.json"
    mp.write_bytes(b"\xef\xbb\xbf" + mp.read_bytes())
    return Case(["info", "--bundle", b], 0)


def row_symlink_loop_dangling(tmp: Path, bundle: Path) -> Case:
    """9. A symlink loop and a dangling link in an input folder are reported, not skipped silently."""
    d = tmp / "in"
    photo = _png(d / "a.png")
    os.symlink("loop.png", d / "loop.png")
    os.symlink("nowhere.png", d / "dangling.png")
    out = tmp / "out"

    def check(r: Run) -> None:
        assert re.search(r"dangling\.png.*(broken|dangling)", r.err, re.I), r.err
        _skulls_consistent(out, 1, 1)
    return Case(["predict", d, "-o", out, "--bundle", bundle, "-q"], 4, r"loop\.png.*(loop|too many)", [photo],
                check)


def row_scan_units_nan(tmp: Path, bundle: Path) -> Case:
    """9. --scan-units nan is a usage error with a clear message."""
    p = tmp / "scan.ply"
    p.write_bytes(_ply_header(3, 0, "uchar") + np.eye(3, dtype="<f4").tobytes())
    return Case(["predict", p, "-o", tmp / "out", "--bundle", bundle, "--scan-units", "nan", "-q"], 2,
                r"scan-units", [p])


def row_threads_huge(tmp: Path, bundle: Path) -> Case:
    """9. --threads 1000000000 is a usage error, not an allocation failure."""
    photo = _png(tmp / "a.png")
    return Case(["predict", photo, "-o", tmp / "out", "--bundle", bundle, "--threads", "1000000000", "-q"], 2,
                r"threads", [photo])


ROWS: Dict[str, Callable[[Path, Path], Case]] = {
    name[len("row_"):]: fn for name, fn in sorted(globals().items()) if name.startswith("row_")}


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


#: rows the C++ CLI still fails, with why (the C++ side of issue #14 is in progress); strict=False, so
#: a row that starts passing is reported as XPASS and can be taken off this list
CPP_XFAIL: Dict[str, str] = {}


@pytest.mark.parametrize("cli", ["python", "cpp"])
@pytest.mark.parametrize("row", sorted(ROWS))
def test_hostile(row, cli, bundle, tmp_path, request):
    cmd = _command(cli)
    if cli == "cpp" and row in CPP_XFAIL:
        request.applymarker(pytest.mark.xfail(strict=False, reason=f"C++ side: {CPP_XFAIL[row]}"))
    case = ROWS[row](tmp_path, bundle)
    before = {p: _sha(p) for p in case.protect}
    argv = cmd + [str(a) for a in case.args]
    cwd = case.cwd or tmp_path
    if case.close_stdout:
        proc = subprocess.Popen(argv, cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        proc.stdout.close()  # before the CLI writes anything: its first write meets a closed pipe
        try:
            _, err_b = proc.communicate(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        r = Run(proc.returncode, "", err_b.decode("utf-8", "replace"), tmp_path)
    else:
        p = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, timeout=TIMEOUT)
        r = Run(p.returncode, p.stdout.decode("utf-8", "replace"), p.stderr.decode("utf-8", "replace"), tmp_path)
    assert r.rc >= 0, f"killed by signal {-r.rc}; stderr:\n{r.err[-3000:]}"
    assert "Traceback" not in r.err, r.err[-3000:]
    assert r.rc == case.rc, f"exit {r.rc}, expected {case.rc}; stderr:\n{r.err[-3000:]}"
    if case.message:
        assert re.search(case.message, r.err, re.I | re.S), f"stderr does not match {case.message!r}:\n{r.err[-3000:]}"
    for p, h in before.items():
        assert p.is_file() and not p.is_symlink(), f"user file {p} was removed or replaced"
        assert _sha(p) == h, f"user file {p} was changed"
    if case.check:
        case.check(r)


# -- Python runtime, in process: what a subprocess table cannot set up --------------------------

def test_python_full_disk_leaves_nothing_half_written(bundle, tmp_path, monkeypatch, capsys):
    """A full disk: exit 5 naming the output, and no skull without its JSON, no temporary file left."""
    import errno
    from cranio import fsio
    from cranio.cli import main

    photo = _png(tmp_path / "a.png")
    out = tmp_path / "out"
    real_write = os.write
    calls = {"n": 0}

    def write(fd, data):
        calls["n"] += 1
        if calls["n"] >= 2:  # the skull's temporary file is written, the JSON's is not
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)
    monkeypatch.setattr(fsio.os, "write", write)
    assert main(["predict", str(photo), "-o", str(out), "--bundle", str(bundle), "-q"]) == 5
    err = capsys.readouterr().err
    assert "No space left on device" in err and str(out) in err and "could not be read" not in err
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".webp", ".tiff", ".ppm", ".pgm", ".jp2"])
def test_python_image_header_size(ext):
    from cranio.image import header_size
    img = np.zeros((37, 53, 3), np.uint8)
    ok, buf = cv2.imencode(ext, img[:, :, 0] if ext == ".pgm" else img)
    assert ok and header_size(buf.tobytes()) == (53, 37)


def test_python_ply_uniform_quads_match_general_path(tmp_path):
    """The vectorised path for faces of one size gives the triangles the per-face loop gives."""
    from cranio.mesh import _fan, read_mesh
    v = np.random.default_rng(1).normal(0, 50, (8, 3)).astype("<f4")
    quads = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 2, 4, 6]])
    body = b"".join(struct.pack("<B4i", 4, *q) for q in quads)
    p = tmp_path / "quads.ply"
    p.write_bytes(_ply_header(8, 3, "uchar") + v.tobytes() + body)
    m = read_mesh(p)
    np.testing.assert_array_equal(m.faces, _fan(quads.tolist()))
    mixed = tmp_path / "mixed.ply"  # a triangle then quads: the per-face loop, same answer per face
    mixed.write_bytes(_ply_header(8, 2, "uchar") + v.tobytes() + struct.pack("<B3i", 3, 0, 1, 2)
                      + struct.pack("<B4i", 4, 4, 5, 6, 7))
    np.testing.assert_array_equal(read_mesh(mixed).faces, _fan([[0, 1, 2], [4, 5, 6, 7]]))


def test_python_api_refuses_external_data_and_deep_manifest(bundle, tmp_path):
    from cranio import Bundle, BundleError
    with pytest.raises(BundleError, match=r"skull_decoder.*external data \('weights.bin'\)"):
        Bundle.load(_external_data_bundle(bundle, tmp_path))
    b = _copy_bundle(bundle, tmp_path / "deep")
    (b / "manifest.json").write_text('{"a": ' + "[" * 65 + "]" * 65 + "}")
    with pytest.raises(BundleError, match="nested 66 levels deep"):
        Bundle.load(b)


@pytest.mark.parametrize("target", ["mesh", "image", "bundle"])
def test_python_fuzz_targets_on_seeds_and_mutations(target, tmp_path):
    """The atheris targets (tests/fuzz/fuzz_python.py) on their seeds and 300 random mutations each: only
    the documented error may come out. The long runs are scripts/fuzz_python.sh (benchmarks/results/fuzz.md)."""
    sys.path.insert(0, str(REPO / "tests" / "fuzz"))
    try:
        import fuzz_python as fz
    finally:
        sys.path.pop(0)
    fz.set_work(tmp_path)
    fn = fz.TARGETS[target]
    rng = np.random.default_rng(14)
    seeds = fz.seeds(target)
    for s in seeds:
        fn(s)
    for _ in range(300):
        b = bytearray(seeds[rng.integers(len(seeds))])
        for _ in range(int(rng.integers(1, 9))):
            op = rng.integers(4)
            i = int(rng.integers(1, max(2, len(b))))
            if op == 0 and len(b) > 1:
                b[i % len(b)] = int(rng.integers(256))
            elif op == 1:
                b[i:i + int(rng.integers(1, 64))] = b""
            elif op == 2:
                b[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8))
            else:
                b = b[:i]
        fn(bytes(b))


@pytest.mark.parametrize("name,data,why", [
    ("faces_first.ply", b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
     b"element vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
     + struct.pack("<B3i", 3, 0, 1, 2) + bytes(36), "no vertex element"),
    ("huge_index.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 " + b"6" * 40 + b"\n", "malformed OBJ"),
])
def test_python_fuzz_findings_are_scan_errors(tmp_path, name, data, why):
    """Inputs atheris found (a TypeError and an OverflowError before): now ScanErrors naming the file."""
    from cranio import ScanError, read_mesh
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(ScanError, match=re.escape(name) + ".*" + why):
        read_mesh(p)


def test_python_corrupt_tiff_gives_one_message(bundle, tmp_path):
    """OpenCV's own log lines for a corrupt file do not stand beside cranio's message."""
    p = tmp_path / "bad.tiff"
    p.write_bytes(b"II*\x00\x08\x00\x00\x00\xff\xff")
    r = subprocess.run([sys.executable, "-m", "cranio", "predict", str(p), "-o", str(tmp_path / "o"), "--bundle",
                        str(bundle), "-q"], env=_env(), capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 4
    assert r.stderr.splitlines() == [f"cranio predict: {p}: truncated or corrupt image data"], r.stderr


def test_python_huge_image_of_a_format_without_our_header_parser():
    """Radiance HDR (not parsed by header_size) declaring 30000x30000: OpenCV's own header limit, set to
    the same 2^28 pixels when cranio is imported first (a fresh process, as the CLI), refuses it before
    allocating (10.8 GB of float32 otherwise)."""
    code = ("import cranio\ntry:\n    cranio.load_image(b'#?RADIANCE\\nFORMAT=32-bit_rle_rgbe\\n\\n-Y 30000 +X 30000\\n'"
            " + bytes(1000))\nexcept cranio.ImageError as e:\n    print(e)\n")
    r = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True, timeout=TIMEOUT)
    assert "more than 268435456 pixels" in r.stdout, r.stdout + r.stderr


@pytest.mark.parametrize("head,size", [(b"GIF89a" + struct.pack("<HH", 30000, 30000), (30000, 30000)),
                                       (b"\x59\xa6\x6a\x95" + struct.pack(">II", 640, 480), (640, 480))])
def test_python_header_size_gif_sun(head, size):
    from cranio.image import header_size
    assert header_size(head + bytes(32)) == size
