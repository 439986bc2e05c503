"""Model bundle: a directory (or a .zip of one) with ``manifest.json`` and the files it names.

Loading validates everything the contract (docs/contract.md, "manifest.json (schema version 1)") asks
for before any model runs: schema, safe relative paths, byte counts, SHA-256, array dtypes/shapes/byte
lengths, and (when sessions are opened) every model's input/output names, dtypes and fixed dims against
what ONNX Runtime reports. Each file is read once; the bytes that were checksummed are the bytes that
are used, so a file swapped after validation cannot slip in. Nothing is executed or unpickled.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import json
import math
import os
import re
import zipfile
import zlib
from pathlib import Path, PurePosixPath
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .errors import BundleError
from .fsio import read_regular_file

SCHEMA = "cranio.bundle"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
#: dtypes allowed for raw arrays and model tensors (contract).
DTYPES = {"uint8": np.uint8, "uint32": np.uint32, "float32": np.float32}
_ORT_TYPES = {"tensor(uint8)": "uint8", "tensor(uint32)": "uint32", "tensor(float)": "float32",
              "tensor(int64)": "int64", "tensor(int32)": "int32", "tensor(double)": "float64",
              "tensor(float16)": "float16", "tensor(bool)": "bool"}
#: models and arrays the photo pipeline needs; other keys (detector_full, landmarker_attention, face arrays) are optional;
#: older bundles' face_decoder and face_flip are accepted and ignored.
REQUIRED_MODELS = ("detector", "landmarker", "face_fit", "skull_regressor", "skull_decoder")
REQUIRED_ARRAYS = ("skull_faces", "skull_parts")
#: optional per-vertex SD of the predicted skull (mm, per axis), both or neither (docs/bundle.md)
SKULL_SD_ARRAYS = ("skull_sd_reg_mm", "skull_sd_fit_mm")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
#: no single bundle file may be larger than this (guards zip bombs and runaway manifests).
MAX_FILE_BYTES = 1 << 30
#: nor all of them together (a zip of a few MB could otherwise inflate to many GB)
MAX_BUNDLE_BYTES = 1 << 30
#: JSON nesting limit of the manifest (as cranio-cli; the real manifest nests 5 deep)
MAX_JSON_DEPTH = 64
#: array and tensor dimensions must stay below this (a [2^70] shape is refused, not overflowed)
MAX_DIM = (1 << 31) - 1

PathLike = Union[str, os.PathLike]


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One model input or output as the manifest declares it; string dims are symbolic (dynamic)."""

    name: str
    dtype: str
    shape: Tuple[Union[int, str], ...]

    def to_dict(self) -> Dict[str, Any]:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    key: str
    file: str
    inputs: Tuple[TensorSpec, ...]
    outputs: Tuple[TensorSpec, ...]


@dataclasses.dataclass(frozen=True)
class FileEntry:
    path: str
    sha256: str
    bytes: int


def _fail(where: str, problem: str) -> BundleError:
    return BundleError(f"{where}: {problem}")


def _entry_file(where: str, spec: Any, fields: str, files: Dict[str, "FileEntry"]) -> str:
    """A models./arrays. entry's file: the entry is an object and its file is listed (checksummed)."""
    if not isinstance(spec, dict):
        raise _fail(where, f"must be an object {fields}")
    rel = _check_rel_path(where + ".file", spec.get("file"))
    if rel not in files:
        raise _fail(where, f"file {rel!r} is not listed in 'files' (so it is not checksummed)")
    return rel


def _check_rel_path(where: str, p: Any) -> str:
    """Manifest paths are relative POSIX paths without '..', absolute parts, drive letters or backslashes."""
    if not isinstance(p, str) or not p:
        raise _fail(where, f"path must be a non-empty string, got {p!r}")
    if "\\" in p or "\x00" in p or p.startswith("/") or re.match(r"^[A-Za-z]:", p):
        raise _fail(where, f"unsafe path {p!r} (must be relative, '/'-separated, no drive or backslash)")
    parts = p.split("/")  # not PurePosixPath: it silently drops '.' and empty components
    if any(part in ("..", ".", "") for part in parts):
        raise _fail(where, f"unsafe path {p!r} (no '.', '..' or empty components allowed)")
    return p


class _DirSource:
    def __init__(self, root: Path):
        self.root = root
        self.label = str(root)

    def read(self, rel: str, limit: int) -> Optional[bytes]:
        path = self.root.joinpath(*PurePosixPath(rel).parts)
        # Refuse symlinks that leave the bundle directory.
        try:
            real = path.resolve(strict=True)
        except (FileNotFoundError, OSError):
            return None
        root_real = self.root.resolve()
        if root_real != real and root_real not in real.parents:
            raise _fail(rel, f"resolves outside the bundle directory ({real})")
        if not real.is_file():
            raise _fail(rel, "is not a regular file")
        size = real.stat().st_size
        if size > limit:
            raise _fail(rel, f"is {size} bytes, more than expected ({limit})")
        return read_regular_file(real, limit, BundleError)  # bounded even if the file grows meanwhile


class _ZipSource:
    def __init__(self, path: Path):
        self.label = str(path)
        try:
            self.zf = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
            # ValueError: e.g. a UTF-8-flagged entry name that is not UTF-8
            raise _fail(str(path), f"not a readable zip archive ({e})") from None
        names = [n for n in self.zf.namelist() if not n.endswith("/")]
        if MANIFEST in names:
            self.prefix = ""
        else:
            # "a .zip of one" directory: accept exactly one top-level folder holding manifest.json.
            cands = [n for n in names if n.count("/") == 1 and n.endswith("/" + MANIFEST)]
            if len(cands) != 1:
                raise _fail(str(path), f"no {MANIFEST} at the top level or in a single top-level folder")
            self.prefix = cands[0][: -len(MANIFEST)]
        self.names = set(names)
        total = sum(i.file_size for i in self.zf.infolist())
        if total > MAX_BUNDLE_BYTES:  # the sizes the zip declares; reads below never go past them
            raise _fail(str(path), f"the zip's entries add up to {total} bytes uncompressed, more than the "
                                   f"total limit of {MAX_BUNDLE_BYTES}")

    def read(self, rel: str, limit: int) -> Optional[bytes]:
        name = self.prefix + rel
        if name not in self.names:
            return None
        info = self.zf.getinfo(name)
        if info.file_size > limit:
            raise _fail(rel, f"is {info.file_size} bytes in the zip, more than expected ({limit})")
        try:
            with self.zf.open(info) as f:
                data = f.read(limit + 1)
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError, NotImplementedError) as e:
            raise _fail(rel, f"cannot be read from the zip ({e})") from None
        if len(data) > limit:
            raise _fail(rel, f"decompresses to more than {limit} bytes")
        return data


def _tensor_specs(where: str, items: Any) -> Tuple[TensorSpec, ...]:
    if not isinstance(items, list) or not items:
        raise _fail(where, "must be a non-empty list of {name, dtype, shape}")
    out = []
    for i, t in enumerate(items):
        w = f"{where}[{i}]"
        if not isinstance(t, dict):
            raise _fail(w, f"must be an object, got {t!r}")
        name, dtype, shape = t.get("name"), t.get("dtype"), t.get("shape")
        if not isinstance(name, str) or not name:
            raise _fail(w, f"name must be a non-empty string, got {name!r}")
        if dtype not in DTYPES:
            raise _fail(w, f"dtype {dtype!r} of {name!r} is not one of {sorted(DTYPES)}")
        if not isinstance(shape, list) or not all(
            (isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_DIM) or (isinstance(d, str) and d)
            for d in shape
        ):
            raise _fail(w, f"shape of {name!r} must be a list of ints in [0, {MAX_DIM}] or symbolic names, "
                           f"got {_short(shape)}")
        out.append(TensorSpec(name, dtype, tuple(shape)))
    names = [t.name for t in out]
    if len(set(names)) != len(names):
        raise _fail(where, f"duplicate tensor names {names}")
    return tuple(out)


class Bundle:
    """A validated model bundle. Use :meth:`load` or :meth:`default`."""

    def __init__(self, source_label: str, manifest: Dict[str, Any], files: Dict[str, FileEntry],
                 models: Dict[str, ModelSpec], arrays: Dict[str, np.ndarray], blobs: Dict[str, bytes]):
        self.source = source_label
        self.manifest = manifest
        self.files = files
        self.models = models
        self.arrays = arrays
        self._blobs = blobs  # verified model bytes, by manifest model key

    # -- convenience views of the manifest -------------------------------------------------------
    @property
    def name(self) -> str:
        return self.manifest["name"]

    @property
    def version(self) -> str:
        return self.manifest["version"]

    @property
    def thresholds(self) -> Dict[str, float]:
        return dict(self.manifest.get("thresholds", {}))

    @property
    def part_names(self) -> List[str]:
        return list(self.manifest["part_names"])

    @property
    def licenses(self) -> List[Dict[str, Any]]:
        return list(self.manifest.get("licenses", []))

    def model_bytes(self, key: str) -> bytes:
        if key not in self._blobs:
            raise BundleError(f"{self.source}: bundle has no model {key!r} (has {sorted(self._blobs)})")
        return self._blobs[key]

    def __repr__(self) -> str:
        return f"Bundle({self.name!r} {self.version}, {len(self.models)} models, from {self.source})"

    # -- loading -----------------------------------------------------------------------------------
    @classmethod
    def default_path(cls) -> Path:
        """The embedded default bundle (package data under cranio/models/default)."""
        return cls.packaged_path("default")

    @classmethod
    def packaged_path(cls, name: str) -> Path:
        """Where the embedded bundle ``name`` (e.g. "default", "mobile") lives in the package."""
        return Path(str(importlib.resources.files("cranio") / "models" / name))

    @classmethod
    def packaged(cls) -> List[str]:
        """Names of the bundles shipped inside the package."""
        root = Path(str(importlib.resources.files("cranio") / "models"))
        return sorted(p.name for p in root.iterdir() if (p / MANIFEST).is_file()) if root.is_dir() else []

    @classmethod
    def default(cls) -> "Bundle":
        path = cls.default_path()
        if not (path / MANIFEST).is_file():
            raise BundleError(
                f"{path}: the embedded default bundle is missing ({MANIFEST} not found); "
                "reinstall cranio or pass a bundle path")
        return cls.load(path)

    @classmethod
    def load(cls, path: Optional[PathLike] = None) -> "Bundle":
        """Load and validate a bundle directory or .zip. ``None`` = the embedded default bundle; a bare
        name such as ``"mobile"`` that is not an existing path = that embedded bundle."""
        if path is None:
            return cls.default()
        p = Path(path)
        if not p.exists() and isinstance(path, str) and re.fullmatch(r"[A-Za-z0-9_.-]+", path) \
                and (cls.packaged_path(path) / MANIFEST).is_file():
            p = cls.packaged_path(path)
        if not p.exists():
            raise BundleError(f"{p}: bundle not found (expected a directory or a .zip with {MANIFEST})")
        if p.is_dir():
            src: Any = _DirSource(p)
        elif p.is_file() and (p.suffix.lower() == ".zip" or zipfile.is_zipfile(p)):
            src = _ZipSource(p)
        elif p.is_file() and p.name == MANIFEST:
            src = _DirSource(p.parent)
        else:
            raise BundleError(f"{p}: not a bundle (expected a directory or a .zip with {MANIFEST})")
        return cls._from_source(src)

    @classmethod
    def _from_source(cls, src: Any) -> "Bundle":
        raw = src.read(MANIFEST, 16 << 20)
        if raw is None:
            raise _fail(os.path.join(src.label, MANIFEST), "missing")
        try:
            text = raw.decode("utf-8-sig")  # a byte-order mark is accepted, as nlohmann::json does
        except UnicodeDecodeError as e:
            raise _fail(MANIFEST, f"not valid UTF-8 JSON ({e})") from None
        depth = json_depth(text)
        if depth > MAX_JSON_DEPTH:
            raise _fail(MANIFEST, f"nested {depth} levels deep, more than the limit of {MAX_JSON_DEPTH}")
        try:
            m = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as e:
            raise _fail(MANIFEST, f"not valid UTF-8 JSON ({e})") from None
        if not isinstance(m, dict):
            raise _fail(MANIFEST, "must be a JSON object")
        if m.get("schema") != SCHEMA:
            raise _fail(MANIFEST, f"schema is {m.get('schema')!r}, expected {SCHEMA!r}")
        if m.get("schema_version") != SCHEMA_VERSION or isinstance(m.get("schema_version"), bool):
            raise _fail(MANIFEST, f"schema_version {m.get('schema_version')!r} is not supported "
                                  f"(this runtime reads version {SCHEMA_VERSION})")
        for key, typ in (("name", str), ("version", str), ("files", list), ("models", dict), ("arrays", dict),
                         ("part_names", list)):
            if not isinstance(m.get(key), typ):
                raise _fail(MANIFEST, f"'{key}' is missing or not a {typ.__name__}")
        if m.get("units", "mm") != "mm":
            raise _fail(MANIFEST, f"units {m.get('units')!r} unsupported (mm expected)")
        th = m.get("thresholds", {})
        if not isinstance(th, dict) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= 1
                for v in th.values()):
            raise _fail(MANIFEST, f"thresholds must map names to numbers in [0, 1], got {th!r}")
        if not all(isinstance(n, str) and n for n in m["part_names"]) or not m["part_names"]:
            raise _fail(MANIFEST, f"part_names must be a non-empty list of strings, got {m['part_names']!r}")

        # files: safe paths, unique, byte counts and SHA-256 verified on the bytes we keep.
        files: Dict[str, FileEntry] = {}
        data: Dict[str, bytes] = {}
        declared = sum(f["bytes"] for f in m["files"] if isinstance(f, dict) and isinstance(f.get("bytes"), int)
                       and not isinstance(f.get("bytes"), bool) and f["bytes"] > 0)
        if declared > MAX_BUNDLE_BYTES:  # before reading anything
            raise _fail(MANIFEST, f"files add up to {declared} bytes, more than the total limit of {MAX_BUNDLE_BYTES}")
        for i, f in enumerate(m["files"]):
            w = f"{MANIFEST} files[{i}]"
            if not isinstance(f, dict):
                raise _fail(w, "must be an object {path, sha256, bytes}")
            rel = _check_rel_path(w, f.get("path"))
            if rel == MANIFEST:
                raise _fail(w, "manifest.json cannot list itself")
            if rel in files:
                raise _fail(w, f"duplicate path {rel!r}")
            sha, nbytes = f.get("sha256"), f.get("bytes")
            if not isinstance(sha, str) or not _SHA256.match(sha):
                raise _fail(rel, f"sha256 in the manifest must be 64 lowercase hex digits, got {sha!r}")
            if not isinstance(nbytes, int) or isinstance(nbytes, bool) or not 0 <= nbytes <= MAX_FILE_BYTES:
                raise _fail(rel, f"byte count in the manifest must be an integer in [0, {MAX_FILE_BYTES}], got {nbytes!r}")
            blob = src.read(rel, nbytes)
            if blob is None:
                raise _fail(rel, f"listed in the manifest but missing from the bundle ({src.label})")
            if len(blob) != nbytes:
                raise _fail(rel, f"is {len(blob)} bytes, manifest says {nbytes} (truncated or replaced?)")
            digest = hashlib.sha256(blob).hexdigest()
            if digest != sha:
                raise _fail(rel, f"SHA-256 mismatch: file has {digest}, manifest says {sha} (tampered or corrupt)")
            files[rel] = FileEntry(rel, sha, nbytes)
            data[rel] = blob

        # models
        models: Dict[str, ModelSpec] = {}
        blobs: Dict[str, bytes] = {}
        for key, spec in m["models"].items():
            w = f"{MANIFEST} models.{key}"
            rel = _entry_file(w, spec, "{file, inputs, outputs}", files)
            check_no_external_data(f"{rel}: model {key!r}", data[rel])
            models[key] = ModelSpec(key, rel, _tensor_specs(w + ".inputs", spec.get("inputs")),
                                    _tensor_specs(w + ".outputs", spec.get("outputs")))
            blobs[key] = data[rel]
        missing = [k for k in REQUIRED_MODELS if k not in models]
        if missing:
            raise _fail(MANIFEST, f"models {missing} are required but missing (has {sorted(models)})")

        # arrays
        arrays: Dict[str, np.ndarray] = {}
        for key, spec in m["arrays"].items():
            w = f"{MANIFEST} arrays.{key}"
            rel = _entry_file(w, spec, "{file, dtype, shape}", files)
            dtype, shape = spec.get("dtype"), spec.get("shape")
            if dtype not in DTYPES:
                raise _fail(rel, f"dtype {dtype!r} is not one of {sorted(DTYPES)}")
            if not isinstance(shape, list) or len(shape) > 32 or not all(
                    isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_DIM for d in shape):
                raise _fail(rel, f"shape must be a list of at most 32 integers in [0, {MAX_DIM}], got {_short(shape)}")
            dt = np.dtype(DTYPES[dtype]).newbyteorder("<")
            expect = math.prod(shape) * dt.itemsize  # Python ints: no overflow
            if len(data[rel]) != expect:
                raise _fail(rel, f"is {len(data[rel])} bytes but {dtype} {shape} needs {expect}")
            arrays[key] = np.frombuffer(data[rel], dtype=dt).reshape(shape).astype(DTYPES[dtype])  # native copy
        missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
        if missing:
            raise _fail(MANIFEST, f"arrays {missing} are required but missing (has {sorted(arrays)})")
        _check_skull_topology(m, arrays, models)
        _check_skull_sd(arrays)
        return cls(src.label, m, files, models, arrays, blobs)


def _short(v: Any, n: int = 120) -> str:
    r = repr(v)
    return r if len(r) <= n else r[:n] + "..."


def json_depth(text: str) -> int:
    """Deepest [ / { nesting of a JSON text, without recursion (strings are skipped)."""
    stripped = re.sub(r'"(?:[^"\\]|\\.)*"', '""', text)
    b = np.frombuffer(stripped.encode("utf-8", "surrogatepass"), np.uint8)
    step = (b == 0x5B).astype(np.int64) + (b == 0x7B) - (b == 0x5D) - (b == 0x7D)
    return int(np.cumsum(step).max(initial=0))


# -- ONNX external data ---------------------------------------------------------------------------
# A model may keep tensors in an external file (TensorProto.data_location = EXTERNAL, external_data
# entries). ONNX Runtime would open that location relative to the current directory, outside the
# bundle and its checksums, so such a model is refused. A small protobuf walk (no onnx dependency)
# over the messages that can hold tensors: ModelProto.graph (7) and .functions (25); GraphProto.node
# (1), .initializer (5), .sparse_initializer (15); NodeProto.attribute (5); AttributeProto.t (5), .g (6),
# .tensors (10), .graphs (11), .sparse_tensor (22), .sparse_tensors (23); FunctionProto.node (7);
# SparseTensorProto.values (1), .indices (2); TensorProto.external_data (13), .data_location (14).

def _fields(buf: memoryview):
    """(field number, wire type, value) of one protobuf message; value is an int or a memoryview."""
    i, n = 0, len(buf)
    while i < n:
        key, i = _varint(buf, i)
        field, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v, i = None, i + 8
        elif wt == 5:
            v, i = None, i + 4
        elif wt == 2:
            ln, i = _varint(buf, i)
            if i + ln > n:
                raise ValueError("length runs past the end")
            v, i = buf[i:i + ln], i + ln
        else:
            raise ValueError(f"unsupported wire type {wt}")
        if i > n:
            raise ValueError("field runs past the end")
        yield field, wt, v


def _varint(buf: memoryview, i: int):
    shift = result = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("bad varint")
        b = buf[i]
        i += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, i
        shift += 7


# message kind -> {field: kind of the embedded message}; "tensor" is checked itself
_SUBMESSAGES = {
    "model": {7: "graph", 25: "function"},
    "graph": {1: "node", 5: "tensor", 15: "sparse"},
    "function": {7: "node"},
    "node": {5: "attribute"},
    "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
    "sparse": {1: "tensor", 2: "tensor"},
}


def _external_location(buf: memoryview, kind: str, depth: int = 0) -> Optional[str]:
    if depth > 64:
        raise ValueError("graphs nested too deep")
    if kind == "tensor":
        location = None
        for field, wt, v in _fields(buf):
            if field == 14 and wt == 0 and v == 1:  # data_location = EXTERNAL
                location = location or "?"
            elif field == 13 and wt == 2:  # StringStringEntryProto {key 1, value 2}
                kv = {f: bytes(x).decode("utf-8", "replace") for f, w, x in _fields(v) if w == 2}
                if kv.get(1) == "location":
                    location = kv.get(2, "?")
                location = location or "?"
        return location
    sub = _SUBMESSAGES[kind]
    for field, wt, v in _fields(buf):
        if wt == 2 and field in sub:
            loc = _external_location(v, sub[field], depth + 1)
            if loc is not None:
                return loc
    return None


def check_no_external_data(where: str, model: bytes) -> None:
    """Refuse an ONNX model that references external data (ORT-format models cannot)."""
    if model[4:8] == b"ORTM":  # ORT format (flatbuffers): tensors are always inline
        return
    # ONNX requires the "location" key in every external_data entry (ORT refuses a model without it),
    # so a model whose bytes never spell it has no external tensor: skip the walk (90 ms for face_fit).
    if b"location" not in model:
        return
    try:
        loc = _external_location(memoryview(model), "model")
    except ValueError as e:
        raise _fail(where, f"is not a valid ONNX model ({e})") from None
    if loc is not None:
        raise _fail(where, f"references external data ({loc!r}); bundle models must keep their weights "
                           "inside the checksummed model file")


def _check_skull_topology(m: Dict[str, Any], arrays: Dict[str, np.ndarray], models: Dict[str, ModelSpec]) -> None:
    faces, parts = arrays["skull_faces"], arrays["skull_parts"]
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise _fail("skull_faces", f"shape must be [F, 3], got {list(faces.shape)}")
    if parts.ndim != 1:
        raise _fail("skull_parts", f"shape must be [V], got {list(parts.shape)}")
    nv = parts.shape[0]
    if faces.size and int(faces.max()) >= nv:
        raise _fail("skull_faces", f"index {int(faces.max())} out of range for {nv} skull vertices")
    if parts.size and int(parts.max()) >= len(m["part_names"]):
        raise _fail("skull_parts", f"label {int(parts.max())} has no entry in part_names {m['part_names']}")
    declared = m.get("num_skull_vertices")
    if isinstance(declared, int) and declared and declared != nv:
        raise _fail(MANIFEST, f"num_skull_vertices is {declared} but skull_parts has {nv} entries")
    out = {t.name: t for t in models["skull_decoder"].outputs}
    v = out.get("vertices")
    if v is not None and len(v.shape) == 3 and isinstance(v.shape[1], int) and v.shape[1] != nv:
        raise _fail("skull_decoder", f"declares {v.shape[1]} output vertices but skull_parts has {nv}")


def _check_skull_sd(arrays: Dict[str, np.ndarray]) -> None:
    have = [k for k in SKULL_SD_ARRAYS if k in arrays]
    if not have:
        return  # a bundle without uncertainty: faces report none
    if len(have) != len(SKULL_SD_ARRAYS):
        missing = [k for k in SKULL_SD_ARRAYS if k not in arrays]
        raise _fail(MANIFEST, f"arrays {missing} missing: the skull uncertainty needs both {list(SKULL_SD_ARRAYS)}")
    nv = arrays["skull_parts"].shape[0]
    for k in SKULL_SD_ARRAYS:
        a = arrays[k]
        if a.dtype != np.float32 or a.shape != (nv,):
            raise _fail(k, f"must be float32 [{nv}] (one SD per skull vertex), got {a.dtype} {list(a.shape)}")
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise _fail(k, "must hold finite SDs >= 0 (mm)")


def skull_sd_photo(arrays: Dict[str, np.ndarray]) -> Optional[np.ndarray]:
    """Per-vertex SD (mm, per axis) of a skull predicted from a photo: sqrt(reg² + fit²) in float32,
    element by element (the C++ runtime computes the same bits); None when the bundle has no SD."""
    if not all(k in arrays for k in SKULL_SD_ARRAYS):
        return None
    reg, fit = arrays["skull_sd_reg_mm"], arrays["skull_sd_fit_mm"]
    out = np.sqrt(reg * reg + fit * fit)
    out.flags.writeable = False  # shared by every face of every prediction
    return out


def check_session_io(spec: ModelSpec, session: Any) -> None:
    """Model input/output names, dtypes and fixed dims must match what ONNX Runtime reports."""
    for kind, declared, actual in (("input", spec.inputs, session.get_inputs()),
                                   ("output", spec.outputs, session.get_outputs())):
        have = {a.name: a for a in actual}
        want = {t.name: t for t in declared}
        if set(have) != set(want):
            raise _fail(spec.file, f"{kind}s are {sorted(have)} in the ONNX model but {sorted(want)} in the manifest")
        for name, t in want.items():
            a = have[name]
            dtype = _ORT_TYPES.get(a.type, a.type)
            if dtype != t.dtype:
                raise _fail(spec.file, f"{kind} {name!r} is {dtype} in the ONNX model, manifest says {t.dtype}")
            shape = list(a.shape)
            if len(shape) != len(t.shape):
                raise _fail(spec.file, f"{kind} {name!r} has rank {len(shape)} in the ONNX model "
                                       f"({shape}), manifest says {list(t.shape)}")
            for i, (d_model, d_man) in enumerate(zip(shape, t.shape)):
                model_fixed = isinstance(d_model, int) and d_model >= 0
                if isinstance(d_man, int) and model_fixed and d_model != d_man:
                    raise _fail(spec.file, f"{kind} {name!r} dim {i} is {d_model} in the ONNX model, "
                                           f"manifest says {d_man}")
                if isinstance(d_man, str) and model_fixed:
                    raise _fail(spec.file, f"{kind} {name!r} dim {i} is fixed to {d_model} in the ONNX model, "
                                           f"manifest says it is dynamic ({d_man!r})")


def require_io(spec: ModelSpec, inputs: Sequence[str], outputs: Sequence[str]) -> None:
    """The runtime feeds and fetches tensors by the contract's names; fail early and clearly if one is absent."""
    have_in = {t.name for t in spec.inputs}
    have_out = {t.name for t in spec.outputs}
    miss_in = [n for n in inputs if n not in have_in]
    miss_out = [n for n in outputs if n not in have_out]
    if miss_in or miss_out:
        raise _fail(spec.file, f"model {spec.key!r} lacks contract tensors: inputs {miss_in} outputs {miss_out}")
