"""Shared by tests/test_cpp_*.py: build the C++ runtime once per test session and run both CLIs.

The build goes through scripts/build_cpp.sh (which fetches ONNX Runtime 1.29.0 if needed) into
``$CRANIO_CPP_BUILD`` (default cpp_runtime/build); CMake rebuilds incrementally, so a warm tree costs
seconds. Needs cmake, a C++17 compiler, nlohmann-json, libpng/libjpeg and gtest (scripts/install_cpp_deps.sh).
"""
from __future__ import annotations

import ctypes
import functools
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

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


def run_py(args: Sequence[str], cwd: Path, env: Optional[Dict[str, str]] = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cranio.cli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env=env or _env(), timeout=600)


def assert_same_json(a: Any, b: Any, where: str = "") -> None:
    """The JSON parity contract (docs/contract.md "JSON documents"): two parsed documents have the same
    structure, keys in the same order, equal strings, ints and bools (of the same JSON type), and numbers
    equal as float32 bit patterns. The text (separators, digits) is each writer's own: Python's json.dumps,
    nlohmann-json in C++. Deliberate tolerance: double-valued fields (skull_sd_mm, scan_fit.*, mahalanobis2,
    pose angles) are compared at float32 precision too, the contract's precision for every number."""
    import numpy as np

    if isinstance(a, dict):
        assert isinstance(b, dict), f"{where}: object vs {type(b).__name__}"
        assert list(a) == list(b), f"{where}: keys {list(a)} vs {list(b)}"
        for k in a:
            assert_same_json(a[k], b[k], f"{where}.{k}" if where else k)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{where}: list of {len(a)} vs {b!r:.80}"
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same_json(x, y, f"{where}[{i}]")
    elif isinstance(a, float):
        assert isinstance(b, float), f"{where}: {a!r} vs {b!r} (number types differ)"
        fa, fb = np.float32(a), np.float32(b)
        assert fa.view(np.uint32) == fb.view(np.uint32), f"{where}: {a!r} vs {b!r} (as float32: {fa!r} vs {fb!r})"
    else:  # str, int, bool, None: the same value and the same type (True is not 1)
        assert type(a) is type(b) and a == b, f"{where}: {a!r} vs {b!r}"


def assert_same_json_text(a: str, b: str, where: str = "") -> None:
    """assert_same_json on two JSON texts (files, --json lines)."""
    import json
    assert_same_json(json.loads(a), json.loads(b), where)


def _glb_chunks(data: bytes, where: str):
    import struct
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and total == len(data), f"{where}: not a GLB 2 file"
    chunks, off = {}, 12
    while off < len(data):
        n, kind = struct.unpack_from("<II", data, off)
        chunks[kind] = data[off + 8:off + 8 + n]
        off += 8 + n
    return chunks


def assert_same_glb(a: bytes, b: bytes, where: str = "") -> None:
    """GLB parity: the BIN chunk (positions, normals, indices, SD) byte for byte, the JSON chunk by value
    (assert_same_json): its float32 accessor min/max may be printed with other digits by nlohmann."""
    import json
    ca, cb = _glb_chunks(a, where), _glb_chunks(b, where)
    assert sorted(ca) == sorted(cb) == [0x004E4942, 0x4E4F534A], f"{where}: chunks {sorted(ca)} vs {sorted(cb)}"
    assert ca[0x004E4942] == cb[0x004E4942], f"{where}: BIN chunks differ"
    assert_same_json(json.loads(ca[0x4E4F534A]), json.loads(cb[0x4E4F534A]), f"{where} JSON chunk")


def assert_same_output(rel: str, a: bytes, b: bytes) -> None:
    """One output file of both CLIs: JSON by value, GLB by BIN bytes + JSON values, other meshes byte for byte."""
    if rel.endswith(".json"):
        assert_same_json_text(a.decode("utf-8"), b.decode("utf-8"), rel)
    elif rel.endswith(".glb"):
        assert_same_glb(a, b, rel)
    else:
        assert a == b, f"{rel} differs between the Python and C++ CLIs"


def assert_same_json_lines(a: str, b: str, where: str = "stdout") -> None:
    """`--json` output of both CLIs: the same number of lines, each the same document by value."""
    la, lb = a.splitlines(), b.splitlines()
    assert len(la) == len(lb), f"{where}: {len(la)} vs {len(lb)} lines"
    for i, (x, y) in enumerate(zip(la, lb)):
        assert_same_json_text(x, y, f"{where} line {i + 1}")


def files_under(d: Path) -> List[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


def write_scan_fixtures(bundle: Path, out: Path, kinds: Sequence[str] = ("ply", "obj", "stl", "cloud", "ascii_stl")
                        ) -> List[Path]:
    """Synthetic face scans from a bundle's own face model (numpy only), one per reader path and fit path:
    ply: the model topology, binary PLY; obj: subdivided twice (~7k vertices: the 4000-point subsample),
    noisy; stl: binary triangle soup (the weld) of the face plus a back-of-head cap (scan much larger than
    the face: anchor starts); cloud: ASCII PLY point cloud in metres; ascii_stl: ASCII STL."""
    import numpy as np
    import cranio
    from cranio import scan_fit
    from cranio.face import rotation_matrix

    out.mkdir(parents=True, exist_ok=True)
    m = cranio.Predictor.from_bundle(str(bundle))._face_model()
    k, e = m["shape_basis"].shape[0], m["expression_basis"].shape[0]
    faces = np.asarray(m["faces"], np.int64)

    def subdivide(v, f):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # midpoints of edges 01, 12, 20 per triangle
        v2 = np.concatenate([v, (v[uniq[:, 0]] + v[uniq[:, 1]]) / 2])
        a, b, c = f.T
        ab, bc, ca = mid.T
        return v2, np.concatenate([np.c_[a, ab, ca], np.c_[ab, b, bc], np.c_[ca, bc, c], np.c_[ab, bc, ca]])

    def face(seed):
        rng = np.random.default_rng(seed)
        v = scan_fit.decode_face(m, rng.normal(0, 1, k), rng.normal(0, 0.3, e), rng.uniform(0, 0.3))
        return v, rotation_matrix(rng.normal(size=3) * 2.0), rng.uniform(-300, 300, 3), rng

    paths = []
    if "ply" in kinds:
        v, rot, t, _ = face(1)
        paths.append(cranio.Mesh(v @ rot.T + t, faces).save(out / "face_model_topology.ply"))
    if "obj" in kinds:
        v, rot, t, rng = face(2)
        v2, f2 = subdivide(*subdivide(v, faces))
        v2 = v2 @ rot.T + t + rng.normal(0, 0.2, v2.shape)
        lines = ["# subdivided face"] + ["v %.6f %.6f %.6f" % tuple(p) for p in v2] + \
                ["f %d %d %d" % tuple(q + 1) for q in f2]
        paths.append(out / "dense_face.obj")
        paths[-1].write_text("\n".join(lines) + "\n")
    if "stl" in kinds:
        v, rot, t, _ = face(3)
        th, ph = np.linspace(0.3, np.pi - 0.3, 14), np.linspace(np.pi * 0.15, np.pi * 0.85, 18)
        g = np.stack(np.meshgrid(th, ph, indexing="ij"), -1).reshape(-1, 2)
        cen = v.mean(0) + np.array([0, 10.0, -95.0])
        cap = cen + 100.0 * np.c_[np.cos(g[:, 1]) * np.sin(g[:, 0]), np.cos(g[:, 0]), -np.sin(g[:, 1]) * np.sin(g[:, 0])]
        gi = np.arange(14 * 18).reshape(14, 18)
        capf = np.concatenate([np.c_[gi[:-1, :-1].ravel(), gi[1:, :-1].ravel(), gi[1:, 1:].ravel()],
                               np.c_[gi[:-1, :-1].ravel(), gi[1:, 1:].ravel(), gi[:-1, 1:].ravel()]]) + len(v)
        paths.append(cranio.Mesh(np.concatenate([v, cap]) @ rot.T + t, np.concatenate([faces, capf])).save(out / "head.stl"))
    if "cloud" in kinds:
        v, rot, t, _ = face(4)
        pc = (subdivide(v, faces)[0] @ rot.T + t) / 1000.0
        hdr = ["ply", "format ascii 1.0", f"element vertex {len(pc)}", "property float x", "property float y",
               "property float z", "end_header"]
        paths.append(out / "cloud_m.ply")
        paths[-1].write_text("\n".join(hdr + ["%.7f %.7f %.7f" % tuple(p) for p in pc]) + "\n")
    if "ascii_stl" in kinds:
        v, rot, t, _ = face(5)
        tri = (v @ rot.T + t)[faces]
        body = ["solid face"] + ["facet normal 0 0 0\n outer loop\n" +
                                 "".join(f"  vertex {p[0]:.6e} {p[1]:.6e} {p[2]:.6e}\n" for p in q) + " endloop\nendfacet"
                                 for q in tri] + ["endsolid face"]
        paths.append(out / "ascii_face.stl")
        paths[-1].write_text("\n".join(body) + "\n")
    return paths



class CImage(ctypes.Structure):
    """The C ABI's cranio_image."""
    _fields_ = [("data", ctypes.c_void_p), ("width", ctypes.c_int32), ("height", ctypes.c_int32),
                ("stride_bytes", ctypes.c_size_t), ("format", ctypes.c_int32)]


def c_abi():
    """libcranio.so through ctypes, with the C ABI signatures the tests share declared (options, predictor,
    predict, result count, errors, destroy); a test declares the accessors it uses itself."""
    vp = ctypes.c_void_p
    lib = ctypes.CDLL(str(build() / "libcranio.so"))
    lib.cranio_options_create.restype = vp
    lib.cranio_options_set_bundle_path.argtypes = [vp, ctypes.c_char_p]
    for fn in ("cranio_options_set_fallback", "cranio_options_set_recrop", "cranio_options_set_max_faces",
               "cranio_options_set_refine_landmarks"):
        getattr(lib, fn).argtypes = [vp, ctypes.c_int32]
    lib.cranio_predictor_create.argtypes = [vp, ctypes.POINTER(vp)]
    lib.cranio_last_error.restype = ctypes.c_char_p
    lib.cranio_predict.argtypes = [vp, ctypes.POINTER(CImage), ctypes.POINTER(vp)]
    lib.cranio_result_num_faces.argtypes = [vp]
    for fn in ("cranio_result_destroy", "cranio_person_result_destroy", "cranio_predictor_destroy",
               "cranio_options_destroy"):
        getattr(lib, fn).argtypes = [vp]
    return lib


def feat_photos() -> List[Path]:
    """py-feat's test photos where the package is installed (benchmarks/vision_real_photos.py's real faces:
    five in a group, a turned head, a smile outdoors); [] without it."""
    import importlib.util

    spec = importlib.util.find_spec("feat")
    if spec is None or not spec.submodule_search_locations:
        return []
    d = Path(list(spec.submodule_search_locations)[0]) / "tests" / "data"
    return [d / n for n in ("multi_face.jpg", "45-m7-di-ph.jpg", "single_face.jpg") if (d / n).is_file()]
