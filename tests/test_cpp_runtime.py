"""C++ runtime (cpp_runtime/): gtest units via ctest, and cranio-cli against the Python CLI.

Parity: on the same PNG fixtures and bundle, both CLIs must write the same files: meshes byte for byte
(GLB: its BIN chunk, and its JSON chunk by value), JSON documents and --json lines by value
(cpp_support.assert_same_json: same structure and keys, numbers equal as float32 bit patterns; the text is
Python's json.dumps on one side and nlohmann-json on the other); landmarks, face parameters, skull
coefficients and vertices are additionally compared as float32 arrays so a failure says which quantity
drifted. Exit codes must agree on no-face, unreadable and usage cases.
Overlays decode to the same pixels. Face scans: the readers give the same arrays exactly; the scan fit's
numbers agree within the tolerances measured and stated in test_cli_scan_outputs_match_python.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from cpp_support import (REPO, assert_same_json, assert_same_json_lines, assert_same_json_text, assert_same_output,
                         build, default_bundle, feat_photos, files_under, fixture_bundle, run_cpp, run_py,
                         write_scan_fixtures)

pytestmark = [pytest.mark.cpp]

PHOTOS = REPO / "tests" / "fixtures" / "photos"


@pytest.fixture(scope="module")
def built() -> Path:
    return build()


def _bundles():
    out = [pytest.param("fixture", id="fixture-bundle")]
    out.append(pytest.param("default", id="default-bundle",
                            marks=pytest.mark.skipif(default_bundle() is None,
                                                     reason="sdk/cranio/models/default not built yet")))
    return out


def _bundle(name: str) -> Path:
    return fixture_bundle() if name == "fixture" else default_bundle()


@pytest.fixture(scope="module")
def images(tmp_path_factory, built) -> Path:
    """PNG fixtures covering the contract's conversions: RGB photos, gray, 16-bit, RGBA, palette, huge."""
    d = tmp_path_factory.mktemp("images")
    for p in sorted(PHOTOS.glob("*.png")):
        shutil.copy(p, d / p.name)
    photo = cv2.imread(str(PHOTOS / "astronaut.png"), cv2.IMREAD_COLOR)
    cv2.imwrite(str(d / "gray.png"), cv2.cvtColor(photo, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(d / "rgb16.png"), photo.astype(np.uint16) * 257 + 3)
    rgba = np.dstack([photo, np.full(photo.shape[:2], 77, np.uint8)])
    cv2.imwrite(str(d / "rgba.png"), rgba)
    big = cv2.resize(photo, (2100, 2100), interpolation=cv2.INTER_NEAREST)  # k = 2 downscale path
    cv2.imwrite(str(d / "huge.png"), big)
    return d


def test_ctest_passes(built):
    r = subprocess.run(["ctest", "--output-on-failure"], cwd=built, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "100% tests passed" in r.stdout


def _float32(v):
    return np.asarray(v, dtype=np.float64).astype(np.float32)


def _assert_same_numbers(py_doc, cpp_doc, where):
    assert len(py_doc["faces"]) == len(cpp_doc["faces"]), where
    for i, (a, b) in enumerate(zip(py_doc["faces"], cpp_doc["faces"])):
        for key in ("box", "keypoints", "landmarks", "skull_coeffs"):
            np.testing.assert_array_equal(_float32(a[key]), _float32(b[key]), err_msg=f"{where} face {i} {key}")
        for key, va in a["face_params"].items():
            np.testing.assert_array_equal(_float32(va), _float32(b["face_params"][key]),
                                          err_msg=f"{where} face {i} face_params.{key}")


def _ply_vertices(data: bytes) -> np.ndarray:
    head, body = data.split(b"end_header\n", 1)
    nv = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    rec = np.frombuffer(body, dtype=[("xyz", "<f4", (3,)), ("normal", "<f4", (3,)), ("part", "u1")], count=nv)
    assert np.isfinite(rec["xyz"]).all() and np.ptp(rec["xyz"]) > 1.0
    return rec["xyz"]


# Mesh writers do not depend on the models: every format on the fixture bundle, OBJ (%.9g round-trips
# float32 exactly) with --parts on the real bundle, whose Python runs are the slow part.
@pytest.mark.parametrize("bundle,fmt", [("fixture", "obj"), ("fixture", "ply"), ("fixture", "glb"),
                                        *[pytest.param("default", "obj", id="default-obj", marks=p.marks)
                                          for p in _bundles()[1:]]])
def test_cli_outputs_bitwise_equal(bundle, fmt, images, tmp_path):
    b = _bundle(bundle)
    args = ["predict", images, "--bundle", b, "--format", fmt, "--all-faces", "--json", "-q"]
    if fmt == "obj":
        args.append("--parts")
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode, (py.stderr, cpp.stderr)
    assert py.returncode in (0, 3), py.stderr
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    assert len(files_under(tmp_path / "py")) >= 2 * 6  # a JSON and a mesh per input at least
    for rel in files_under(tmp_path / "py"):
        a, c = (tmp_path / "py" / rel).read_bytes(), (tmp_path / "cpp" / rel).read_bytes()
        if rel.endswith(".json"):
            _assert_same_numbers(json.loads(a), json.loads(c), rel)
        elif fmt == "ply":  # skull vertices as float32, so a failure names the quantity
            np.testing.assert_array_equal(_ply_vertices(a), _ply_vertices(c), err_msg=rel)
        assert_same_output(rel, a, c)
    assert_same_json_lines(py.stdout, cpp.stdout)
    docs = [json.loads(line) for line in cpp.stdout.splitlines()]
    assert docs and all(d["schema"] == "cranio.result" for d in docs)
    if bundle == "default":
        assert sum(len(d["faces"]) for d in docs) >= 5, "the real models should find the photo faces"


def test_several_faces_bitwise_equal(built, tmp_path):
    """Photos with several faces on the real bundle (4 tiles; py-feat's group photo where installed): every
    face's outputs agree bitwise between the runtimes (both run the landmarker one face per graph run)."""
    b = default_bundle()
    if b is None:
        pytest.skip("REAL DEFAULT BUNDLE ABSENT")
    d = tmp_path / "in"
    d.mkdir()
    photo = cv2.imread(str(PHOTOS / "astronaut.png"), cv2.IMREAD_COLOR)
    face = cv2.resize(photo[40:360, 110:430], (256, 256), interpolation=cv2.INTER_AREA)  # the face, 2x2 tiles
    cv2.imwrite(str(d / "tiles.png"), np.concatenate([np.concatenate([face, face[:, ::-1]], 1),
                                                      np.concatenate([face[:, ::-1], face], 1)], 0))
    group = next((p for p in feat_photos() if p.name == "multi_face.jpg"), None)
    if group is not None:
        shutil.copy(group, d / group.name)
    args = ["predict", d, "--bundle", b, "--all-faces", "--json", "-q"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    for rel in files_under(tmp_path / "py"):
        a, c = (tmp_path / "py" / rel).read_bytes(), (tmp_path / "cpp" / rel).read_bytes()
        if rel.endswith(".json"):
            _assert_same_numbers(json.loads(a), json.loads(c), rel)
        assert_same_output(rel, a, c)
    docs = [json.loads(line) for line in py.stdout.splitlines()]
    assert sum(len(doc["faces"]) for doc in docs) >= 4 + (3 if group is not None else 0)


@pytest.mark.parametrize("flag", ["--landmarks-only", "--no-skull"])
def test_cli_stage_options_match_python(flag, images, tmp_path):
    """Both CLIs' stage options (PredictorOptions output_face_params / output_skull): the same JSON (no
    skull_coeffs; no face_params with --landmarks-only), no mesh written, and the same usage errors."""
    args = ["predict", images, "--bundle", fixture_bundle(), "--all-faces", flag, "--json", "-q"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode and py.returncode in (0, 3), (py.stderr, cpp.stderr)
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    assert files_under(tmp_path / "py") and all(f.endswith(".json") for f in files_under(tmp_path / "py"))
    for rel in files_under(tmp_path / "py"):
        assert_same_json(json.loads((tmp_path / "py" / rel).read_text()), json.loads((tmp_path / "cpp" / rel).read_text()),
                         rel)
    docs = [json.loads(line) for line in cpp.stdout.splitlines()]
    faces = [f for d in docs for f in d["faces"]]
    assert faces and all("skull_coeffs" not in f and f["outputs"] == {} for f in faces)
    assert all(("face_params" in f) == (flag == "--no-skull") for f in faces)
    for extra in (["--parts"], ["--overlay"], ["--render", "front"], ["--landmarks-only", "--no-skull"]):
        bad = ["predict", images, "--bundle", fixture_bundle(), flag, *extra, "-o", tmp_path / "bad"]
        rp, rc = run_py(bad, cwd=tmp_path), run_cpp(bad, cwd=tmp_path)
        assert rp.returncode == rc.returncode == 2, (extra, rp.stderr, rc.stderr)
        assert not (tmp_path / "bad").exists()


def test_json_parity_helper_catches_differences():
    """assert_same_json is the contract the parity tests rest on: it must fail on one float32 ulp, a key
    order, a number type (1 vs 1.0, true vs 1), a string; and pass on other digits for the same float32."""
    import struct
    x = struct.unpack("<f", struct.pack("<f", 916.9915161132812))[0]  # a float32 at a 17-digit tie
    assert_same_json_text('{"a": [916.9915161132812, 1, true]}', '{"a":[916.9915161132813,1,true]}')
    assert_same_json({"v": x}, {"v": float(np.float32(x))})
    bad = [({"v": x}, {"v": float(np.nextafter(np.float32(x), np.float32(1e9)))}),
           ({"a": 1, "b": 2}, {"b": 2, "a": 1}), ({"a": 1}, {"a": 1.0}), ({"a": True}, {"a": 1}),
           ({"a": "x"}, {"a": "y"}), ({"a": [1.0]}, {"a": [1.0, 2.0]})]
    for a, b in bad:
        with pytest.raises(AssertionError):
            assert_same_json(a, b)


def test_cli_exit_codes_match_python(built, tmp_path):
    b = fixture_bundle()
    black = tmp_path / "black.png"
    cv2.imwrite(str(black), np.zeros((60, 80, 3), np.uint8))
    face = tmp_path / "face.png"
    cv2.imwrite(str(face), np.full((60, 80, 3), 120, np.uint8))
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image at all")
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(face.read_bytes()[:40])
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    cases = {
        "ok": ([face], 0), "noface": ([face, black], 3), "junk": ([junk], 4), "truncated": ([trunc, face], 4),
        "empty": ([empty], 4), "missing": ([tmp_path / "nope.png"], 4), "unreadable-wins": ([black, junk], 4),
    }
    for name, (inputs, want) in cases.items():
        for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
            r = runner(["predict", *inputs, "-o", tmp_path / f"out_{name}_{tag}", "--bundle", b, "-q"], cwd=tmp_path)
            assert r.returncode == want, f"{tag} {name}: rc {r.returncode}, stderr {r.stderr}"
    # The no-face input still gets its JSON with an empty face list, and nothing else.
    out = tmp_path / "out_noface_cpp"
    assert json.loads((out / "black.json").read_text())["faces"] == []
    assert not (out / "black.skull.obj").exists()
    usage = [["predict", face], ["predict", face, "-o", tmp_path / "u", "--max-faces", "0", "--bundle", b],
             ["predict", face, "-o", tmp_path / "u", "--bogus"], ["predict", face, "-o", tmp_path / "u", "--threads", "x"],
             ["predict", face, "-o", tmp_path / "u", "--bundle", tmp_path / "no_bundle"],
             ["predict", face, "-o", tmp_path / "u", "--bundle", b, "--score-threshold", "2"],
             ["predict", face, "-o", tmp_path, "--bundle", b, "--format", "obj", "--all-faces", "--max-faces", "2"],
             ["info", "--bundle", tmp_path / "no_bundle"], ["frobnicate"]]
    for args in usage:
        for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
            r = runner(args, cwd=tmp_path)
            assert r.returncode == 2, f"{tag} {args}: rc {r.returncode} {r.stderr}"
            assert "error" in r.stderr.lower()


def test_cli_arguments_parse_as_argparse(built, tmp_path):
    """cranio-cli's CLI11 parsing behaves as the Python CLI's argparse where users meet it: --opt=value,
    options after positionals, "--", the last repeated option wins, -o/--output and -q/--quiet aliases;
    and its usage errors exit 2 with argparse's wording (missing value, unknown argument, bad choice/int)."""
    b = fixture_bundle()
    face = tmp_path / "face.png"
    cv2.imwrite(str(face), np.full((60, 80, 3), 120, np.uint8))
    ok = {"eq": ["predict", face, f"--bundle={b}", "--output=o_eq", "--quiet", "--format=ply"],
          "last_wins": ["predict", "--format", "stl", face, "-o", "o_last", "--bundle", b, "-q", "--format", "ply"],
          "dashdash": ["predict", "-o", "o_dd", "--bundle", b, "-q", "--format", "ply", "--", face]}
    for name, args in ok.items():
        for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
            r = runner(args, cwd=tmp_path)
            assert r.returncode == 0, (name, tag, r.stderr)
    for d in ("o_eq", "o_last", "o_dd"):
        assert (tmp_path / d / "face.skull.ply").is_file() and not (tmp_path / d / "face.skull.stl").exists(), d
    bad = {"missing_value": (["predict", face, "-o", "u", "--bundle"], "argument --bundle: expected one argument"),
           "unknown": (["predict", face, "-o", "u", "--bogus", "1"], "unrecognized arguments: --bogus"),
           "choice": (["predict", face, "-o", "u", "--format", "xyz"], "argument --format: invalid choice: 'xyz'"),
           "int": (["predict", face, "-o", "u", "--threads", "x"], "argument --threads: invalid int value: 'x'"),
           "info_positional": (["info", "extra"], "unrecognized arguments: extra")}
    for name, (args, msg) in bad.items():
        for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
            r = runner(args, cwd=tmp_path)
            assert r.returncode == 2 and msg in r.stderr, (name, tag, r.stderr)
    assert not (tmp_path / "u").exists()


def test_cli_never_overwrites_inputs(built, tmp_path):
    b = fixture_bundle()
    face = tmp_path / "face.png"
    cv2.imwrite(str(face), np.full((60, 80, 3), 120, np.uint8))
    # A scan input named like face.png's mesh output: writing face.skull.obj would destroy it.
    (tmp_path / "face.skull.obj").write_text("precious")
    for runner in (run_py, run_cpp):
        r = runner(["predict", face, tmp_path / "face.skull.obj", "-o", tmp_path, "--bundle", b, "-q"], cwd=tmp_path)
        assert r.returncode == 2 and "would overwrite an input" in r.stderr, r.stderr
    assert (tmp_path / "face.skull.obj").read_text() == "precious"


def test_cli_name_collisions_match_python(built, tmp_path):
    b = fixture_bundle()
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        cv2.imwrite(str(tmp_path / sub / "x.png"), np.full((40, 50, 3), 120, np.uint8))
    cv2.imwrite(str(tmp_path / "a" / "x.PNG.png"), np.full((40, 50, 3), 130, np.uint8))
    args = ["predict", "a", "b/x.png", "./a/x.png", "--bundle", b, "-q"]
    py = run_py([*args, "-o", "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    for rel in files_under(tmp_path / "py"):
        assert_same_output(rel, (tmp_path / "py" / rel).read_bytes(), (tmp_path / "cpp" / rel).read_bytes())


@pytest.mark.parametrize("bundle", _bundles())
def test_info_json_matches_python(bundle, built, tmp_path):
    b = _bundle(bundle)
    py = run_py(["info", "--bundle", b, "--json"], cwd=tmp_path)
    cpp = run_cpp(["info", "--bundle", b, "--json"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    assert_same_json_text(py.stdout, cpp.stdout, "info --json")
    text = run_cpp(["info", "--bundle", b], cwd=tmp_path)
    assert text.returncode == 0 and "SHA-256 and byte counts: ok" in text.stdout


def test_tampered_bundle_is_refused_by_both(built, tmp_path):
    b = tmp_path / "bundle"
    shutil.copytree(fixture_bundle(), b)
    data = bytearray((b / "skull_decoder.onnx").read_bytes())
    data[len(data) // 2] ^= 1
    (b / "skull_decoder.onnx").write_bytes(bytes(data))
    for runner in (run_py, run_cpp):
        r = runner(["info", "--bundle", b], cwd=tmp_path)
        assert r.returncode == 2
        assert "skull_decoder.onnx" in r.stderr and "SHA-256 mismatch" in r.stderr


def test_bench_reports_every_stage(built, tmp_path):
    face = tmp_path / "face.png"
    cv2.imwrite(str(face), np.full((120, 160, 3), 120, np.uint8))
    r = run_cpp(["bench", "--bundle", fixture_bundle(), "--image", face, "--runs", "3", "--warmup", "1", "--json"],
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d["stages_ms"]) == {"prepare", "detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder"}
    assert d["image"]["faces"] == 1 and d["machine"]["onnxruntime"] == "1.29.0"
    assert all(v["p50"] >= 0 for v in d["stages_ms"].values())
    assert d["session_cache"] is None
    cache = tmp_path / "cache"  # --session-cache: written by the first run, read by the second
    for _ in range(2):
        r = run_cpp(["bench", "--bundle", fixture_bundle(), "--image", face, "--runs", "1", "--warmup", "0",
                     "--session-cache", cache, "--json"], cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["session_cache"] == str(cache)
    assert any(p.name.startswith("detector-") and p.suffix == ".onnx" for p in cache.iterdir())


def _png_pixels(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3, path
    return img


@pytest.mark.parametrize("mode", ["fill", "wireframe"])
@pytest.mark.parametrize("bundle", _bundles())
def test_cli_overlay_matches_python(bundle, mode, images, tmp_path):
    """`--overlay --overlay-mode MODE`: cranio-cli draws with Debian's OpenCV 4.6 (core + imgproc, linked into
    the CLI only) and the Python CLI with its pip OpenCV 5.x; both get the same integer coordinates and
    colours (projection in double as Pose.project, float32 shading as numpy), and the PNGs decode to the
    same pixels, bit for bit, on every fixture (RGB, gray, 16-bit, RGBA, the 2100 px image that takes the
    x2 downscale path). The PNG files themselves are not compared: zlib/libpng settings differ. With fill,
    also `--render both`: every face's front and side views (face index suffixes with several faces)."""
    b = _bundle(bundle)
    args = ["predict", images, "--bundle", b, "--overlay", "--overlay-mode", mode, "--all-faces", "--json", "-q"]
    if mode == "fill":
        args += ["--render", "both"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode, (py.stderr, cpp.stderr)
    assert py.returncode in (0, 3), py.stderr
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    overlays = [rel for rel in files_under(tmp_path / "py") if rel.endswith(".overlay.png")]
    assert len(overlays) == len([p for p in images.iterdir() if p.suffix == ".png"])
    for rel in files_under(tmp_path / "py"):
        a, c = tmp_path / "py" / rel, tmp_path / "cpp" / rel
        if rel.endswith(".png"):
            pa, pc = _png_pixels(a), _png_pixels(c)
            assert pa.shape == pc.shape, rel
            diff = np.abs(pa.astype(int) - pc.astype(int)).max(axis=2)
            assert (diff > 0).sum() == 0, f"{rel}: {(diff > 0).sum()} pixels differ (max {diff.max()})"
        else:
            assert_same_output(rel, a.read_bytes(), c.read_bytes())
    assert_same_json_lines(py.stdout, cpp.stdout)
    docs = [json.loads(line) for line in cpp.stdout.splitlines()]
    assert all(d["outputs"]["overlay"] == Path(d["input"]).stem + ".overlay.png" for d in docs)
    if mode == "fill":  # a view per face and view, named in its outputs, drawing a skull
        faces = [(d, i, f) for d in docs for i, f in enumerate(d["faces"])]
        views = [rel for rel in files_under(tmp_path / "cpp") if ".skull_" in rel]
        assert faces and len(views) == 2 * len(faces)
        for d, i, f in faces:
            base = Path(d["input"]).stem + ("" if len(d["faces"]) == 1 else f".face{i}")
            assert f["outputs"]["render"] == {"front": f"{base}.skull_front.png", "side": f"{base}.skull_side.png"}
            for rel in f["outputs"]["render"].values():
                px = _png_pixels(tmp_path / "cpp" / rel)
                assert px.shape == (512, 512, 3) and (px != 255).any(axis=2).mean() > 0.2, rel
    # the overlay really draws: a photo with a face differs from its input where the skull projects
    with_face = [d for d in docs if d["faces"]]
    assert with_face
    src = cv2.imread(with_face[0]["input"], cv2.IMREAD_COLOR)
    drawn = _png_pixels(tmp_path / "cpp" / with_face[0]["outputs"]["overlay"])
    assert src.shape == drawn.shape
    assert (np.abs(drawn.astype(int) - src).max(axis=2) > 0).mean() > 0.002, with_face[0]["input"]


_RENDER_VIEW_MAIN = r"""
// tests/test_cpp_runtime.py: cranio_cli::RenderView on a mesh from raw files, RGB8 bytes out.
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <memory>
#include <sstream>
#include "overlay.h"
template <class T> std::vector<T> Read(const char* path) {
  std::ifstream f(path, std::ios::binary);
  std::string b((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  std::vector<T> v(b.size() / sizeof(T));
  std::memcpy(v.data(), b.data(), v.size() * sizeof(T));
  return v;
}
int main(int argc, char** argv) {  // vertices.f32 faces.u32 parts.u8 names(,-separated) view size out.rgb
  cranio::Mesh m;
  m.vertices = Read<float>(argv[1]);
  m.faces = std::make_shared<const std::vector<uint32_t>>(Read<uint32_t>(argv[2]));
  m.parts = std::make_shared<const std::vector<uint8_t>>(Read<uint8_t>(argv[3]));
  std::vector<std::string> names;
  std::stringstream ss(argv[4]);
  for (std::string n; std::getline(ss, n, ',');) names.push_back(n);
  m.part_names = std::make_shared<const std::vector<std::string>>(names);
  const std::vector<uint8_t> img = cranio_cli::RenderView(m, argv[5], std::atoi(argv[6]));
  std::ofstream(argv[7], std::ios::binary).write(reinterpret_cast<const char*>(img.data()), img.size());
  return 0;
}
"""


def _cmake_cache(build_dir: Path, key: str) -> str:
    for line in (build_dir / "CMakeCache.txt").read_text().splitlines():
        if line.startswith(key + ":"):
            return line.split("=", 1)[1]
    raise KeyError(key)


@pytest.fixture(scope="module")
def render_view_exe(built, tmp_path_factory) -> Path:
    """overlay.cc compiled with a small main, with the CLI's compiler, OpenCV and -ffp-contract=off."""
    d = tmp_path_factory.mktemp("render_view")
    cxx = _cmake_cache(built, "CMAKE_CXX_COMPILER")
    src = d / "render_view.cc"
    src.write_text(_RENDER_VIEW_MAIN)
    exe = d / "render_view"
    r = subprocess.run([cxx, "-std=c++17", "-O1", "-ffp-contract=off", f"-I{REPO / 'cpp_runtime' / 'include'}",
                        f"-I{REPO / 'cpp_runtime' / 'tools'}", f"-I{_cmake_cache(built, 'CRANIO_OPENCV_INCLUDE')}",
                        str(src), str(REPO / "cpp_runtime" / "tools" / "overlay.cc"), "-o", str(exe),
                        _cmake_cache(built, "CRANIO_OPENCV_IMGPROC"), _cmake_cache(built, "CRANIO_OPENCV_CORE")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    return exe


@pytest.mark.slow
@pytest.mark.parametrize("bundle", _bundles())
def test_render_view_matches_python(bundle, render_view_exe, tmp_path):
    """overlay.cc RenderView (the C++ side of `--render`) draws the same pixels as overlay.render_view for a
    predicted skull, front and side: the same z-buffer, shading and outline arithmetic in both languages."""
    import cranio
    from cranio.image import load_image
    from cranio.overlay import render_view
    exe = render_view_exe
    face = cranio.Predictor.from_bundle(_bundle(bundle)).predict(load_image(PHOTOS / "astronaut.png"))[0]
    m = face.skull
    (tmp_path / "v.f32").write_bytes(np.ascontiguousarray(m.vertices, "<f4").tobytes())
    (tmp_path / "f.u32").write_bytes(np.ascontiguousarray(m.faces, "<u4").tobytes())
    (tmp_path / "p.u8").write_bytes(np.ascontiguousarray(m.parts, np.uint8).tobytes())
    for view, size in (("front", 256), ("side", 200)):
        out = tmp_path / f"{view}.rgb"
        r = subprocess.run([str(exe), tmp_path / "v.f32", tmp_path / "f.u32", tmp_path / "p.u8",
                            ",".join(m.part_names), view, str(size), out], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        cpp = np.frombuffer(out.read_bytes(), np.uint8).reshape(size, size, 3)
        py = render_view(m, view, size)
        assert (py != 255).any(axis=2).mean() > 0.2, view  # a skull is drawn
        assert np.array_equal(cpp, py), f"{view}: {(cpp != py).any(axis=2).sum()} pixels differ"


def test_cli_overlay_name_collision_and_usage(built, tmp_path):
    b = fixture_bundle()
    face = tmp_path / "face.png"
    cv2.imwrite(str(face), np.full((60, 80, 3), 120, np.uint8))
    (tmp_path / "face.overlay.png").write_bytes(face.read_bytes())  # an input named like face.png's overlay
    for runner in (run_py, run_cpp):
        r = runner(["predict", face, tmp_path / "face.overlay.png", "-o", tmp_path, "--bundle", b, "--overlay", "-q"],
                   cwd=tmp_path)
        assert r.returncode == 2 and "would overwrite an input" in r.stderr, r.stderr
        r = runner(["predict", face, "-o", tmp_path / "o", "--bundle", b, "--overlay-mode", "solid"], cwd=tmp_path)
        assert r.returncode == 2 and "invalid choice" in r.stderr, r.stderr
        r = runner(["predict", face, "-o", tmp_path / "o", "--bundle", b, "--render", "top"], cwd=tmp_path)
        assert r.returncode == 2 and "--render: invalid choice: 'top'" in r.stderr, r.stderr
        assert not (tmp_path / "o").exists()
        # a view that would land on an input is refused before anything is written
        (tmp_path / "face.skull_side.png").write_bytes(face.read_bytes())
        r = runner(["predict", face, tmp_path / "face.skull_side.png", "-o", tmp_path, "--bundle", b, "--render",
                    "both", "-q"], cwd=tmp_path)
        assert r.returncode == 2 and "face.skull_side.png would overwrite an input" in r.stderr, r.stderr
        assert (tmp_path / "face.skull_side.png").read_bytes() == face.read_bytes()
        (tmp_path / "face.skull_side.png").unlink()
        # a view that cannot be written (a folder sits at its name): exit 5, the file named, no JSON
        o5 = tmp_path / f"o5_{runner.__name__}"
        (o5 / "face.skull_front.png").mkdir(parents=True)
        r = runner(["predict", face, "-o", o5, "--bundle", b, "--render", "both", "-q"], cwd=tmp_path)
        assert r.returncode == 5 and "face.skull_front.png" in r.stderr, r.stderr
        assert not (o5 / "face.json").exists()
        # views written into the input folder are not taken back as inputs
        d = tmp_path / f"in_{runner.__name__}"
        d.mkdir()
        shutil.copy(face, d / "face.png")
        for _ in range(2):
            r = runner(["predict", d, "-o", d, "--bundle", b, "--render", "both", "--overlay", "--json", "-q"],
                       cwd=tmp_path)
            assert r.returncode == 0, r.stderr
            assert [json.loads(x)["input"] for x in r.stdout.splitlines()] == [str(d / "face.png")]
        assert {p.name for p in d.iterdir()} >= {"face.skull_front.png", "face.skull_side.png", "face.overlay.png"}
    assert (tmp_path / "face.overlay.png").read_bytes() == face.read_bytes()


# -- face scans ------------------------------------------------------------------------------------

# Scan-fit parity is numerical, not bitwise (docs/runtime_cpp.md "Parity"): the fit is written once per
# runtime (no numpy emulation in C++), numpy's BLAS and Eigen sum in different orders, and a closest point on
# an edge shared by two triangles takes either triangle's normal depending on the last bits, so the
# Gauss-Newton path drifts apart by ~1e-3. Largest C++-vs-Python differences measured on these five scans
# (default bundle on the clean template, 52-component face model; x86-64, numpy 2.4 + OpenBLAS vs g++ 12 +
# Eigen 3.4), nearly all from the ASCII STL face (the others agree to ~1e-3 or better): shape 7.2e-2,
# expression 1.7e-2, jaw 1.4e-3 rad, rotation 5.4e-4 rad, translation 4.8e-2 mm, skull coefficients 3.6e-2,
# residual 4.8e-3 mm, inlier fraction 2.2e-3, Mahalanobis 3.0e-2, skull vertices 0.18 mm (the previous
# bundle: jaw 1.8e-4, residual 2.7e-4, skull vertices 0.47). The point cloud comes out identical.
# Tolerances: about 3x those. Since session 8's Python speed-ups (the MAP step's point-to-point normal matrix
# summed by blocks: another summation order, as another BLAS would give) the same five scans measure
# expression 4.2e-2, jaw 2.9e-3 rad, skull vertices 0.39 mm: those two tolerances are now about 2x.
SCAN_TOL = {"shape": 0.2, "expression": 0.08, "jaw": 6e-3, "rotation": 3e-3, "translation_mm": 0.15,
            "skull_coeffs": 0.1, "residual_mm": 0.015, "inlier_fraction": 0.01, "skull_vertices_mm": 1.5,
            "mahalanobis": 0.1}


@pytest.fixture(scope="module")
def scans(tmp_path_factory, built) -> Path:
    b = default_bundle()
    if b is None:
        pytest.skip("sdk/cranio/models/default not built yet")
    d = tmp_path_factory.mktemp("scans")
    write_scan_fixtures(b, d)
    return d


def _ply_vertices_faces(data: bytes):
    head, body = data.split(b"end_header\n", 1)
    nv = int(head.split(b"element vertex ")[1].split(b"\n")[0])
    nf = int(head.split(b"element face ")[1].split(b"\n")[0])
    rec = np.frombuffer(body, dtype=[("xyz", "<f4", (3,)), ("normal", "<f4", (3,)), ("part", "u1")], count=nv)
    faces = np.frombuffer(body, dtype=[("n", "u1"), ("i", "<u4", (3,))], count=nf, offset=rec.nbytes)
    return rec["xyz"], rec["part"], faces


def _structure(d):
    """The document with every number replaced by its type: what must be identical between the CLIs."""
    if isinstance(d, dict):
        return {k: _structure(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_structure(v) for v in d]
    return type(d).__name__ if isinstance(d, (int, float)) and not isinstance(d, bool) else d


def test_cli_scan_outputs_match_python(scans, tmp_path):
    """Both CLIs on five synthetic scans (binary PLY in the model topology; dense noisy OBJ past the 4000-point
    subsample; binary STL of face + back of head, which takes the anchor starts; ASCII PLY point cloud in
    metres; ASCII STL) with --scan-units auto: same exit code, files, JSON layout and strings, --json lines;
    face parameters, skull coefficients, fit quality and skull vertices within SCAN_TOL (see above)."""
    b = default_bundle()
    args = ["predict", scans, "--bundle", b, "--scan-units", "auto", "--format", "ply", "--json", "-q"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    assert len([f for f in files_under(tmp_path / "cpp") if f.endswith(".json")]) == 5
    worst = {k: 0.0 for k in SCAN_TOL}
    for rel in files_under(tmp_path / "py"):
        a, c = (tmp_path / "py" / rel).read_bytes(), (tmp_path / "cpp" / rel).read_bytes()
        if rel.endswith(".json"):
            da, dc = json.loads(a), json.loads(c)
            assert _structure(da) == _structure(dc), rel
            assert dc["input_type"] == "scan" and "image_size" not in dc
            fa, fc = da["faces"][0], dc["faces"][0]
            assert fc["skull_frame"] == "scan" and "landmarks" not in fc and "box" not in fc
            scale = fa["face_params"]["scale"][0]  # scan units per mm
            assert fc["face_params"]["scale"] == fa["face_params"]["scale"]
            diffs = {k: np.abs(np.subtract(fa["face_params"][k], fc["face_params"][k])).max()
                     for k in ("shape", "expression", "jaw", "rotation")}
            diffs["translation_mm"] = np.abs(np.subtract(fa["face_params"]["translation"],
                                                         fc["face_params"]["translation"])).max() / scale
            diffs["skull_coeffs"] = np.abs(np.subtract(fa["skull_coeffs"], fc["skull_coeffs"])).max()
            for k in ("residual_mm", "inlier_fraction", "mahalanobis"):
                diffs[k] = abs(fa["scan_fit"][k] - fc["scan_fit"][k])
            assert fa["scan_fit"]["plausible"] == fc["scan_fit"]["plausible"], rel
            for k, v in diffs.items():
                worst[k] = max(worst[k], float(v))
                assert v <= SCAN_TOL[k], f"{rel}: {k} differs by {v:.3g} (tolerance {SCAN_TOL[k]})"
        else:
            va, pa, ta = _ply_vertices_faces(a)
            vc, pc, tc = _ply_vertices_faces(c)
            assert np.array_equal(pa, pc) and np.array_equal(ta, tc), rel  # same topology and parts
            scale = json.loads((tmp_path / "cpp" / rel.replace(".skull.ply", ".json")).read_text()
                               )["faces"][0]["face_params"]["scale"][0]
            v = np.abs(va.astype(np.float64) - vc).max() / scale
            worst["skull_vertices_mm"] = max(worst["skull_vertices_mm"], float(v))
            assert v <= SCAN_TOL["skull_vertices_mm"], f"{rel}: skull vertices differ by {v:.3g} mm"
    print("largest C++ vs Python scan differences:", {k: f"{v:.2g}" for k, v in worst.items()})
    lines_py = [json.loads(x) for x in py.stdout.splitlines()]
    lines_cpp = [json.loads(x) for x in cpp.stdout.splitlines()]
    assert [_structure(x) for x in lines_py] == [_structure(x) for x in lines_cpp]


@pytest.mark.slow
def test_cli_render_scan_matches_python(built, tmp_path):
    """`--render both` on a face scan (turned and moved in its own frame): each CLI's views show its skull
    taken back to the head frame, and are pixel for pixel what overlay.skull_in_head_frame + render_view draw
    from that CLI's own mesh and face parameters. The two CLIs' skulls differ by the scan fit's drift (SCAN_TOL;
    not bitwise), so their pictures are compared for drawing the same skull: the same silhouette but for a few
    pixels along it."""
    import cranio
    from cranio.face import Face
    from cranio.overlay import render_view, skull_in_head_frame
    b = default_bundle()
    if b is None:
        pytest.skip("sdk/cranio/models/default not built yet")
    d = tmp_path / "in"
    write_scan_fixtures(b, d, kinds=("ply",))
    names = cranio.Predictor.from_bundle(str(b)).part_names
    pics = {}
    for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
        out = tmp_path / tag
        r = runner(["predict", d, "-o", out, "--bundle", b, "--format", "ply", "--render", "both", "-q"], cwd=tmp_path)
        assert r.returncode == 0, (tag, r.stderr)
        doc = json.loads((out / "face_model_topology.json").read_text())
        f = doc["faces"][0]
        assert f["outputs"]["render"] == {"front": "face_model_topology.skull_front.png",
                                          "side": "face_model_topology.skull_side.png"}, tag
        v, parts, tri = _ply_vertices_faces((out / f["outputs"]["skull"]).read_bytes())
        fp = {k: np.asarray(x, np.float32) for k, x in f["face_params"].items()}
        face = Face(None, None, None, None, None, fp, np.asarray(f["skull_coeffs"], np.float32),
                    cranio.Mesh(v, tri["i"], parts, names), None, skull_frame="scan")
        for view, rel in f["outputs"]["render"].items():
            px = cv2.cvtColor(_png_pixels(out / rel), cv2.COLOR_BGR2RGB)
            want = render_view(skull_in_head_frame(face), view)
            assert np.array_equal(px, want), f"{tag} {view}: {(px != want).any(axis=2).sum()} pixels differ"
            pics[tag, view] = (px != 255).any(axis=2)
    for view in ("front", "side"):
        a, c = pics["py", view], pics["cpp", view]
        assert a.mean() > 0.2, view
        print(f"--render {view} of a scan, C++ vs Python skull: silhouettes differ at {(a != c).sum()} of {a.size} px")
        assert (a != c).mean() < 0.01, f"{view}: silhouettes differ at {(a != c).sum()} pixels"


def test_cli_no_face_scans_match_python(built, tmp_path):
    """Scans with no face in them (random points, a sphere, collinear points): both CLIs exit 3 and name the
    reason ("no face found in scan: ..."), the same reason, and write no skull."""
    b = default_bundle()
    if b is None:
        pytest.skip("sdk/cranio/models/default not built yet")
    trimesh = pytest.importorskip("trimesh")
    import cranio
    d = tmp_path / "in"
    d.mkdir()
    rng = np.random.default_rng(0)
    s = trimesh.creation.icosphere(3, radius=95.0)
    cranio.Mesh(np.asarray(s.vertices), np.asarray(s.faces)).save(d / "ball.ply")
    for name, pts in (("cloud", rng.uniform(-150, 150, (3000, 3))),
                      ("line", np.outer(np.linspace(-100, 100, 400), [0.3, 0.5, 0.8]))):
        (d / f"{name}.ply").write_text("ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
                                       "property float z\nend_header\n" % len(pts)
                                       + "\n".join(" ".join(f"{x:.3f}" for x in p) for p in pts) + "\n")
    reasons = {}
    for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
        r = runner(["predict", d, "-o", tmp_path / f"out_{tag}", "--bundle", b], cwd=tmp_path)
        assert r.returncode == 3, (tag, r.stderr)
        assert not [f for f in files_under(tmp_path / f"out_{tag}") if ".skull." in f], tag
        for name in ("ball", "cloud", "line"):
            line = [x for x in r.stderr.splitlines() if f"{name}.ply:" in x and "no face found in scan: " in x]
            assert line, (tag, name, r.stderr)
            reasons.setdefault(name, {})[tag] = line[0].split("no face found in scan: ")[1].split(" (")[0]
    for name, by in reasons.items():
        assert by["py"] == by["cpp"], (name, by)


def test_cli_bad_scans_match_python(built, tmp_path):
    """Unreadable scans and failed fits: exit code 4 from both CLIs, each file reported, the others processed."""
    d = tmp_path / "in"
    d.mkdir()
    (d / "empty.stl").write_bytes(b"")
    (d / "tiny.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    (d / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (d / "oob.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    (d / "trunc.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                                  b"property float y\nproperty float z\nend_header\nabc")
    (d / "junk.stl").write_bytes(b"hello world")
    b = fixture_bundle()
    want = {"empty.stl": "file is empty", "tiny.obj": "scan has only 4 vertices", "nan.obj": "NaN or inf",
            "oob.obj": "face index out of range", "trunc.ply": "malformed PLY file", "junk.stl": "not an STL file"}
    for units, extra in (("mm", {}),):
        for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):
            r = runner(["predict", d, "-o", tmp_path / f"out_{tag}_{units}", "--bundle", b, "--scan-units", units,
                        "--json"], cwd=tmp_path)
            assert r.returncode == 4, (tag, r.stderr)
            for name, msg in {**want, **extra}.items():
                line = [x for x in r.stderr.splitlines() if f"{name}:" in x]
                assert line and msg in line[0], (tag, name, r.stderr)
            errors = [json.loads(x) for x in r.stdout.splitlines()]
            assert len(errors) == 6 and all(e["faces"] == [] and e["error"] for e in errors), tag
    for runner, tag in ((run_py, "py"), (run_cpp, "cpp")):  # an unknown unit is a usage error (issue #14)
        r = runner(["predict", d, "-o", tmp_path / f"out_{tag}_furlong", "--bundle", b, "--scan-units", "furlong"],
                   cwd=tmp_path)
        assert r.returncode == 2 and "--scan-units must be one of" in r.stderr, (tag, r.stderr)


def test_scan_reader_matches_python(built, tmp_path):
    """tools/mesh_read.cc against sdk/cranio/mesh.py read_mesh, exactly: the float32 vertex and uint32 face
    arrays Python's Mesh holds (what the fit receives), on files covering every reader path, including STL
    welding (numpy.unique's sorted order), OBJ fans and relative indices, PLY ascii/binary LE/BE with extra
    properties and quads; unreadable files are unreadable for both."""
    from cranio.errors import ScanError
    from cranio.mesh import Mesh, read_mesh
    import struct
    d = tmp_path / "parity"
    d.mkdir()
    rng = np.random.default_rng(4)
    v = rng.normal(0, 50, (60, 3))
    f = rng.integers(0, 60, (80, 3))
    m = Mesh(v, f)
    for fmt in ("ply", "stl", "obj"):
        m.save(d / f"written.{fmt}")
    quads = "\n".join(["v %r %r %r" % tuple(p) for p in v[:8].tolist()] +
                       ["f 1/1 2/2 3/3 4/4", "f -1 -2 -3 -4 -5", "f 5//1 6//1 7//1"]) + "\n"
    (d / "quads.obj").write_text(quads)
    (d / "cloud.obj").write_text("".join("v %.17g %.17g %.17g\n" % tuple(p) for p in v))
    for order in ("<", ">"):
        hdr = (f"ply\nformat binary_{'little' if order == '<' else 'big'}_endian 1.0\nelement vertex 60\n"
               "property double x\nproperty uchar red\nproperty float y\nproperty float z\n"
               "element face 80\nproperty list uchar int vertex_indices\nend_header\n").encode()
        body = b"".join(struct.pack(order + "dBff", *p[:1], 7, *p[1:]) for p in v.tolist())
        body += b"".join(struct.pack(order + "Biii", 3, *q) for q in f.tolist())
        (d / f"binary_{'le' if order == '<' else 'be'}.ply").write_bytes(hdr + body)
    asc = ["ply", "format ascii 1.0", "element vertex 60", "property float x", "property float y", "property float z",
           "element face 2", "property list uchar int vertex_indices", "end_header"]
    asc += ["%r %r %r" % tuple(p) for p in v.tolist()] + ["4 0 1 2 3", "3 4 5 6"]
    (d / "ascii.ply").write_text("\n".join(asc) + "\n")
    soup = np.round(v[f], 1)  # coinciding corners to weld, and -0.0 vs 0.0
    soup[0, 0] = [0.0, 1.0, 2.0]
    soup[1, 1] = [-0.0, 1.0, 2.0]
    stl = ["solid s"] + [" facet normal 0 0 0\n  outer loop\n" + "".join("   vertex %r %r %r\n" % tuple(p) for p in t)
                         + "  endloop\n endfacet" for t in soup.tolist()] + ["endsolid s"]
    (d / "soup_ascii.stl").write_text("\n".join(stl) + "\n")
    Mesh(soup.reshape(-1, 3), np.arange(len(soup) * 3).reshape(-1, 3)).save(d / "soup_binary.stl")
    (d / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\n"
                                b"end_header\n\x00")
    (d / "bad.obj").write_text("v 0 0 0\nv 1 1 1\nf 1 2 3\n")
    n_files = 0
    for p in sorted(d.iterdir()):
        try:
            mesh = read_mesh(p)
        except ScanError as e:
            (d / (p.name + ".error")).write_text(str(e))
        else:
            (d / (p.name + ".verts.f32")).write_bytes(mesh.vertices.astype("<f4").tobytes())
            (d / (p.name + ".faces.u32")).write_bytes(mesh.faces.astype("<u4").tobytes())
        n_files += 1
    env = dict(os.environ, CRANIO_MESH_PARITY_DIR=str(d), CRANIO_FIXTURE_BUNDLE=str(fixture_bundle()))
    r = subprocess.run([str(built / "cranio_tests"), "--gtest_filter=MeshRead.MatchesPythonReadMesh"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:]
    assert f"MeshRead parity: {n_files} files equal to Python's read_mesh" in r.stdout, r.stdout[-2000:]
    assert "SKIPPED" not in r.stdout


def test_cli_directory_skips_own_outputs(built, tmp_path):
    """Re-running with -o inside the input directory: both CLIs skip their own outputs (<name>.skull.*,
    <name>.overlay.png) when expanding the directory, so skull meshes are not fed back in as scans."""
    b = fixture_bundle()
    for tag, runner in (("py", run_py), ("cpp", run_cpp)):
        d = tmp_path / tag
        d.mkdir()
        cv2.imwrite(str(d / "face.png"), np.full((60, 80, 3), 120, np.uint8))
        for _ in range(2):
            r = runner(["predict", d, "-o", d, "--bundle", b, "--overlay", "--json", "-q"], cwd=tmp_path)
            assert r.returncode == 0, (tag, r.stderr)
            assert [json.loads(x)["input"] for x in r.stdout.splitlines()] == [str(d / "face.png")], (tag, r.stdout)
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
