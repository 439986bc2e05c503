"""C++ runtime (cpp_runtime/): gtest units via ctest, and cranio-cli against the Python CLI.

Parity: on the same PNG fixtures and bundle, both CLIs must write the same files byte for byte (meshes,
per-input JSON with float32 values printed as Python reprs) and print the same --json lines; landmarks,
face parameters, skull coefficients and vertices are additionally compared as float32 arrays so a
failure says which quantity drifted. Exit codes must agree on no-face, unreadable and usage cases.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from cpp_support import REPO, build, default_bundle, files_under, fixture_bundle, run_cpp, run_py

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
    rec = np.frombuffer(body, dtype=[("xyz", "<f4", (3,)), ("part", "u1")], count=nv)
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
        assert a == c, f"{rel} differs between the Python and C++ CLIs"
    assert py.stdout.splitlines() == cpp.stdout.splitlines()
    docs = [json.loads(line) for line in cpp.stdout.splitlines()]
    assert docs and all(d["schema"] == "cranio.result" for d in docs)
    if bundle == "default":
        assert sum(len(d["faces"]) for d in docs) >= 5, "the real models should find the photo faces"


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
        assert (tmp_path / "py" / rel).read_bytes() == (tmp_path / "cpp" / rel).read_bytes(), rel


@pytest.mark.parametrize("bundle", _bundles())
def test_info_json_matches_python(bundle, built, tmp_path):
    b = _bundle(bundle)
    py = run_py(["info", "--bundle", b, "--json"], cwd=tmp_path)
    cpp = run_cpp(["info", "--bundle", b, "--json"], cwd=tmp_path)
    assert py.returncode == cpp.returncode == 0, (py.stderr, cpp.stderr)
    assert cpp.stdout == py.stdout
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
    x2 downscale path). The PNG files themselves are not compared: zlib/libpng settings differ."""
    b = _bundle(bundle)
    args = ["predict", images, "--bundle", b, "--overlay", "--overlay-mode", mode, "--all-faces", "--json", "-q"]
    py = run_py([*args, "-o", tmp_path / "py"], cwd=tmp_path)
    cpp = run_cpp([*args, "-o", tmp_path / "cpp"], cwd=tmp_path)
    assert py.returncode == cpp.returncode, (py.stderr, cpp.stderr)
    assert py.returncode in (0, 3), py.stderr
    assert files_under(tmp_path / "py") == files_under(tmp_path / "cpp")
    overlays = [rel for rel in files_under(tmp_path / "py") if rel.endswith(".overlay.png")]
    assert len(overlays) == len([p for p in images.iterdir() if p.suffix == ".png"])
    for rel in files_under(tmp_path / "py"):
        a, c = tmp_path / "py" / rel, tmp_path / "cpp" / rel
        if rel.endswith(".overlay.png"):
            pa, pc = _png_pixels(a), _png_pixels(c)
            assert pa.shape == pc.shape, rel
            diff = np.abs(pa.astype(int) - pc.astype(int)).max(axis=2)
            assert (diff > 0).sum() == 0, f"{rel}: {(diff > 0).sum()} pixels differ (max {diff.max()})"
        else:
            assert a.read_bytes() == c.read_bytes(), f"{rel} differs between the Python and C++ CLIs"
    assert py.stdout.splitlines() == cpp.stdout.splitlines()
    docs = [json.loads(line) for line in cpp.stdout.splitlines()]
    assert all(d["outputs"]["overlay"] == Path(d["input"]).stem + ".overlay.png" for d in docs)
    # the overlay really draws: a photo with a face differs from its input where the skull projects
    with_face = [d for d in docs if d["faces"]]
    assert with_face
    src = cv2.imread(with_face[0]["input"], cv2.IMREAD_COLOR)
    drawn = _png_pixels(tmp_path / "cpp" / with_face[0]["outputs"]["overlay"])
    assert src.shape == drawn.shape
    assert (np.abs(drawn.astype(int) - src).max(axis=2) > 0).mean() > 0.002, with_face[0]["input"]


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
    assert (tmp_path / "face.overlay.png").read_bytes() == face.read_bytes()
