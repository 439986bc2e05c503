"""Coverage-guided fuzzing of the Python runtime's readers with atheris (issue #14).

Targets: ``mesh`` (cranio.read_mesh on .obj/.ply/.stl bytes), ``image`` (cranio.load_image on encoded
bytes: the header checks, then OpenCV), ``bundle`` (cranio.Bundle.load on a manifest.json beside the
test-fixture bundle's files, or on a .zip). Each target may raise only its documented error
(ScanError, ImageError, BundleError); anything else -- another exception, a hang, a crash in a native
decoder -- is a finding.

    python tests/fuzz/fuzz_python.py TARGET [libFuzzer flags, e.g. -runs=1000000 CORPUS_DIR]

scripts/fuzz_python.sh runs all three with seed corpora (not part of the CI test command);
tests/test_hostile_inputs.py runs the same one-input functions on the seeds and on random mutations.
Needs the ``fuzz`` extra (atheris) and, for the bundle target, ``onnx`` (the fixture bundle's builder).
"""
from __future__ import annotations

import io
import os
import shutil
import sys
import tempfile
import zipfile
from pathlib import Path
from typing import Callable, Dict, List

REPO = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(REPO / "sdk"), str(REPO / "tests")]

_STATE: Dict[str, Path] = {}


def _work() -> Path:
    """Scratch folder, on tmpfs where there is one (the mesh and bundle targets write a file per input);
    set_work() points it elsewhere (the pytest smoke run uses its tmp_path)."""
    if "work" not in _STATE:
        _STATE["work"] = Path(tempfile.mkdtemp(prefix="cranio-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    return _STATE["work"]


def set_work(path: Path) -> None:
    _STATE.clear()
    _STATE["work"] = Path(path)


def _fixture_bundle() -> Path:
    if "bundle" not in _STATE:
        import bundle_fixtures as bf
        _STATE["bundle"] = bf.build_fixture_bundle(_work() / "fixture")
    return _STATE["bundle"]


def one_mesh(data: bytes) -> None:
    from cranio.errors import ScanError
    from cranio.mesh import read_mesh
    if not data:
        return
    ext = ("obj", "ply", "stl")[data[0] % 3]
    p = _work() / f"scan.{ext}"
    p.write_bytes(data[1:])
    try:
        read_mesh(p)
    except ScanError:
        pass


def one_image(data: bytes) -> None:
    from cranio.errors import ImageError
    from cranio.image import load_image
    try:
        load_image(data)
    except ImageError:
        pass


def one_bundle(data: bytes) -> None:
    from cranio.bundle import Bundle
    from cranio.errors import BundleError
    if not data:
        return
    if data[0] & 1:  # a zip bundle
        p = _work() / "bundle.zip"
        p.write_bytes(data[1:])
    else:  # a manifest beside the fixture bundle's files
        p = _work() / "bundle"
        if not p.is_dir():
            shutil.copytree(_fixture_bundle(), p)
        (p / "manifest.json").write_bytes(data[1:])
    try:
        Bundle.load(p)
    except BundleError:
        pass


TARGETS: Dict[str, Callable[[bytes], None]] = {"mesh": one_mesh, "image": one_image, "bundle": one_bundle}


def seeds(target: str) -> List[bytes]:
    """Small valid inputs of every kind the target reads (fuzzing starts from these)."""
    import cv2
    import numpy as np
    import bundle_fixtures as bf
    import cranio
    if target == "image":
        img = bf.face_image(48, 32)
        out = []
        for ext in (".png", ".jpg", ".bmp", ".webp", ".tiff", ".ppm", ".jp2"):
            ok, buf = cv2.imencode(ext, img)
            out.append(buf.tobytes())
        ok, buf = cv2.imencode(".png", (img.astype(np.uint16) * 257)[:, :, :1])  # 16-bit gray
        out.append(buf.tobytes())
        return out
    if target == "mesh":
        v, f, _ = bf.skull_template()
        m = cranio.Mesh(v[:40], f[(f < 40).all(axis=1)][:60])
        ascii_ply = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                     "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                     "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n").encode()
        ascii_stl = b"solid s\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\nendloop\nendfacet\nendsolid s\n"
        return [bytes([0]) + m.to_bytes("obj"), bytes([1]) + m.to_bytes("ply"), bytes([2]) + m.to_bytes("stl"),
                bytes([1]) + ascii_ply, bytes([2]) + ascii_stl]
    if target == "bundle":
        b = _fixture_bundle()
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(b.iterdir()):
                zf.write(p, p.name)
        return [bytes([0]) + (b / "manifest.json").read_bytes(), bytes([1]) + buf.getvalue()]
    raise KeyError(target)


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        sys.exit(f"usage: {sys.argv[0]} {{{','.join(TARGETS)}}} [libFuzzer flags] [CORPUS_DIR...]")
    target = sys.argv.pop(1)
    import atheris
    with atheris.instrument_imports(include=["cranio"]):
        import cranio.bundle, cranio.image, cranio.mesh, cranio.fsio  # noqa: F401
    corpus = [a for a in sys.argv[1:] if not a.startswith("-")]
    for d in corpus:  # seed an empty corpus directory
        if os.path.isdir(d) and not os.listdir(d):
            for i, s in enumerate(seeds(target)):
                Path(d, f"seed{i}").write_bytes(s)
    if target == "bundle":
        _fixture_bundle()
    fn = TARGETS[target]
    atheris.Setup(sys.argv, fn)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
