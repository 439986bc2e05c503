"""The browser runtime (sdk/web) in a real browser: Debian's headless Chromium runs the demo page on the
fixture photos; what the page computed must agree with the Python runtime on the same decoded pixels,
its pictures must show a skull, it must keep working offline, and bad bundles and files must get clear
errors. One browser session for the module (tests/web_support.py, sdk/web/test/run_demo.mjs).

Tolerances (docs/runtime_web.md): landmarks <= 1e-3 px and skull vertices <= 1e-3 mm; WASM kernels
differ from native ones in the last bits (measured: benchmarks/results/web_runtime.md).
"""
from __future__ import annotations

import base64
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import web_support

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(web_support.missing() is not None, reason=str(web_support.missing()))]

PHOTOS = sorted((Path(__file__).parent / "fixtures" / "photos").glob("*.png"))
BUNDLE = web_support.REPO / "sdk" / "cranio" / "models" / "default"
LANDMARK_TOL_PX = 1e-3
VERTEX_TOL_MM = 1e-3


def _f32(b64: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), "<f4")


def _bad_bundles(root: Path) -> dict:
    """Bundle copies served under EXTRA_PREFIX, each broken in one way, and the message expected for it."""
    cases = {}
    tampered = root / "tampered"
    shutil.copytree(BUNDLE, tampered)
    blob = bytearray((tampered / "skull_regressor.onnx").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (tampered / "skull_regressor.onnx").write_bytes(bytes(blob))
    cases["tampered"] = "skull_regressor.onnx: SHA-256 mismatch"
    incomplete = root / "incomplete"
    shutil.copytree(BUNDLE, incomplete)
    (incomplete / "skull_faces.u32").unlink()
    cases["incomplete"] = "skull_faces.u32: listed in the manifest but missing"
    schema = root / "schema"
    shutil.copytree(BUNDLE, schema)
    m = json.loads((schema / "manifest.json").read_text())
    m["schema_version"] = 99
    (schema / "manifest.json").write_text(json.dumps(m))
    cases["schema"] = "schema_version 99 is not supported"
    (root / "nothing").mkdir()
    cases["nothing"] = "manifest.json: missing"
    return cases


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    extra = tmp_path_factory.mktemp("bundles")
    expected = _bad_bundles(extra)
    not_image = extra / "not_an_image.png"
    not_image.write_bytes(b"this is not a PNG file\n" * 10)
    with web_support.serve(extra) as url:
        res = web_support.run_demo(url, PHOTOS, tmp_path_factory.mktemp("web"), offline=True,
                                   bad_bundles=[url + web_support.EXTRA_PREFIX.lstrip("/") + k + "/" for k in expected],
                                   bad_images=[not_image])
    res["expected_bundle_errors"] = list(expected.values())
    assert res["ready"]["state"] == "ready", f"demo page did not load: {res['ready']}\n" + "\n".join(res["console"])
    return res


def _python_faces(photo: Path):
    from cranio.image import load_image
    rgb = load_image(photo)
    return rgb, web_support.python_predictor().predict(rgb)


@pytest.mark.parametrize("photo", PHOTOS, ids=[p.stem for p in PHOTOS])
def test_browser_matches_python_runtime(page, photo):
    run = next(r for r in page["runs"] if Path(r["photo"]).name == photo.name)
    run["result"] = json.loads(run["result_json"])
    assert "error" not in run, run.get("error")
    rgb, faces = _python_faces(photo)
    # same decoded pixels on both sides (PNG decoding is lossless), else the comparison means nothing
    assert (run["width"], run["height"]) == (rgb.shape[1], rgb.shape[0])
    assert run["rgb_sha256"] == hashlib.sha256(rgb.tobytes()).hexdigest(), "browser and OpenCV decoded different pixels"
    assert run["backend"]["providers"] == ["wasm"]
    assert len(faces) >= 1, "the fixture photo should have a face"
    assert len(run["faces"]) == len(faces)
    for i, (py, web) in enumerate(zip(faces, run["faces"])):
        lm = _f32(web["landmarks"]).reshape(py.landmarks.shape)
        v = _f32(web["vertices"]).reshape(py.skull.vertices.shape)
        assert web["vertex_count"] == len(py.skull.vertices) == len(web_support.python_predictor().skull_parts)
        assert np.abs(lm - py.landmarks).max() <= LANDMARK_TOL_PX
        assert np.abs(v - py.skull.vertices).max() <= VERTEX_TOL_MM
        assert np.abs(_f32(web["box"]) - py.box).max() <= LANDMARK_TOL_PX
        assert np.abs(_f32(web["skull_coeffs"]) - py.skull_coeffs).max() <= 1e-4
        # the JSON result has the Python runtime's fields and numbers
        d, pd = run["result"]["faces"][i], py.to_dict()
        assert set(d) - {"outputs"} == set(pd), (sorted(d), sorted(pd))
        assert d["detector"] == pd["detector"] and d["recropped"] == pd["recropped"]
        assert abs(d["score"] - pd["score"]) <= 1e-4 and abs(d["presence"] - pd["presence"]) <= 1e-4
        for k, val in pd["face_params"].items():
            assert np.abs(np.array(d["face_params"][k]) - np.array(val)).max() <= 1e-3, k


def _glb(data: bytes):
    import struct
    magic, version, total = struct.unpack_from("<III", data)
    n_json, kind = struct.unpack_from("<II", data, 12)
    assert (magic, version, total, kind) == (0x46546C67, 2, len(data), 0x4E4F534A)
    doc = json.loads(data[20:20 + n_json])
    n_bin, kind = struct.unpack_from("<II", data, 20 + n_json)
    assert kind == 0x004E4942
    return doc, data[28 + n_json:28 + n_json + n_bin]


def test_downloads_match_the_python_writers(page, tmp_path):
    """GLB/PLY/OBJ written in the browser = cranio.mesh's files for the same vertices (JSON text aside)."""
    from cranio.mesh import Mesh, read_mesh
    run = page["runs"][0]
    p = web_support.python_predictor()
    verts = _f32(run["faces"][0]["vertices"]).reshape(-1, 3)
    mesh = Mesh(verts, p.skull_faces, p.skull_parts, p.part_names)
    files = {k: base64.b64decode(v) for k, v in run["files"].items()}
    assert files["ply"] == mesh.to_bytes("ply")
    (doc, binary), (want_doc, want_binary) = _glb(files["glb"]), _glb(mesh.to_bytes("glb"))
    assert binary == want_binary  # positions, normals, indices bit for bit
    assert doc["asset"].pop("generator") == "cranio-web" and want_doc["asset"].pop("generator") == "cranio"
    assert doc == want_doc
    (tmp_path / "web.obj").write_bytes(files["obj"])
    back = read_mesh(tmp_path / "web.obj")
    assert np.array_equal(back.vertices, verts) and len(back.faces) == len(p.skull_faces)
    # same lines as Python's .obj; numbers may be spelled differently but read back as the same float32
    web_lines, py_lines = files["obj"].decode().splitlines(), mesh.to_bytes("obj").decode().splitlines()
    assert len(web_lines) == len(py_lines)
    for a, b in zip(web_lines, py_lines):
        ta, tb = a.split(), b.split()
        if ta[:1] in (["v"], ["vn"]):
            assert ta[0] == tb[0] and np.array_equal(np.float32(ta[1:]), np.float32(tb[1:])), (a, b)
        else:
            assert a == b


def test_result_document_is_valid(page):
    from cranio.result_json import validate_result
    for run in page["runs"]:
        run["result"] = json.loads(run["result_json"])
        validate_result(run["result"])
        assert run["result"]["bundle"]["name"] == web_support.python_predictor().bundle.name


def _bone_pixels(img: np.ndarray) -> np.ndarray:
    """Pixels of the demo's bone colours (warm light grey, red >= green >= blue) in an RGB screenshot."""
    r, g, b = (img[..., k].astype(np.int32) for k in range(3))
    return (r >= g - 4) & (g >= b - 4) & (r > 90) & (r - b > 8)


def test_screenshot_shows_a_shaded_skull(page):
    import cv2
    run = page["runs"][0]
    shot = cv2.cvtColor(cv2.imread(run["viewer_png"]), cv2.COLOR_BGR2RGB)
    background = np.array([0x20, 0x24, 0x2b])
    drawn = np.abs(shot.astype(np.int32) - background).sum(axis=2) > 24
    bone = _bone_pixels(shot) & drawn
    assert 0.10 < drawn.mean() < 0.9, f"3D viewer: {drawn.mean():.1%} of the canvas drawn"
    assert bone.sum() > 0.8 * drawn.sum(), "3D viewer: the drawn pixels are not bone-coloured"
    lum = shot[bone].astype(np.float64).mean(axis=1)
    assert lum.std() > 12, f"3D viewer: flat colour (luminance std {lum.std():.1f}), no shading"
    ys, xs = np.nonzero(drawn)  # a skull is taller than wide, in the middle of the frontal view
    h, w = np.ptp(ys), np.ptp(xs)
    assert 1.0 < h / w < 1.6 and abs(xs.mean() / shot.shape[1] - 0.5) < 0.1


def test_overlay_draws_the_skull_on_the_face(page):
    import cv2
    run = page["runs"][0]
    box = json.loads(run["result_json"])["faces"][0]["box"]
    shot, bare = (cv2.imread(run[k]).astype(np.int32) for k in ("overlay_png", "photo_png"))
    assert shot.shape == bare.shape
    sx, sy = shot.shape[1] / run["width"], shot.shape[0] / run["height"]
    x0, y0, x1, y1 = (np.array(box) * [sx, sy, sx, sy]).astype(int)
    changed = np.abs(shot - bare).sum(axis=2) > 30
    assert changed[y0:y1, x0:x1].mean() > 0.6, "overlay: the face box is not covered by the skull"
    pad = x1 - x0  # the skull reaches beyond the face box (cranium above, ears aside), not much further
    near = np.zeros_like(changed)
    near[max(0, y0 - pad):y1 + pad, max(0, x0 - pad):x1 + pad] = True
    assert changed[near].sum() > 0.97 * changed.sum(), "overlay: pixels far from the face changed"


def test_works_offline_after_loading(page):
    assert page["offline_probe"].startswith("failed"), f"the network was not cut: {page['offline_probe']}"
    assert page["offline_ready"]["state"] == "ready", page["offline_ready"]
    again, first = page["offline_run"], page["runs"][0]
    assert "error" not in again, again.get("error")
    assert [f["vertices"] for f in again["faces"]] == [f["vertices"] for f in first["faces"]]


def test_bad_bundle_and_bad_image_get_clear_errors(page):
    for got, want in zip(page["bad_bundles"], page["expected_bundle_errors"]):
        assert got["state"] == "error" and want in got["error"], (got, want)
    (bad,) = page["bad_images"]
    assert bad["state"] == "error" and "cannot decode this file as an image" in bad["error"], bad


def test_api_errors_name_the_problem(page):
    e = page["api_errors"]
    assert e["null_image"].startswith("ImageError: image: no image given")
    assert e["number_image"].startswith("ImageError: image: unsupported image input")
    assert e["short_pixels"].startswith("ImageError: image: 5 bytes do not make a 2x2 image")
    assert e["float_pixels"].startswith("ImageError: image: raw pixels must be a Uint8Array")
    assert e["empty_canvas"].startswith("ImageError: image: image has no pixels (0x0)")
    assert e["empty_blob"].startswith("ImageError: image: file is empty")
    assert e["bad_option"].startswith("OptionsError: maxFaces must be an integer >= 1, or 0 for all faces, got -1")
    assert e["unknown_option"].startswith("OptionsError: unknown option 'max_faces'")
    assert e["webgpu"].startswith("CranioError: backend 'webgpu' asked for, but this browser offers no WebGPU adapter")
    assert e["blank_faces"] == 0
