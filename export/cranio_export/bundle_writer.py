"""Write a cranio model bundle (manifest schema v1, docs/contract.md) and check it.

A bundle is a directory with ``manifest.json``, the ONNX (or ORT-format) models and raw
little-endian arrays it names, and a NOTICE.txt with the licences and credit lines. The writer
reads each model's input/output names, dtypes and shapes from the model itself (an onnxruntime
session; nothing is run), hashes every file, and then validates the result: with the runtime loader
``cranio.bundle`` when it is importable, and always with the structural checks below.
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

SCHEMA = "cranio.bundle"
SCHEMA_VERSION = 1
PART_NAMES = ["cranium", "mandible", "upper_teeth", "lower_teeth"]
HEAD_FRAME = {"origin": "midpoint of porions", "x": "subject's left", "y": "superior", "z": "anterior",
              "reference_plane": "Frankfurt horizontal = y=0"}
DEFAULT_THRESHOLDS = {"detection_score": 0.5, "nms_iou": 0.3, "presence": 0.5}
ARRAY_DTYPES = {"uint8": ("u8", np.dtype("<u1")), "uint32": ("u32", np.dtype("<u4")),
                "float32": ("f32", np.dtype("<f4"))}
ORT_TYPES = {"tensor(float)": "float32", "tensor(uint8)": "uint8", "tensor(int64)": "int64",
             "tensor(int32)": "int32", "tensor(uint32)": "uint32", "tensor(float16)": "float16",
             "tensor(bool)": "bool"}
# Expected models and arrays of a complete bundle (docs/contract.md).
# The face decoder and the face mirror table are not shipped: no runtime stage uses them (the face model's
# own ONNX export, anatomy.face_model.export_face_decoder, stays available for users of the face mesh).
# landmarker_attention: the optional 478-point attention mesh, run instead of landmarker only when asked
# (refine_landmarks, as MediaPipe's); same contract as landmarker.
CONTRACT_MODELS = ("detector", "detector_full", "landmarker", "landmarker_attention", "face_fit",
                   "skull_regressor", "skull_decoder")
CONTRACT_ARRAYS = {"skull_faces": "uint32", "skull_parts": "uint8", "face_faces": "uint32",
                   "face_mean": "float32", "face_shape_basis": "float32", "face_expression_basis": "float32",
                   "face_jaw_weights": "float32", "jaw_hinge": "float32"}


class BundleError(ValueError):
    """A bundle problem; the message names the file and the problem."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def _dims(shape) -> list:
    return [d if isinstance(d, int) else (str(d) if d is not None else "?") for d in shape]


def model_io(path: Path) -> dict:
    """{'inputs': [...], 'outputs': [...]} as reported by an onnxruntime session on the file."""
    try:
        sess = _session(path)
    except Exception as e:  # noqa: BLE001 - report which file failed
        raise BundleError(f"{path.name}: onnxruntime cannot load the model: {e}") from e

    def spec(nodes):
        out = []
        for n in nodes:
            if n.type not in ORT_TYPES:
                raise BundleError(f"{path.name}: tensor '{n.name}' has unsupported type {n.type}")
            out.append({"name": n.name, "dtype": ORT_TYPES[n.type], "shape": _dims(n.shape)})
        return out

    return {"inputs": spec(sess.get_inputs()), "outputs": spec(sess.get_outputs())}


def write_bundle(out_dir: str | Path, *, models: dict[str, str | Path], arrays: dict[str, np.ndarray],
                 name: str, version: str, description: str, licenses: list[dict],
                 num_shape: int, num_expression: int, num_skull_coeffs: int = 50,
                 thresholds: dict | None = None, extra: dict | None = None, complete: bool = True,
                 extra_files: list | None = None, omitted: dict | None = None,
                 overwrite: bool = True) -> Path:
    """Write the bundle directory and return the manifest path.

    ``models``: manifest key -> source model file (.onnx or .ort), copied as ``<key><suffix>``.
    ``arrays``: manifest key -> array (dtype uint8, uint32 or float32), written raw little-endian as
    ``<key>.<u8|u32|f32>``. ``licenses``: entries with component, files, license, credit, url.
    ``complete``: with True every model and array of the contract must be present, except the optional
    ones named in ``omitted`` (key -> why), which the manifest records as ``omitted``.
    """
    out = Path(out_dir)
    from cranio.bundle import REQUIRED_MODELS  # the photo pipeline's models: never optional

    omitted = dict(omitted or {})
    bad = [k for k in omitted if k in REQUIRED_MODELS or k not in CONTRACT_MODELS or k in models]
    if bad:
        raise BundleError(f"{out}: only optional models that are not written can be omitted, not {bad}")
    if complete:
        missing = [k for k in CONTRACT_MODELS if k not in models and k not in omitted] + \
                  [k for k in CONTRACT_ARRAYS if k not in arrays]
        if missing:
            raise BundleError(f"{out}: a complete bundle needs {missing}; pass complete=False for a partial one")
    if out.exists():
        if not overwrite:
            raise BundleError(f"{out}: exists")
        for p in out.iterdir():  # only our own kinds of files; refuse to wipe anything else
            if p.is_dir() or p.suffix not in {".onnx", ".ort", ".json", ".u8", ".u32", ".f32", ".txt", ".config"}:
                raise BundleError(f"{out}: refusing to overwrite a directory holding {p.name}")
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)

    files: list[str] = []
    model_entries = {}
    for key, src in models.items():
        src = Path(src)
        if not src.is_file():
            raise BundleError(f"{src}: model file for '{key}' not found")
        dst = out / f"{key}{src.suffix}"
        shutil.copyfile(src, dst)
        model_entries[key] = {"file": dst.name, **model_io(dst)}
        files.append(dst.name)
    array_entries = {}
    for key, arr in arrays.items():
        arr = np.asarray(arr)
        dt = arr.dtype.name
        if dt not in ARRAY_DTYPES:
            raise BundleError(f"array '{key}': dtype {dt} not allowed (uint8, uint32, float32)")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise BundleError(f"array '{key}': contains NaN or inf")
        want = CONTRACT_ARRAYS.get(key)
        if want is not None and want != dt:
            raise BundleError(f"array '{key}': contract dtype is {want}, got {dt}")
        suffix, le = ARRAY_DTYPES[dt]
        dst = out / f"{key}.{suffix}"
        dst.write_bytes(np.ascontiguousarray(arr, dtype=le).tobytes(order="C"))
        array_entries[key] = {"file": dst.name, "dtype": dt, "shape": [int(s) for s in arr.shape]}
        files.append(dst.name)

    notice = out / "NOTICE.txt"
    notice.write_text(_notice(name, version, description, licenses), encoding="utf-8")
    files.append(notice.name)
    for src in map(Path, extra_files or []):  # e.g. required_operators.config
        if not src.is_file():
            raise BundleError(f"{src}: extra file not found")
        shutil.copyfile(src, out / src.name)
        files.append(src.name)

    skull_v = int(arrays["skull_parts"].shape[0]) if "skull_parts" in arrays else 0
    # the attention-mesh landmarker (478 points) says so, with where the iris points are
    lm_shape = next((t["shape"] for t in model_entries.get("landmarker", {}).get("outputs", [])
                     if t["name"] == "landmarks"), None)
    refined = lm_shape is not None and len(lm_shape) == 3 and lm_shape[1] == 478
    scheme = {"landmark_scheme": "mediapipe_attention_mesh_478", "num_landmarks": 478,
              "iris_ranges": {"right": [468, 473], "left": [473, 478]}} if refined else \
        {"landmark_scheme": "mediapipe_face_mesh_468"}
    manifest = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "name": name, "version": version,
        "description": description, "units": "mm", "head_frame": HEAD_FRAME, "camera_frame": "opencv",
        **scheme, "num_shape": int(num_shape),
        "num_expression": int(num_expression), "num_skull_coeffs": int(num_skull_coeffs),
        "num_skull_vertices": skull_v, "part_names": PART_NAMES,
        "thresholds": dict(thresholds or DEFAULT_THRESHOLDS), "complete": bool(complete),
        "files": [{"path": f, "sha256": sha256_file(out / f), "bytes": (out / f).stat().st_size} for f in sorted(files)],
        "models": model_entries, "arrays": array_entries, "licenses": licenses,
    }
    if omitted:
        manifest["omitted"] = omitted
    manifest.update(extra or {})
    mpath = out / "manifest.json"
    mpath.write_text(json.dumps(manifest, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    validate_bundle(out)
    return mpath


def _notice(name, version, description, licenses) -> str:
    lines = [f"cranio model bundle '{name}' {version}", "", description, "", "Licences and credit lines:", ""]
    for lic in licenses:
        lines.append(f"* {lic.get('component', '?')} ({', '.join(lic.get('files', []))})")
        lines.append(f"  licence: {lic.get('license', '?')}  {lic.get('url', '')}".rstrip())
        lines.append(f"  credit: {lic.get('credit', '')}")
        lines.append("")
    return "\n".join(lines)


def _runtime_validate(path: Path) -> str | None:
    """The runtime's own loader (cranio.bundle.Bundle.load + check_session_io) when importable."""
    try:
        from cranio import bundle as rt  # noqa: PLC0415
    except Exception:  # noqa: BLE001 - runtime package not importable in this environment
        return None
    if not hasattr(rt, "Bundle"):
        return None
    b = rt.Bundle.load(path)
    if hasattr(rt, "check_session_io"):
        for key, spec in b.models.items():
            rt.check_session_io(spec, _session(Path(path) / spec.file))
    return "cranio.bundle.Bundle.load + check_session_io"


def validate_bundle(path: str | Path, runtime: bool = True) -> dict:
    """Structural validation per the contract's loader rules; raises BundleError naming the file."""
    root = Path(path)
    mpath = root / "manifest.json"
    if not mpath.is_file():
        raise BundleError(f"{mpath}: manifest.json not found")
    try:
        m = json.loads(mpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"{mpath}: not valid JSON: {e}") from e
    if m.get("schema") != SCHEMA or m.get("schema_version") != SCHEMA_VERSION:
        raise BundleError(f"{mpath}: schema must be {SCHEMA} v{SCHEMA_VERSION}, got {m.get('schema')} "
                          f"v{m.get('schema_version')}")
    for key in ("name", "version", "units", "head_frame", "files", "models", "arrays", "licenses", "thresholds"):
        if key not in m:
            raise BundleError(f"{mpath}: missing key '{key}'")
    if m["units"] != "mm":
        raise BundleError(f"{mpath}: units must be mm")
    listed = {}
    for f in m["files"]:
        p = f.get("path", "")
        if not p or Path(p).is_absolute() or ".." in Path(p).parts or "\\" in p:
            raise BundleError(f"{mpath}: bad file path {p!r}")
        fp = root / p
        if not fp.is_file():
            raise BundleError(f"{p}: listed in manifest but missing")
        if fp.stat().st_size != f.get("bytes"):
            raise BundleError(f"{p}: size {fp.stat().st_size} != manifest {f.get('bytes')}")
        if sha256_file(fp) != f.get("sha256"):
            raise BundleError(f"{p}: SHA-256 mismatch")
        listed[p] = f
    for key, a in m["arrays"].items():
        if a.get("file") not in listed:
            raise BundleError(f"{a.get('file')}: array '{key}' not in files")
        if a.get("dtype") not in ARRAY_DTYPES:
            raise BundleError(f"{a['file']}: dtype {a.get('dtype')} not allowed")
        want = int(np.prod(a["shape"])) * ARRAY_DTYPES[a["dtype"]][1].itemsize
        if listed[a["file"]]["bytes"] != want:
            raise BundleError(f"{a['file']}: {listed[a['file']]['bytes']} bytes, shape {a['shape']} {a['dtype']} "
                              f"needs {want}")
    for key, md in m["models"].items():
        if md.get("file") not in listed:
            raise BundleError(f"{md.get('file')}: model '{key}' not in files")
        got = model_io(root / md["file"])
        for side in ("inputs", "outputs"):
            exp = md.get(side, [])
            if [t["name"] for t in exp] != [t["name"] for t in got[side]]:
                raise BundleError(f"{md['file']}: {side} names {[t['name'] for t in got[side]]} != manifest "
                                  f"{[t['name'] for t in exp]}")
            for e, g in zip(exp, got[side]):
                if e["dtype"] != g["dtype"]:
                    raise BundleError(f"{md['file']}: {side[:-1]} '{e['name']}' dtype {g['dtype']} != manifest {e['dtype']}")
                if len(e["shape"]) != len(g["shape"]) or any(
                        isinstance(a, int) and isinstance(b, int) and a != b for a, b in zip(e["shape"], g["shape"])):
                    raise BundleError(f"{md['file']}: {side[:-1]} '{e['name']}' shape {g['shape']} != manifest {e['shape']}")
    sp = m["arrays"].get("skull_parts")
    if sp and m.get("num_skull_vertices") != sp["shape"][0]:
        raise BundleError(f"{mpath}: num_skull_vertices {m.get('num_skull_vertices')} != skull_parts {sp['shape']}")
    used = None
    if runtime and m.get("complete", True):  # the runtime loader requires the photo pipeline's models
        used = _runtime_validate(root)
    return {"manifest": m, "runtime_loader": used}


def read_array(root: str | Path, manifest: dict, key: str) -> np.ndarray:
    a = manifest["arrays"][key]
    raw = (Path(root) / a["file"]).read_bytes()
    return np.frombuffer(raw, dtype=ARRAY_DTYPES[a["dtype"]][1]).reshape(a["shape"]).astype(a["dtype"])


def smoke_inputs(model: dict, n: int, rng: np.random.Generator) -> dict:
    """Plausible inputs for a model's declared inputs with batch ``n`` (for the dynamic-batch check)."""
    feeds = {}
    for t in model["inputs"]:
        name, shape = t["name"], t["shape"]
        if name == "image":
            feeds[name] = rng.integers(0, 256, size=(240, 320, 3), dtype=np.uint8)
        elif name == "score_threshold":
            feeds[name] = np.array([0.5], np.float32)
        elif name == "rois":
            roi = np.array([[0.6, 0.0, -20.0], [0.0, 0.6, -10.0]], np.float32)
            feeds[name] = np.repeat(roi[None], n, axis=0)
        elif name == "sex":
            feeds[name] = rng.choice(np.array([0.0, 0.5, 1.0], np.float32), size=(n, 1)).astype(np.float32)
        elif name == "landmarks":
            base = rng.uniform(100, 300, size=(1, shape[1], 3)).astype(np.float32)
            feeds[name] = base + rng.normal(0, 1, size=(n, shape[1], 3)).astype(np.float32)
        elif name == "jaw":
            feeds[name] = rng.uniform(0, 0.3, size=(n, 1)).astype(np.float32)
        else:
            dims = [n if not isinstance(d, int) else d for d in shape]
            feeds[name] = rng.normal(0, 1, size=dims).astype(t["dtype"])
    return feeds


def smoke_run(path: str | Path, batches=(1, 3)) -> dict:
    """Run every model of the bundle at each batch size; check output batch dims. Returns shapes."""
    root = Path(path)
    m = json.loads((root / "manifest.json").read_text())
    rng = np.random.default_rng(0)
    report = {}
    for key, md in m["models"].items():
        sess = _session(root / md["file"])
        for n in batches:
            outs = sess.run(None, smoke_inputs(md, n, rng))
            for spec, o in zip(md["outputs"], outs):
                if spec["shape"] and spec["shape"][0] == "N" and key not in ("detector", "detector_full") \
                        and o.shape[0] != n:
                    raise BundleError(f"{md['file']}: output '{spec['name']}' batch {o.shape[0]} != {n}")
                if o.dtype.kind == "f" and not np.all(np.isfinite(o)):
                    raise BundleError(f"{md['file']}: output '{spec['name']}' not finite at N={n}")
            report[(key, n)] = [tuple(o.shape) for o in outs]
    return report
