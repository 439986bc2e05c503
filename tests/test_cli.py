"""The ``cranio`` CLI end to end on the test-fixture bundle (in-process, plus one real subprocess)."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh

from cranio.cli import main
from cranio.result_json import validate_result

import bundle_fixtures as bf


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory):
    return str(bf.build_fixture_bundle(tmp_path_factory.mktemp("b") / "bundle"))


def _png(path, img):
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
    path.write_bytes(buf.tobytes())
    return path


@pytest.fixture
def photos(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    _png(d / "alice.png", bf.face_image())
    _png(d / "bob.png", bf.face_image(400, 300))
    return d


def test_predict_directory_writes_mesh_and_json(bundle_dir, photos, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["predict", str(photos), "-o", str(out), "--bundle", bundle_dir, "--format", "ply", "--json"])
    assert rc == 0
    for name in ("alice", "bob"):
        doc = json.loads((out / f"{name}.json").read_text())
        validate_result(doc)
        assert doc["faces"][0]["outputs"]["skull"] == f"{name}.skull.ply"
        tm = trimesh.load(out / f"{name}.skull.ply", process=False)
        assert len(tm.faces) == len(bf.skull_template()[1])
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [os.path.basename(d["input"]) for d in lines] == ["alice.png", "bob.png"]


@pytest.mark.parametrize("fmt", ["obj", "stl", "glb"])
def test_formats_parts_overlay(bundle_dir, photos, tmp_path, fmt):
    out = tmp_path / "out"
    rc = main(["predict", str(photos / "alice.png"), "-o", str(out), "--bundle", bundle_dir, "--format", fmt,
               "--parts", "--overlay", "-q"])
    assert rc == 0
    doc = json.loads((out / "alice.json").read_text())
    parts = doc["faces"][0]["outputs"]["parts"]
    assert set(parts) == set(bf.PART_NAMES)
    for p in [doc["faces"][0]["outputs"]["skull"], *parts.values()]:
        assert (out / p).stat().st_size > 0
    overlay = cv2.imread(str(out / doc["outputs"]["overlay"]))
    src = cv2.imread(str(photos / "alice.png"))
    assert overlay.shape == src.shape and np.abs(overlay.astype(int) - src).sum() > 0


def test_all_faces_gets_per_face_suffix(bundle_dir, photos, tmp_path):
    out = tmp_path / "out"
    assert main(["predict", str(photos / "alice.png"), "-o", str(out), "--bundle", bundle_dir, "--all-faces", "-q"]) == 0
    doc = json.loads((out / "alice.json").read_text())
    assert len(doc["faces"]) == 3
    assert [f["outputs"]["skull"] for f in doc["faces"]] == [f"alice.face{i}.skull.obj" for i in range(3)]
    assert main(["predict", str(photos / "alice.png"), "-o", str(out), "--bundle", bundle_dir, "--max-faces", "2",
                 "-q"]) == 0
    assert len(json.loads((out / "alice.json").read_text())["faces"]) == 2


def test_exit_code_3_for_no_face_and_4_for_unreadable(bundle_dir, photos, tmp_path, capsys):
    _png(photos / "black.png", np.zeros((100, 100, 3), np.uint8))
    out = tmp_path / "out"
    assert main(["predict", str(photos), "-o", str(out), "--bundle", bundle_dir]) == 3
    assert json.loads((out / "black.json").read_text())["faces"] == []
    assert (out / "alice.skull.obj").exists()
    (photos / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 definitely truncated")
    (photos / "empty.png").write_bytes(b"")
    rc = main(["predict", str(photos), str(tmp_path / "missing.jpg"), "-o", str(out), "--bundle", bundle_dir])
    assert rc == 4
    err = capsys.readouterr().err
    assert "broken.jpg" in err and "truncated" in err
    assert "empty.png" in err and "empty" in err
    assert "missing.jpg" in err and "not found" in err
    assert (out / "bob.json").exists()  # kept going past the bad files


def test_never_overwrites_inputs(bundle_dir, tmp_path, capsys):
    d = tmp_path / "in"
    d.mkdir()
    _png(d / "photo.png", bf.face_image())
    scan = d / "photo.skull.obj"  # an input (a scan) that photo.png's mesh output would land on
    scan.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    rc = main(["predict", str(d / "photo.png"), str(scan), "-o", str(d), "--bundle", bundle_dir])
    assert rc == 2
    assert "would overwrite an input" in capsys.readouterr().err
    assert scan.read_text().startswith("v 0 0 0")
    scan.unlink()
    # writing next to the inputs is fine when nothing collides
    assert main(["predict", str(d / "photo.png"), "-o", str(d), "--bundle", bundle_dir, "-q", "--overlay"]) == 0
    assert (d / "photo.png").exists() and (d / "photo.skull.obj").exists()
    # a re-run on the directory does not feed our own outputs (skull mesh, overlay) back in as inputs
    capsys.readouterr()
    assert main(["predict", str(d), "-o", str(d), "--bundle", bundle_dir, "--json", "-q"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [json.loads(x)["input"] for x in lines] == [str(d / "photo.png")]


def test_output_name_collisions_resolved(bundle_dir, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(); b.mkdir()
    img = bf.face_image()
    _png(a / "face.png", img)
    _png(b / "face.png", img)
    cv2.imwrite(str(a / "face.jpg"), img[:, :, ::-1])
    out = tmp_path / "out"
    assert main(["predict", str(a), str(b), "-o", str(out), "--bundle", bundle_dir, "-q"]) == 0
    names = sorted(p.name for p in out.glob("*.json"))
    assert names == ["face.jpg.json", "face.png-2.json", "face.png.json"]
    inputs = {json.loads((out / n).read_text())["input"] for n in names}
    assert len(inputs) == 3


def test_usage_errors_exit_2(bundle_dir, photos, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["predict", str(photos)])  # no -o
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["predict", str(photos), "-o", str(tmp_path), "--format", "fbx"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["predict", str(photos), "-o", str(tmp_path), "--all-faces", "--max-faces", "2"])
    assert e.value.code == 2
    assert main(["predict", str(photos), "-o", str(tmp_path / "o"), "--max-faces", "0", "--bundle", bundle_dir]) == 2
    assert main(["predict", str(photos), "-o", str(tmp_path / "o"), "--bundle", str(tmp_path / "nobundle")]) == 2
    assert "bundle not found" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["predict", str(photos), "-o", str(f), "--bundle", bundle_dir]) == 2


def test_tampered_bundle_exit_2_names_file(bundle_dir, photos, tmp_path, capsys):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(bundle_dir, bad)
    p = bad / "skull_decoder.onnx"
    p.write_bytes(p.read_bytes()[:-1] + b"\x00")
    assert main(["predict", str(photos), "-o", str(tmp_path / "o"), "--bundle", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "skull_decoder.onnx" in err and "SHA-256" in err
    assert main(["info", "--bundle", str(bad)]) == 2


def test_info(bundle_dir, capsys):
    assert main(["info", "--bundle", bundle_dir]) == 0
    out = capsys.readouterr().out
    assert "test-fixture" in out and "SHA-256 and byte counts: ok" in out and "skull_decoder" in out
    assert "Apache-2.0" in out
    assert main(["info", "--bundle", bundle_dir, "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["checksums"] == "ok" and d["models"]["landmarker"]["inputs"][1]["name"] == "rois"


def test_bench(bundle_dir, capsys):
    img = str(bf.build_fixture_bundle.__globals__["Path"](bundle_dir).parent / "bench.png")
    _png(bf.build_fixture_bundle.__globals__["Path"](img), bf.face_image())
    assert main(["bench", "--bundle", bundle_dir, "--image", img, "--runs", "5", "--warmup", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["stages_ms"]) >= {"detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder"}
    assert r["stages_ms"]["detector"]["p50"] <= r["stages_ms"]["detector"]["p90"]
    assert r["cold_start_ms"] > 0 and r["peak_rss_mb"] > 10 and r["image"]["faces"] == 1
    assert main(["bench", "--bundle", bundle_dir, "--image", img, "--runs", "3"]) == 0
    assert "p50" in capsys.readouterr().out


def test_bench_session_cache(bundle_dir, tmp_path, capsys):
    """cranio bench --session-cache DIR: the cold start through the session cache (written, then read)."""
    img = tmp_path / "bench.png"
    _png(img, bf.face_image())
    cache = tmp_path / "cache"
    for _ in range(2):
        assert main(["bench", "--bundle", bundle_dir, "--image", str(img), "--runs", "2", "--warmup", "0",
                     "--session-cache", str(cache), "--json"]) == 0
        r = json.loads(capsys.readouterr().out)
        assert r["session_cache"] == str(cache) and r["image"]["faces"] == 1
    assert sorted(p.suffix for p in cache.iterdir() if p.name.startswith("detector-")) == [".onnx", ".sha256"]


def test_console_script_subprocess(bundle_dir, photos, tmp_path):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "cranio.cli", "predict", str(photos / "alice.png"), "-o", str(out),
                        "--bundle", bundle_dir], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "[1/1] alice.png: 1 face" in r.stderr
    assert (out / "alice.skull.obj").exists()


def test_result_json_indented_text_is_json_dumps_text(bundle_dir, photos, tmp_path):
    """result_json.dumps(doc, indent) formats the plain types itself (json.dumps' pure-Python indent
    encoder is 2.5 ms a result): the text must be json.dumps' byte for byte (the C++ CLI's nlohmann
    text is compared by value: tests/cpp_support.py assert_same_json), and what it does not handle -- NaN, numpy scalars, non-string keys -- must end in
    json.dumps' own result or error."""
    from cranio.result_json import dumps

    out = tmp_path / "out"
    assert main(["predict", str(photos), "-o", str(out), "--bundle", str(bundle_dir), "-q"]) in (0, 3)
    docs = [json.loads(p.read_text("utf-8")) for p in sorted(out.glob("*.json"))]
    assert docs and any(d["faces"] for d in docs)
    odd = {"s": "é \"q\" \\ \n\t\x01 \u2028 \U0001F600", "ints": [0, -1, 2 ** 70], "b": [True, False, None],
           "f": [0.0, -0.0, 1e-300, 1e16, 5e-324, 1.5, -2.25], "nested": [[], {}, [[1.0, 2], [3.0]], [[0.5, 1.5]]],
           "t": (1.0, "x"), "e": {}, "l": [], "mix": [1.0, 1], "rows": [[1.0, 2.0], [], [3.0]], "": "empty key"}
    for d in [*docs, odd]:
        for indent in (1, 2, 0):
            assert dumps(d, indent) == json.dumps(d, indent=indent, allow_nan=False, ensure_ascii=False)
    for bad in ({"x": [1.0, float("nan")]}, {"x": [[float("inf")]]}, {"x": float("-inf")}):
        with pytest.raises(ValueError, match="Out of range float"):
            dumps(bad, 1)
    assert dumps({1: [np.float64(2.5)]}, 1) == json.dumps({1: [2.5]}, indent=1)  # np.float64 is a float subclass
    with pytest.raises(TypeError, match="float32"):
        dumps({"x": np.float32(1)}, 1)
